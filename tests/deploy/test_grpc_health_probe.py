"""deploy/docker/grpc_health_probe.py against a real gRPC health service and an HTTP server."""

import importlib.util
import threading
from concurrent import futures
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

PROBE = Path(__file__).resolve().parents[2] / "deploy" / "docker" / "grpc_health_probe.py"


@pytest.fixture(scope="module")
def probe():
    spec = importlib.util.spec_from_file_location("grpc_health_probe", PROBE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def health_server():
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"127.0.0.1:{port}"
    server.stop(grace=None)


def test_request_encoding_matches_protobuf(probe):
    for name in ("", "rewind.api.v1.SafeguardService", "x" * 200):
        assert probe._encode_request(name) == health_pb2.HealthCheckRequest(service=name).SerializeToString()
    for status in (0, 1, 2, 3):
        data = health_pb2.HealthCheckResponse(status=status).SerializeToString()
        assert probe._decode_status(data) == status


def test_serving_and_not_serving(probe, health_server):
    servicer, addr = health_server
    servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    servicer.set("rewind.api.v1.SafeguardService", health_pb2.HealthCheckResponse.NOT_SERVING)
    assert probe.main(["--addr", addr]) == 0
    assert probe.main(["--addr", addr, "--service", "rewind.api.v1.SafeguardService"]) == 1
    assert probe.main(["--addr", addr, "--service", "unknown.Service"]) == 1  # NOT_FOUND


def test_unreachable_server_is_unhealthy(probe):
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    server.stop(grace=None).wait()
    assert probe.main(["--addr", f"127.0.0.1:{port}", "--timeout", "0.5"]) == 1


def test_http_mode(probe):
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200 if self.path == "/healthz" else 503)
            self.end_headers()

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{httpd.server_address[1]}"
        assert probe.main(["--http", f"{base}/healthz"]) == 0
        assert probe.main(["--http", f"{base}/broken"]) == 1
    finally:
        httpd.shutdown()
        httpd.server_close()
