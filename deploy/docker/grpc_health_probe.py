#!/usr/bin/env python3
"""Container health probe: ``grpc.health.v1.Health/Check`` (gRPC services) or an HTTP GET (admin).

Exit 0 when the target reports SERVING (HTTP: 2xx), 1 otherwise, 2 on bad usage. It needs only
grpcio (already in every service image): the two tiny health messages are encoded by hand, so
the probe does not depend on grpcio-health-checking's generated code or on the project's packages.
Health checks are exempt from the bearer token (services.common.auth), so no secret is needed.

    python grpc_health_probe.py --addr 127.0.0.1:50052 [--service rewind.api.v1.SafeguardService]
    python grpc_health_probe.py --http http://127.0.0.1:8000/healthz
"""

from __future__ import annotations

import argparse
import sys
import urllib.error
import urllib.request

HEALTH_CHECK_METHOD = "/grpc.health.v1.Health/Check"
SERVING = 1  # grpc.health.v1.HealthCheckResponse.ServingStatus.SERVING


def _encode_request(service: str) -> bytes:
    """HealthCheckRequest{service}: field 1, length-delimited (empty message for the server)."""
    raw = service.encode()
    if not raw:
        return b""
    length, out = len(raw), bytearray([0x0A])
    while True:
        byte, length = length & 0x7F, length >> 7
        out.append(byte | (0x80 if length else 0))
        if not length:
            return bytes(out + raw)


def _decode_status(data: bytes) -> int:
    """HealthCheckResponse.status: field 1, varint; absent means UNKNOWN (0)."""
    i = 0
    while i < len(data):
        key = data[i]
        i += 1
        if key == 0x08:
            value, shift = 0, 0
            while True:
                b = data[i]
                i += 1
                value |= (b & 0x7F) << shift
                shift += 7
                if not b & 0x80:
                    return value
        return 0  # unknown field layout: not SERVING
    return 0


def _say(message: str) -> None:
    sys.stderr.write(message + "\n")


def check_grpc(addr: str, service: str, timeout_s: float) -> bool:
    import grpc  # imported here so the HTTP mode works without grpcio

    with grpc.insecure_channel(addr) as channel:
        call = channel.unary_unary(HEALTH_CHECK_METHOD)
        try:
            reply = call(_encode_request(service), timeout=timeout_s)
        except grpc.RpcError as exc:
            _say(f"health check of {addr} failed: {exc}")
            return False
    status = _decode_status(reply)
    if status != SERVING:
        _say(f"{addr} {service or '(server)'}: status {status}, not SERVING")
    return status == SERVING


def check_http(url: str, timeout_s: float) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            return 200 <= resp.status < 300
    except (urllib.error.URLError, OSError) as exc:
        _say(f"GET {url} failed: {exc}")
        return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--addr", help="host:port of a gRPC server")
    target.add_argument("--http", help="URL whose 2xx answer means healthy")
    parser.add_argument("--service", default="", help="service name to check (default: the whole server)")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds")
    args = parser.parse_args(argv)
    ok = (
        check_http(args.http, args.timeout)
        if args.http
        else check_grpc(args.addr, args.service, args.timeout)
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
