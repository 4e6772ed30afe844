apiVersion: v1
kind: Service
metadata:
  name: pop-redis
  labels:
    app.kubernetes.io/name: pop-redis
spec:
  selector:
    app.kubernetes.io/name: pop-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
      protocol: TCP
