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
    max-message-bytes = 16777216
    max-image-pixels = 40000000
    drain-seconds = 20
    # one OpenCV thread per call: calls from several robots run side by side (docs/FLEET.md)
    opencv-threads = 1
