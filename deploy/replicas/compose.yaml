# Two odufinder-server replicas on one PostgreSQL 15 (docs/FLEET.md, "Replicas"): any replica
# answers any robot; an AddView on one is found on the other within a second; one retrain at a
# time fleet-wide. TLS and tokens as in deploy/compose.yaml, plus the database password:
#   scripts/make-certs.sh deploy/secrets --server-name HOST
#   odufinder token new --name ops --role admin            # line 2 >> deploy/secrets/tokens.tsv
#   printf 'postgres:5432:odufinder:odu:%s\n' "$(openssl rand -hex 24)" > deploy/secrets/pgpass
#   cut -d: -f5 deploy/secrets/pgpass > deploy/secrets/pg_password
#   chmod 600 deploy/secrets/pgpass && chown 10001 deploy/secrets/pgpass \
#     deploy/secrets/server.key deploy/secrets/tokens.tsv    # libpq refuses a readable pgpass
#   docker compose -f deploy/replicas/compose.yaml up -d
# Robots: --server HOST:50051,HOST:50052 (the client library spreads calls and fails over).
x-replica: &replica
  build:
    context: ../..
    dockerfile: Dockerfile
  image: odufinder:latest
  depends_on:
    postgres:
      condition: service_healthy
  secrets:
    - source: tls_cert
      target: /etc/odufinder/tls/server.pem
    - source: tls_key
      target: /etc/odufinder/tls/server.key
    - source: tls_ca
      target: /etc/odufinder/tls/ca.pem
    - source: tokens
      target: /etc/odufinder/tokens/tokens.tsv
    - source: pgpass
      target: /etc/odufinder/pg/pgpass
  environment:
    PGPASSFILE: /etc/odufinder/pg/pgpass  # the password never on a command line or in a log
    OPENCV_IO_MAX_IMAGE_PIXELS: "40000000"
    GLIBC_TUNABLES: "glibc.malloc.hugetlb=1"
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
services:
  postgres:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: odu
      POSTGRES_DB: odufinder
      POSTGRES_PASSWORD_FILE: /run/secrets/pg_password
    secrets:
      - pg_password
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "odu", "-d", "odufinder"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped
  replica-1:
    <<: *replica
    command: ["--config", "/etc/odufinder/server.toml",
              "--db", "postgresql://odu@postgres:5432/odufinder", "--replica-name", "replica-1"]
    ports:
      - "50051:50051"
  replica-2:
    <<: *replica
    command: ["--config", "/etc/odufinder/server.toml",
              "--db", "postgresql://odu@postgres:5432/odufinder", "--replica-name", "replica-2"]
    ports:
      - "50052:50051"
volumes:
  pgdata: {}
secrets:
  tls_cert:
    file: ../secrets/server.pem
  tls_key:
    file: ../secrets/server.key
  tls_ca:
    file: ../secrets/ca.pem
  tokens:
    file: ../secrets/tokens.tsv
  pgpass:
    file: ../secrets/pgpass
  pg_password:
    file: ../secrets/pg_password
