# One replica and Redis:  docker compose -f deploy/compose.yaml up --build
# HTTP on localhost:8000, gRPC on localhost:50051. Scale with
#   docker compose -f deploy/compose.yaml up --scale pop=2  (after removing the fixed ports)
name: pop

services:
  redis:
    image: redis:7.4-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory", "256mb",
              "--maxmemory-policy", "volatile-ttl"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10

  pop:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: pop-prediction-service:latest
    environment:
      REDIS_URL: redis://redis:6379/0
      POP_HOST: 0.0.0.0
      POP_PORT: "8000"
      POP_GRPC_PORT: "50051"
      POP_TORCH_THREADS: "1"
      POP_DEFAULT_MODEL: pop
      POP_AB_WEIGHTS: hivt=0.5,pop=0.5
    ports:
      - "8000:8000"
      - "50051:50051"
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: 30s
    restart: unless-stopped
