"""Runtime settings shared by every service; each service subclasses with its own env prefix.

Only settings modules read the environment (``REWIND_<SERVICE>_...``).
"""

from __future__ import annotations

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class GrpcServiceSettings(BaseSettings):
    """Settings of a gRPC service. Subclasses set ``model_config`` with their env prefix."""

    model_config = SettingsConfigDict(env_prefix="REWIND_", extra="ignore")

    # Loopback unless configured: a robot safeguard must not appear on every interface by accident.
    host: str = "127.0.0.1"
    port: int = Field(default=0, ge=0, le=65535)
    # Bearer token required on every RPC but health checks. None disables auth (local demo only).
    auth_token: SecretStr | None = None
    max_message_bytes: int = Field(default=8 * 1024 * 1024, gt=0)
    # The clients ping every 10 s; the server must tolerate that or it sends GOAWAY (too_many_pings).
    keepalive_min_ping_interval_ms: int = Field(default=10_000, gt=0)
    shutdown_grace_s: float = Field(default=5.0, ge=0)
    # SO_REUSEPORT on the listening socket: several processes serve one port (the safeguard's
    # workers set it). Off by default, so that a second server on a taken port fails to bind.
    reuse_port: bool = False
    log_level: str = "INFO"
    log_json: bool = True
