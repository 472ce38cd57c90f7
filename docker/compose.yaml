# gimbal-mc with a Dask cluster on one Docker host: the job service, a scheduler and
# two workers, all from docker/Dockerfile's image; job data in the named volume
# gimbal-mc-data. From the repository root:
#
#   GIMBAL_MC_TOKEN=$(python -c "import secrets; print(secrets.token_urlsafe(32))") \
#       docker compose -f docker/compose.yaml up --build
#
# then open http://localhost:8000/ (the token goes in the page's token field, or in
# GIMBAL_MC_TOKEN for `gimbal-mc submit --server http://localhost:8000 ...`).
name: gimbal-mc

x-gimbal-mc-image: &image
  image: gimbal-mc:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped

services:
  gimbal-mc:
    <<: *image
    command: ["gimbal-mc", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data",
              "--scheduler", "tcp://dask-scheduler:8786"]
    environment:
      # the server listens beyond loopback, so it refuses to start without a token
      GIMBAL_MC_TOKEN: ${GIMBAL_MC_TOKEN:?set GIMBAL_MC_TOKEN, the bearer token clients must send}
      GIMBAL_MC_DATA_DIR: /data
      GIMBAL_MC_MAX_RUNNING_JOBS: "1"
      GIMBAL_MC_RESULT_RETENTION_DAYS: "30"
    ports:
      - "8000:8000"
    volumes:
      - gimbal-mc-data:/data
    depends_on:
      - dask-scheduler
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 20s

  dask-scheduler:
    <<: *image
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]

  # one process and one thread each: a chunk's batch kernel already uses every core
  # the container may use (Numba threads)
  dask-worker-1:
    <<: *image
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--name", "dask-worker-1",
              "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    depends_on:
      - dask-scheduler

  dask-worker-2:
    <<: *image
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--name", "dask-worker-2",
              "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    depends_on:
      - dask-scheduler

volumes:
  gimbal-mc-data:
