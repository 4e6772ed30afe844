apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pop-redis
  labels:
    app.kubernetes.io/name: pop-redis
spec:
  serviceName: pop-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pop-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pop-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7.4-alpine
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "256mb",
                 "--maxmemory-policy", "volatile-ttl"]
          ports:
            - name: redis
              containerPort: 6379
              protocol: TCP
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 384Mi
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
