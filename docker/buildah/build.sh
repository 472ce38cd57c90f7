#!/usr/bin/env bash
# Builds docker/Dockerfile with buildah, without a Docker daemon or a registry: the
# base is base.sh's Debian-made stand-in for python:3.11-slim (given with --from; the
# Dockerfile is built unchanged). Run as root from anywhere:
#
#   docker/buildah/build.sh [TAG]          (default localhost/gimbal-mc:test)
#
# prints the image name on stdout and the timings on stderr. Everything it keeps lives
# in GIMBAL_MC_IMAGE_CACHE (default: the checkout's parent's .cache/gimbal-mc-image),
# outside the repository:
#   storage.conf, storage-D/, run-D/ buildah's storage; other commands use it
#                                 with CONTAINERS_STORAGE_CONF=$cache/storage.conf;
#   the base image                kept in that storage, named by a hash of base.sh
#                                 and the CA bundle, so it is made once;
#   build/                        the pip.conf and constraints mounted into the build.
#
# GIMBAL_MC_IMAGE_PIN=1 (the default) pins every package the image installs to the
# version the host's Python (PYTHON, default python) has, so that the image computes
# what the host computes, bit for bit (tests/docker compare the two); 0 lets pip
# resolve as a Docker build would.
set -euo pipefail
tag=${1:-localhost/gimbal-mc:test}
repo=$(cd "$(dirname "$0")/../.." && pwd)
cache=${GIMBAL_MC_IMAGE_CACHE:-$(dirname "$repo")/.cache/gimbal-mc-image}
python=${PYTHON:-python}
mkdir -p "$cache/build"
cache=$(cd "$cache" && pwd)

# overlay: containers and layers share files instead of copying the whole tree (vfs,
# the fallback where the kernel has no overlay filesystem; BUILDAH_DRIVER chooses)
driver=${BUILDAH_DRIVER:-$(grep -qw overlay /proc/filesystems 2>/dev/null && echo overlay || echo vfs)}
cat > "$cache/storage.conf" <<EOF
[storage]
driver = "$driver"
graphroot = "$cache/storage-$driver"
runroot = "$cache/run-$driver"
EOF
export CONTAINERS_STORAGE_CONF=$cache/storage.conf
# overlay needs a filesystem under graphroot that takes overlay mounts (not every one
# does, e.g. an overlay itself): mount an empty container once, and fall back to vfs
if [ "$driver" = overlay ] && [ -z "${BUILDAH_DRIVER:-}" ]; then
    probe=$(buildah from scratch 2>/dev/null) && buildah mount "$probe" >/dev/null 2>&1 \
        && ok=1 || ok=0
    [ -n "${probe:-}" ] && buildah rm "$probe" >/dev/null 2>&1
    if [ "$ok" = 0 ]; then
        echo "build.sh: overlay mounts fail under $cache; using the vfs driver" >&2
        exec env BUILDAH_DRIVER=vfs bash "$0" "$@"
    fi
fi

now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

t0=$(now)
key=$(cat "$repo/docker/buildah/base.sh" /etc/ssl/certs/ca-certificates.crt | sha256sum | cut -c1-16)
base=localhost/gimbal-mc-base:$key
if buildah inspect --type image "$base" >/dev/null 2>&1; then
    echo "build.sh: base $base (cached)" >&2
else
    bash "$repo/docker/buildah/base.sh" "$base" >/dev/null
    echo "build.sh: base $base made in $(elapsed "$t0") s" >&2
fi

# What pip inside the build reads instead of the base's /etc/pip.conf (a bind mount
# during the RUN steps only; the image keeps the base's own).
{
    printf '[global]\ncert = /etc/ssl/certs/gimbal-mc-build-ca.crt\n'
    if [ "${GIMBAL_MC_IMAGE_PIN:-1}" = 1 ]; then
        printf 'constraint = /run/gimbal-mc-build/constraints.txt\n'
    fi
} > "$cache/build/pip.conf"
# pip, setuptools and wheel stay free: the project's build needs setuptools>=69, which
# the host's venv need not have; only what the installed package imports matters
"$python" -m pip freeze --exclude-editable \
    | grep -E '^[A-Za-z0-9_.-]+==' | grep -viE '^(pip|setuptools|wheel)==' \
    > "$cache/build/constraints.txt"

t1=$(now)
buildah bud --isolation chroot --layers=false --quiet \
    --from "$base" -f "$repo/docker/Dockerfile" --ignorefile "$repo/docker/Dockerfile.dockerignore" \
    --volume "$cache/build:/run/gimbal-mc-build:ro" \
    --volume "$cache/build/pip.conf:/etc/pip.conf:ro" \
    -t "$tag" "$repo" >&2
echo "build.sh: image $tag built in $(elapsed "$t1") s (total $(elapsed "$t0") s)" >&2
# the previous build's image, now untagged, only takes space
buildah rmi --prune >/dev/null 2>&1 || true
echo "$tag"
