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
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 60
            periodSeconds: 20
            failureThreshold: 3
          volumeMounts:
            - name: library
              mountPath: /var/lib/odufinder
            - name: config
              mountPath: /etc/odufinder
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: odufinder-config
  volumeClaimTemplates:
    - metadata:
        name: library
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 50Gi
