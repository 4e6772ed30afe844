# Settings of pop/service/ops/settings.py (README, Settings); every key is an environment variable.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pop-config
data:
  POP_HOST: "0.0.0.0"
  POP_PORT: "8000"
  POP_GRPC_PORT: "50051"
  # the probes' port (deployment.yaml "probe"): plain HTTP, /livez and /readyz only
  POP_PROBE_PORT: "8081"
  # one inference thread per replica: scale by replicas, and the CPU request below is 1
  POP_TORCH_THREADS: "1"
  POP_DEFAULT_MODEL: "pop"
  POP_AB_WEIGHTS: "hivt=0.5,pop=0.5"
  POP_REDIS_TIMEOUT_S: "0.25"
  POP_TRACK_TTL_S: "30"
  POP_GRPC_MAX_CONCURRENT_RPCS: "100"
