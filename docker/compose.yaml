# anatomap service with a persistent data volume. From the repository root:
#   docker compose -f docker/compose.yaml up --build
# With a Dask cluster (scheduler + workers from the same image, sharing the data volume):
#   ANATOMAP_SCHEDULER=tcp://scheduler:8786 docker compose -f docker/compose.yaml --profile dask up --build
name: anatomap

x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: anatomap:latest

services:
  anatomap:
    <<: *image
    ports:
      - "8000:8000"
    environment:
      ANATOMAP_DATA_DIR: /data
      ANATOMAP_WORKERS: "${ANATOMAP_WORKERS:-2}"
      ANATOMAP_API_TOKENS: "${ANATOMAP_API_TOKENS:-}"
      ANATOMAP_SCHEDULER: "${ANATOMAP_SCHEDULER:-}"
    volumes:
      - anatomap-data:/data
    restart: unless-stopped

  scheduler:
    <<: *image
    profiles: ["dask"]
    command: ["dask", "scheduler", "--port", "8786"]
    expose:
      - "8786"

  worker:
    <<: *image
    profiles: ["dask"]
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1"]
    environment:
      OMP_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
    depends_on:
      - scheduler
    volumes:
      - anatomap-data:/data   # jobs read scenarios and write logs on the shared volume
    deploy:
      replicas: 2

volumes:
  anatomap-data:
