"""The safeguard service: per-robot Rewind-IL sessions over gRPC (`python -m services.safeguard`)."""
