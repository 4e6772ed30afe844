"""The HTTP transport: the FastAPI app, its middleware, one router module per resource."""
