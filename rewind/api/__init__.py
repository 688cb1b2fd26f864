"""The wire contract: protobuf and gRPC code generated from proto/ (never hand-edited)."""
