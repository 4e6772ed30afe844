apiVersion: v1
kind: Service
metadata:
  name: pop
  labels:
    app.kubernetes.io/name: pop
spec:
  selector:
    app.kubernetes.io/name: pop
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
    # gRPC keeps one HTTP/2 connection per client: a ClusterIP balances connections, not
    # calls; use a headless Service or an L7 proxy for per-call balancing
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
