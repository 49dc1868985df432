apiVersion: v1
kind: ConfigMap
metadata:
  name: odufinder-config
  labels:
    app.kubernetes.io/name: odufinder
data:
  server.toml: |
    listen = "0.0.0.0:50051"
    db = "/var/lib/odufinder/library.db"
    log-format = "json"
    max-concurrent-recognize = 8
    caller-share = 0.5
    memory-quota-mb = 512
    # connections live long behind a Service: rebalance over replicas every 30 minutes
    max-connection-age-seconds = 1800
    max-message-bytes = 16777216
    max-image-pixels = 40000000
    drain-seconds = 20
    # one OpenCV thread per call: calls from several robots run side by side (docs/FLEET.md)
    opencv-threads = 1
    # Trust (docs/SECURITY.md). TLS from mounted secrets (scripts/make-certs.sh makes them); the
    # server does not start without these files, and never serves plaintext beyond loopback unless
    # told --insecure. Callers need a token or a known client certificate (tokens file: NAME TAB
    # ROLE TAB SHA256 lines from `odufinder token new`). Both are re-read when they change.
    tls-cert = "/etc/odufinder/tls/server.pem"
    tls-key = "/etc/odufinder/tls/server.key"
    # mTLS: robots present certificates signed by the site CA.
    # tls-client-ca = "/etc/odufinder/tls/ca.pem"
    auth-tokens = "/etc/odufinder/tokens/tokens.tsv"
    backup-dir = "/var/lib/odufinder/backups"
    audit-log = "/var/lib/odufinder/audit.jsonl"
