# One odufinder-server with its database on a named volume, TLS and tokens from secrets:
#   scripts/make-certs.sh deploy/secrets --server-name HOST      # CA, server certificate
#   odufinder token new --name ops --role admin                  # line 1: the token (keep it);
#                                                                # line 2 >> deploy/secrets/tokens.tsv
#   chown 10001 deploy/secrets/server.key deploy/secrets/tokens.tsv   # the container's user
#   docker compose -f deploy/compose.yaml up -d
#   odufinder import catalog.tsv --server HOST:50051 --tls-ca deploy/secrets/ca.pem \
#     --token-file ops.token && odufinder retrain --wait --server HOST:50051 ...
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
    secrets:
      - source: tls_cert
        target: /etc/odufinder/tls/server.pem
      - source: tls_key
        target: /etc/odufinder/tls/server.key
      - source: tls_ca
        target: /etc/odufinder/tls/ca.pem
      - source: tokens
        target: /etc/odufinder/tokens/tokens.tsv
    environment:
      OPENCV_IO_MAX_IMAGE_PIXELS: "40000000"
      GLIBC_TUNABLES: "glibc.malloc.hugetlb=1"  # heap on huge pages: faster start-up
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "/usr/local/bin/odufinder", "health", "--server", "localhost:50051",
             "--tls-ca", "/etc/odufinder/tls/ca.pem", "--deadline", "2"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
volumes:
  library: {}
secrets:
  tls_cert:
    file: ./secrets/server.pem
  tls_key:
    file: ./secrets/server.key
  tls_ca:
    file: ./secrets/ca.pem
  tokens:
    file: ./secrets/tokens.tsv
