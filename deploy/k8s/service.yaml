apiVersion: v1
kind: Service
metadata:
  name: odufinder
  labels:
    app.kubernetes.io/name: odufinder
spec:
  selector:
    app.kubernetes.io/name: odufinder
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
