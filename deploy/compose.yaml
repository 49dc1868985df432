# One odufinder-server with its database on a named volume:
#   docker compose -f deploy/compose.yaml up -d
#   odufinder import catalog.tsv --server localhost:50051 && odufinder retrain --wait
services:
  odufinder:
    build:
      context: ..
      dockerfile: Dockerfile
    image: odufinder:latest
    ports:
      - "50051:50051"
    volumes:
      - library:/var/lib/odufinder
    environment:
      OPENCV_IO_MAX_IMAGE_PIXELS: "40000000"
      GLIBC_TUNABLES: "glibc.malloc.hugetlb=1"  # heap on huge pages: faster start-up
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "/usr/local/bin/odufinder", "health", "--server", "localhost:50051", "--deadline", "2"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
volumes:
  library: {}
