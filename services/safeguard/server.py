"""Assembly of the safeguard service: store, artifacts, inference client, manager, gRPC server."""

from __future__ import annotations

import logging

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from services.common.metrics import MetricsHttpServer
from services.common.server import GrpcServer
from services.safeguard.artifacts import ArtifactResolver
from services.safeguard.inference_client import InferenceClient
from services.safeguard.metrics import SafeguardMetrics
from services.safeguard.redis_store import RedisSessionStore
from services.safeguard.servicer import SafeguardServicer
from services.safeguard.sessions import SessionManager
from services.safeguard.settings import SafeguardSettings
from services.safeguard.store import MemorySessionStore, SessionStore, StoreUnavailable

log = logging.getLogger(__name__)
SERVICE_NAME = sg_pb2.DESCRIPTOR.services_by_name["SafeguardService"].full_name


def create_store(settings: SafeguardSettings) -> SessionStore:
    if settings.state_url == "memory://":
        return MemorySessionStore(
            ttl_s=settings.session_ttl_s,
            trace_length=settings.trace_length,
            history_max_sessions=settings.history_max_sessions,
            history_max_age_s=settings.history_max_age_s,
        )
    return RedisSessionStore(
        settings.state_url,
        ttl_s=settings.session_ttl_s,
        trace_length=settings.trace_length,
        timeout_s=settings.store_timeout_s,
        prefix=settings.redis_prefix,
        history_max_sessions=settings.history_max_sessions,
        history_max_age_s=settings.history_max_age_s,
    )


class SafeguardServer:
    """The running service: ``await start()`` -> port, ``await stop()``."""

    def __init__(self, settings: SafeguardSettings, manager: SessionManager) -> None:
        self.settings = settings
        self.manager = manager
        self.metrics = SafeguardMetrics()
        self.metrics_http: MetricsHttpServer | None = None
        self.grpc = GrpcServer(settings)
        self.grpc.add_service(
            sg_grpc.add_SafeguardServiceServicer_to_server,
            SafeguardServicer(manager, self.metrics),
            SERVICE_NAME,
        )

    @property
    def address(self) -> str:
        return self.grpc.address

    async def start(self) -> int:
        port = await self.grpc.start()
        if self.settings.metrics_port is not None:
            self.metrics_http = MetricsHttpServer(
                self.metrics.render, host=self.settings.host, port=self.settings.metrics_port
            )
            self.metrics_http.start()
            log.info("metrics listening", extra={"port": self.metrics_http.port})
        try:
            await self.manager.store.ping()
        except StoreUnavailable as exc:
            # Serving anyway: steps answer HOLD until the store is back, which beats refusing.
            log.warning("session store unreachable at start", extra={"error": str(exc)})
        await self.grpc.set_serving()
        return port

    async def stop(self, grace_s: float | None = None) -> None:
        await self.grpc.stop(grace_s)
        await self.manager.aclose()
        if self.metrics_http is not None:
            self.metrics_http.stop()


def create_server(
    settings: SafeguardSettings,
    *,
    store: SessionStore | None = None,
    inference: InferenceClient | None = None,
) -> SafeguardServer:
    """Build the service from settings (``store``/``inference`` may be injected, e.g. to share a store)."""
    if inference is None and settings.inference_target:
        token = settings.inference_token.get_secret_value() if settings.inference_token else None
        inference = InferenceClient(
            settings.inference_target, token=token, max_message_bytes=settings.max_message_bytes
        )
    admin_token = settings.admin_token.get_secret_value() if settings.admin_token else None
    resolver = ArtifactResolver(
        admin_url=settings.admin_url,
        admin_token=admin_token,
        artifacts_dir=settings.artifacts_dir,
        cache_dir=settings.cache_dir,
    )
    manager = SessionManager(
        store or create_store(settings),
        resolver,
        inference,
        default_deadline_ms=settings.default_deadline_ms,
        max_deadline_ms=settings.max_deadline_ms,
        idle_evict_s=settings.session_ttl_s,
    )
    return SafeguardServer(settings, manager)
