"""The models behind the service: registry (load, warm up), the predictor seam, micro-batching."""
