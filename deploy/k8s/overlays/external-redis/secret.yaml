apiVersion: v1
kind: Secret
metadata:
  name: pop-redis
type: Opaque
stringData:
  # placeholder: the URL of your Redis (redis:// or rediss://, with its password)
  url: redis://redis.example.internal:6379/0
