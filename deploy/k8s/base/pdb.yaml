apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pop
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pop
