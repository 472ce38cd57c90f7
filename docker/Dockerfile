# gimbal-mc in a container: the job service, and the Dask scheduler and workers it can
# send chunks to, all from this one image (docker/compose.yaml runs them together).
#
#   docker build -f docker/Dockerfile -t gimbal-mc .        (from the repository root)
#   docker run --rm -p 8000:8000 -e GIMBAL_MC_TOKEN=... gimbal-mc
#   docker/buildah/build.sh        (no daemon, no registry: buildah on a Debian-made base)
FROM python:3.11-slim

# NUMBA_CACHE_DIR: the kernels compiled below are written here, a directory the
# non-root user owns, so every container (service or Dask worker) loads them instead
# of compiling them again (30-90 s a process otherwise). MPLCONFIGDIR: matplotlib (the
# report) wants a writable config directory.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/home/gimbal/numba-cache \
    MPLCONFIGDIR=/home/gimbal/.config/matplotlib \
    GIMBAL_MC_DATA_DIR=/data

RUN groupadd --system --gid 10001 gimbal \
 && useradd --system --uid 10001 --gid gimbal --create-home --home-dir /home/gimbal --shell /usr/sbin/nologin gimbal \
 && mkdir -p /data "$NUMBA_CACHE_DIR" "$MPLCONFIGDIR" \
 && chown -R gimbal:gimbal /data /home/gimbal

# The sources are installed from /src, which is then removed: the working directory
# holds only the installed gimbal_mc package afterwards, so the kernels warmed below are
# the ones `gimbal-mc` and `dask worker` import (Numba's cache is keyed by source path).
WORKDIR /src
COPY pyproject.toml README.md ./
COPY engine ./engine
COPY jobs ./jobs
COPY service ./service
# the example specs are package data (the web form's dropdown, `gimbal-mc examples`)
COPY examples ./examples
RUN pip install . && rm -rf /src

WORKDIR /app

USER gimbal
# compile every Numba kernel a campaign needs into NUMBA_CACHE_DIR, at build time
RUN python -c "from gimbal_mc import engine; engine.warmup()" \
 && test -n "$(ls -A "$NUMBA_CACHE_DIR")"

# a named volume mounted here starts with this directory's owner (the non-root user)
VOLUME ["/data"]
EXPOSE 8000
# binding 0.0.0.0 needs GIMBAL_MC_TOKEN: the server refuses to start without it
CMD ["gimbal-mc", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
