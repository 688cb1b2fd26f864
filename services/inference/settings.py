"""Runtime settings of the inference service (environment: ``REWIND_INFERENCE_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.common.settings import GrpcServiceSettings


class InferenceSettings(GrpcServiceSettings):
    """policies: comma-separated checkpoint directories; the first is the default policy unless
    ``default_policy`` names another. max_batch / max_wait_ms: dynamic batching across concurrent
    requests (a batch runs as soon as it is full or its oldest request waited max_wait_ms).
    """

    model_config = SettingsConfigDict(env_prefix="REWIND_INFERENCE_", extra="ignore")

    policies: str = ""
    default_policy: str | None = None
    device: str = "cpu"
    max_batch: int = Field(default=32, ge=1, le=1024)
    max_wait_ms: float = Field(default=2.0, ge=0.0, le=1000.0)
    # torch intra-op threads (None: torch's default). The executor itself is one thread.
    torch_threads: int | None = Field(default=None, ge=1)
    # At load, time each policy's batch-1 call on one thread and on torch_threads and keep the
    # faster for batch-1 calls (rewind.policies.threads); CPU only.
    tune_threads: bool = True

    @property
    def policy_paths(self) -> list[Path]:
        return [Path(p.strip()) for p in self.policies.split(",") if p.strip()]
