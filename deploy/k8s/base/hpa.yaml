apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pop
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: pop
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # relative to the 1-CPU request: one inference thread saturates near 100 %
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
