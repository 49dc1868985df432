# PostgreSQL 15 for the replicas (or point --db at an external database and skip this file).
#   kubectl create secret generic odufinder-pg --from-literal=password="$(openssl rand -hex 24)"
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: odufinder-postgres
  labels:
    app.kubernetes.io/name: odufinder-postgres
spec:
  serviceName: odufinder-postgres
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: odufinder-postgres
  template:
    metadata:
      labels:
        app.kubernetes.io/name: odufinder-postgres
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999  # the image's postgres user
        fsGroup: 999
      terminationGracePeriodSeconds: 60
      containers:
        - name: postgres
          image: postgres:15-bookworm
          ports:
            - name: postgres
              containerPort: 5432
          env:
            - name: POSTGRES_USER
              value: odu
            - name: POSTGRES_DB
              value: odufinder
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: odufinder-pg
                  key: password
            - name: PGDATA
              value: /var/lib/postgresql/data/pgdata
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          readinessProbe:
            exec:
              command: ["pg_isready", "-U", "odu", "-d", "odufinder"]
            periodSeconds: 5
          volumeMounts:
            - name: pgdata
              mountPath: /var/lib/postgresql/data
  volumeClaimTemplates:
    - metadata:
        name: pgdata
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 100Gi
---
apiVersion: v1
kind: Service
metadata:
  name: odufinder-postgres
  labels:
    app.kubernetes.io/name: odufinder-postgres
spec:
  selector:
    app.kubernetes.io/name: odufinder-postgres
  ports:
    - name: postgres
      port: 5432
      targetPort: postgres
