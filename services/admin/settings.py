"""Runtime settings of the admin service (environment: ``REWIND_ADMIN_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.common.settings import GrpcServiceSettings


class AdminSettings(GrpcServiceSettings):
    """data_dir: artifact files and the SQLite catalogue (versions, aliases, jobs). auth_token
    (inherited): required on every write; also on reads when ``auth_reads``. state_url: the
    safeguard's Redis, for the sessions view (None: no sessions view unless a store is injected
    into ``create_app``).

    build_roots: directories whose datasets, policy checkpoints and annotation files server-side
    checkpoint-DB builds may read (JSON list in the environment, e.g. ``["/data", "/models"]``);
    empty disables builds. build_threads: torch threads of the (single) build worker.
    max_pending_builds: queued + running builds beyond which a new one is refused (429).
    """

    model_config = SettingsConfigDict(env_prefix="REWIND_ADMIN_", extra="ignore")

    data_dir: Path = Path("var/admin")
    auth_reads: bool = False
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, gt=0)
    state_url: str | None = None
    redis_prefix: str = "rewind"
    build_roots: list[Path] = Field(default_factory=list)
    build_threads: int = Field(default=2, ge=1, le=64)
    max_pending_builds: int = Field(default=8, ge=1)
