# N odufinder-server replicas on one PostgreSQL (postgres.yaml, or an external database), with
# the ConfigMap odufinder-config and the TLS / tokens secrets of deploy/k8s. A headless Service
# gives one DNS record per ready pod: robots dial
#   dns:///odufinder-replicas.NAMESPACE.svc.cluster.local:50051
# and the client library spreads calls round-robin over the ready replicas.
#   kubectl create secret generic odufinder-pgpass --from-literal=pgpass=\
#     "odufinder-postgres:5432:odufinder:odu:PASSWORD"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: odufinder-replicas
  labels:
    app.kubernetes.io/name: odufinder-replicas
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: odufinder-replicas
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0  # a replica leaves only once its successor is ready
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: odufinder-replicas
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 30
      containers:
        - name: odufinder
          image: odufinder:latest
          args: ["--config", "/etc/odufinder/server.toml",
                 "--db", "postgresql://odu@odufinder-postgres:5432/odufinder",
                 "--replica-name", "$(POD_NAME)"]
          ports:
            - name: grpc
              containerPort: 50051
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: PGPASSFILE
              value: /etc/odufinder/pg/pgpass
            - name: OPENCV_IO_MAX_IMAGE_PIXELS
              value: "40000000"
            - name: GLIBC_TUNABLES
              value: "glibc.malloc.hugetlb=1"
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 16Gi
          # Ready only once the library is loaded and serving (TLS: the CLI's health check).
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
            # No library here (it is in PostgreSQL): the audit log and Backup's dumps, per pod
            # and ephemeral (ship the audit log to the log stack; back up with pg_dump).
            - name: state
              mountPath: /var/lib/odufinder
            - name: config
              mountPath: /etc/odufinder/server.toml
              subPath: server.toml
              readOnly: true
            - name: tls
              mountPath: /etc/odufinder/tls
              readOnly: true
            - name: tokens
              mountPath: /etc/odufinder/tokens
              readOnly: true
            - name: pgpass
              mountPath: /etc/odufinder/pg
              readOnly: true
      volumes:
        - name: state
          emptyDir: {}
        - name: config
          configMap:
            name: odufinder-config
        - name: tls
          secret:
            secretName: odufinder-tls
            defaultMode: 0440
        - name: tokens
          secret:
            secretName: odufinder-tokens
            defaultMode: 0440
        # libpq refuses a password file others can read: owner only (runAsUser 10001).
        - name: pgpass
          secret:
            secretName: odufinder-pgpass
            defaultMode: 0400
---
apiVersion: v1
kind: Service
metadata:
  name: odufinder-replicas
  labels:
    app.kubernetes.io/name: odufinder-replicas
spec:
  clusterIP: None  # headless: one A record per ready replica, for client-side balancing
  selector:
    app.kubernetes.io/name: odufinder-replicas
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
