apiVersion: apps/v1
kind: Deployment
metadata:
  name: pop
  labels:
    app.kubernetes.io/name: pop
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: pop
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pop
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # > preStop sleep (5 s) + the server's drain (pop/service/process.py GRACE_S = 10 s)
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: pop
      containers:
        - name: pop
          image: pop-prediction-service:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
            # plain HTTP, /livez and /readyz only, whatever the TLS settings: the probes'
            # port (a kubelet's gRPC probe speaks no TLS, its HTTP probe has no client
            # certificate); not in the Service
            - name: probe
              containerPort: 8081
              protocol: TCP
          envFrom:
            - configMapRef:
                name: pop-config
          env:
            - name: REDIS_URL
              valueFrom:
                secretKeyRef:
                  name: pop-redis
                  key: url
            # API keys (key=tenant pairs; README "API keys and tenants"); without the
            # Secret the service runs without keys
            - name: POP_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: pop-api-keys
                  key: keys
                  optional: true
          # measured (docs/operations.md): RSS 425 MiB ready and idle with both models, 437
          # MiB after 300 requests; large requests and maps come on top; one inference
          # thread + the event loop
          resources:
            requests:
              cpu: "1"
              memory: 640Mi
            limits:
              cpu: "2"
              memory: 1Gi
          # /readyz: 200 once both models are loaded (as gRPC health's SERVING), 503 while
          # they load and while the server drains
          startupProbe:
            httpGet:
              path: /readyz
              port: probe
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: probe
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /livez
              port: probe
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # let the endpoints controller take the pod out before SIGTERM starts the drain
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
