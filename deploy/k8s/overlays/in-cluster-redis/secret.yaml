apiVersion: v1
kind: Secret
metadata:
  name: pop-redis
type: Opaque
stringData:
  url: redis://pop-redis:6379/0
