# One replica: the library is one SQLite file on a persistent volume (a second replica would
# need the PostgreSQL backend the storage interface leaves room for).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: odufinder
  labels:
    app.kubernetes.io/name: odufinder
spec:
  serviceName: odufinder
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: odufinder
  template:
    metadata:
      labels:
        app.kubernetes.io/name: odufinder
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: odufinder
          image: odufinder:latest
          args: ["--config", "/etc/odufinder/server.toml"]
          ports:
            - name: grpc
              containerPort: 50051
          env:
            - name: OPENCV_IO_MAX_IMAGE_PIXELS
              value: "40000000"
            # glibc's heap on transparent huge pages: faster start-up (docs/BENCHMARKS.md)
            - name: GLIBC_TUNABLES
              value: "glibc.malloc.hugetlb=1"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 16Gi
          # The kubelet's gRPC probe speaks plaintext only; the server speaks TLS: the probe is
          # the CLI's health check over TLS (health needs no token).
          readinessProbe:
            exec:
              command: ["/usr/local/bin/odufinder", "health", "--server", "localhost:50051",
                        "--tls-ca", "/etc/odufinder/tls/ca.pem", "--deadline", "2"]
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            exec:
              command: ["/usr/local/bin/odufinder", "health", "--server", "localhost:50051",
                        "--tls-ca", "/etc/odufinder/tls/ca.pem", "--deadline", "2"]
            timeoutSeconds: 3
            initialDelaySeconds: 60
            periodSeconds: 20
            failureThreshold: 3
          volumeMounts:
            - name: library
              mountPath: /var/lib/odufinder
            - name: config
              mountPath: /etc/odufinder/server.toml
              subPath: server.toml
              readOnly: true
            # Secrets are mounted as folders (not subPath), so that a rotated secret reaches
            # the pod and the server re-reads it without a restart.
            - name: tls
              mountPath: /etc/odufinder/tls
              readOnly: true
            - name: tokens
              mountPath: /etc/odufinder/tokens
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: odufinder-config
        # kubectl create secret generic odufinder-tls --from-file=server.pem \
        #   --from-file=server.key --from-file=ca.pem     (scripts/make-certs.sh DIR)
        - name: tls
          secret:
            secretName: odufinder-tls
            defaultMode: 0440  # group 10001 (fsGroup) reads the key
        # kubectl create secret generic odufinder-tokens --from-file=tokens.tsv
        - name: tokens
          secret:
            secretName: odufinder-tokens
            defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: library
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 50Gi
