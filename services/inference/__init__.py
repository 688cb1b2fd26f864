"""The inference service: action-chunked policies behind gRPC with dynamic batching (`python -m services.inference`)."""
