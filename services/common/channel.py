"""Client channels with the same limits and keepalive policy the servers expect.

Load balancing is round_robin: with a ``dns:///`` target that resolves to several pods (a
Kubernetes headless Service) each call goes to the next backend, instead of gRPC's default of
pinning every call to the first address.
"""

from __future__ import annotations

import json

import grpc
import grpc.aio

KEEPALIVE_MS = 10_000


_SERVICE_CONFIG = json.dumps({"loadBalancingConfig": [{"round_robin": {}}]})


def channel_options(max_message_bytes: int) -> list[tuple[str, int | str]]:
    return [
        ("grpc.service_config", _SERVICE_CONFIG),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", KEEPALIVE_MS),
        ("grpc.keepalive_timeout_ms", 5_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
    ]


def aio_channel(target: str, *, max_message_bytes: int = 8 * 1024 * 1024) -> grpc.aio.Channel:
    return grpc.aio.insecure_channel(target, options=channel_options(max_message_bytes))


def sync_channel(target: str, *, max_message_bytes: int = 8 * 1024 * 1024) -> grpc.Channel:
    return grpc.insecure_channel(target, options=channel_options(max_message_bytes))
