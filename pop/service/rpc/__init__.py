"""The gRPC transport: server, tenant gate, servicer, message conversion, status codes."""
