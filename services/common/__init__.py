"""What every Rewind service shares: gRPC bootstrap, auth, settings, logging, tensor codec."""
