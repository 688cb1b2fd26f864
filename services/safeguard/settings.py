"""Runtime settings of the safeguard service (environment: ``REWIND_SAFEGUARD_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import SettingsConfigDict

from services.common.settings import GrpcServiceSettings


class SafeguardSettings(GrpcServiceSettings):
    """Where sessions live, where inference and the artifacts come from.

    state_url: ``memory://`` (embedded, one process) or ``redis://host:port/db``.
    inference_target: ``host:port`` of the inference service; None serves Evaluate only (the
        policy digest is then pinned from the calibration).
    admin_url: the admin service (``http://host:port``) to resolve and fetch checkpoint DBs and
        calibrations by version; artifacts_dir: a local directory used instead (or as well, for
        names the admin lacks): ``<dir>/checkpoint-dbs/<name>/checkpoint_db.{json,safetensors}``
        and ``<dir>/calibrations/<name>/calibration.json``, one version per name, which is also
        its ``production`` alias.
    cache_dir: where fetched artifacts are kept by digest (None: memory only).
    trace_length: decisions kept per session, live and in the history (18 000: ten minutes at
        30 Hz, the full trace of any ordinary episode; a longer one keeps its last ten minutes).
    history_max_sessions / history_max_age_s: a closed session stays in the history, with its
        trace and label, until it is one of more than ``history_max_sessions`` (the oldest go
        first) or older than ``history_max_age_s`` (None: no age limit). 0 sessions: no history.
    workers: worker processes serving the one port (``SO_REUSEPORT``; see
        `services.safeguard.workers`); more than 1 needs a shared store (``redis://``).
    """

    model_config = SettingsConfigDict(env_prefix="REWIND_SAFEGUARD_", extra="ignore")

    state_url: str = "memory://"
    session_ttl_s: float = Field(default=600.0, gt=0)
    trace_length: int = Field(default=18_000, ge=1)
    history_max_sessions: int = Field(default=200, ge=0)
    history_max_age_s: float | None = Field(default=7 * 24 * 3600.0, gt=0)
    # A store that does not answer within this makes the step a HOLD (it must fit a 33 ms tick).
    store_timeout_s: float = Field(default=0.25, gt=0)
    redis_prefix: str = "rewind"
    inference_target: str | None = None
    inference_token: SecretStr | None = None
    admin_url: str | None = None
    admin_token: SecretStr | None = None
    artifacts_dir: Path | None = None
    cache_dir: Path | None = None
    # Prometheus text on http://<host>:<metrics_port>/metrics (None: off; 0: any free port).
    metrics_port: int | None = Field(default=None, ge=0, le=65535)
    # Step deadline when the request says 0, and the most a request may ask for.
    default_deadline_ms: int = Field(default=33, gt=0)
    max_deadline_ms: int = Field(default=2_000, gt=0)
    workers: int = Field(default=1, ge=1, le=256)

    @field_validator("state_url")
    @classmethod
    def _known_scheme(cls, v: str) -> str:
        if not (v == "memory://" or v.startswith(("redis://", "rediss://", "unix://"))):
            raise ValueError("state_url must be memory:// or redis://host:port/db")
        return v

    @model_validator(mode="after")
    def _workers_share_a_store(self) -> SafeguardSettings:
        if self.workers > 1 and self.state_url == "memory://":
            raise ValueError(
                f"workers={self.workers} needs a session store the workers share: set "
                "REWIND_SAFEGUARD_STATE_URL=redis://host:port/db (the memory store lives in one process)"
            )
        return self
