"""The one gRPC bootstrap every Rewind service uses.

``grpc.aio`` server with: the standard health service (NOT_SERVING until the service says it is
ready), reflection, the bearer-token interceptor, bounded message sizes, keepalive settings that
accept client pings every 10 s, loopback bind by default, and graceful shutdown on SIGTERM/SIGINT.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import signal
from collections.abc import Callable, Sequence
from typing import Any

import grpc
import grpc.aio
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from services.common.auth import BearerTokenInterceptor
from services.common.settings import GrpcServiceSettings

log = logging.getLogger(__name__)

_SERVING = health_pb2.HealthCheckResponse.SERVING
_NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


def server_options(settings: GrpcServiceSettings) -> list[tuple[str, int]]:
    return [
        ("grpc.max_send_message_length", settings.max_message_bytes),
        ("grpc.max_receive_message_length", settings.max_message_bytes),
        ("grpc.http2.min_recv_ping_interval_without_data_ms", settings.keepalive_min_ping_interval_ms),
        ("grpc.http2.min_ping_interval_without_data_ms", settings.keepalive_min_ping_interval_ms),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.so_reuseport", int(settings.reuse_port)),
    ]


def freeze_startup_objects() -> None:
    """Leave everything alive at the end of start-up (modules, artifacts, models) out of every
    later garbage collection (`gc.freeze`).

    A full collection walks every tracked object and stops the event loop meanwhile: with the
    start-up objects of a service in it, a pause of tens of milliseconds, longer than a 30 Hz
    tick, every robot's step late. What start-up leaves alive lives as long as the process;
    reference counting still frees a frozen object that is dropped, only a reference cycle
    through frozen objects stays (there is none to collect in what start-up builds).
    """
    gc.collect()
    gc.freeze()


class GrpcServer:
    """An aio gRPC server with health, reflection and auth wired in.

    Usage: construct, ``add_service(...)`` for each servicer, ``await start()``, load models etc.,
    then ``await set_serving()``; ``await stop()`` or ``await serve_until_signal()``.
    """

    def __init__(self, settings: GrpcServiceSettings) -> None:
        self.settings = settings
        token = settings.auth_token.get_secret_value() if settings.auth_token else ""
        interceptors = [BearerTokenInterceptor(token)] if token else []
        self.server = grpc.aio.server(interceptors=interceptors, options=server_options(settings))
        self.health = health.aio.HealthServicer()  # type: ignore[attr-defined]  # set at import, not in the stubs
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        self._service_names: list[str] = []
        self.port: int | None = None

    def add_service(
        self, register: Callable[[Any, grpc.aio.Server], None], servicer: Any, full_name: str
    ) -> None:
        """Register a servicer, e.g. ``add_service(add_FooServiceServicer_to_server, impl, "pkg.FooService")``."""
        if self.port is not None:
            raise RuntimeError("add services before start()")
        register(servicer, self.server)
        self._service_names.append(full_name)

    @property
    def address(self) -> str:
        if self.port is None:
            raise RuntimeError("server not started")
        return f"{self.settings.host}:{self.port}"

    async def start(self) -> int:
        """Bind and start; every service reports NOT_SERVING until ``set_serving()``."""
        names: Sequence[str] = (
            *self._service_names,
            health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
            reflection.SERVICE_NAME,
        )
        reflection.enable_server_reflection(names, self.server)
        host = self.settings.host
        bind = f"[{host}]:{self.settings.port}" if ":" in host else f"{host}:{self.settings.port}"
        self.port = self.server.add_insecure_port(bind)
        if self.port == 0:
            raise RuntimeError(f"could not bind {bind}")
        await self._set_all(_NOT_SERVING)
        await self.server.start()
        log.info("grpc server listening", extra={"address": self.address, "services": self._service_names})
        return self.port

    async def _set_all(self, status: Any) -> None:
        for name in ("", *self._service_names):
            await self.health.set(name, status)

    async def set_serving(self, serving: bool = True) -> None:
        await self._set_all(_SERVING if serving else _NOT_SERVING)

    async def stop(self, grace_s: float | None = None) -> None:
        """Report NOT_SERVING (so balancers drain), then stop with a grace period for in-flight calls."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(self.settings.shutdown_grace_s if grace_s is None else grace_s)
        log.info("grpc server stopped")

    async def serve_until_signal(self) -> None:
        """Run until SIGTERM or SIGINT, then shut down gracefully."""
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        try:
            await stop.wait()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            await self.stop()
