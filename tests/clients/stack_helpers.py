"""The real services for client tests: a tiny seeded policy saved as a checkpoint, the inference and
safeguard gRPC servers on port 0 (in-process, on an event loop in a background thread, since
the clients are blocking), and session artifacts pinned to the policy's digest."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rewind.conformal import Calibration, CalibrationMode
from rewind.observation import CameraSpec
from rewind.policies.spec import read_spec
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings
from services.common.artifacts import ArtifactKind

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
# The middle of the Piper's joint ranges (J2 in [0, 3.14], J3 in [-2.967, 0]) and a half-open gripper.
MID_POSE = (0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02)


def arm_names(quantities: Sequence[str], prefix: str = "") -> tuple[str, ...]:
    return tuple(f"{prefix}{j}.{q}" for q in quantities for j in ARM_JOINTS)


def make_policy(
    path: Path,
    *,
    state_names: Sequence[str],
    action_names: Sequence[str],
    position_indices: Sequence[int],
    environment_state_dim: int = 0,
    cameras: Sequence[CameraSpec] = (),
    control_hz: float = 30.0,
    action_mean: Sequence[float] | None = None,
    chunk_size: int = 8,
    policy_id: str = "tiny/robot",
) -> Path:
    """A tiny seeded ACT checkpoint whose actions stay near ``action_mean`` (a policy that runs,
    not a good one)."""
    import torch

    from rewind.policies.base import PolicyKind
    from rewind.policies.checkpoint import PolicyMetadata, save_checkpoint
    from rewind.policies.configuration_act import ACTConfig, Backbone
    from rewind.policies.modeling_act import ACTModel
    from rewind.policies.normalization import Normalization, Stats

    s, d, e = len(state_names), len(action_names), environment_state_dim
    cfg = ACTConfig(
        kind=PolicyKind.ACT_CVAE,
        state_dim=s,
        action_dim=d,
        environment_state_dim=e,
        cameras=tuple(cameras),
        backbone=Backbone.SMALL_CNN if cameras else Backbone.NONE,
        chunk_size=chunk_size,
        d_model=16,
        n_heads=2,
        dim_feedforward=32,
        n_encoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=4,
    )
    torch.manual_seed(0)
    mean = np.asarray(action_mean if action_mean is not None else np.zeros(d), np.float32)
    norm = Normalization(
        state=Stats(np.zeros(s, np.float32), np.ones(s, np.float32)),
        action=Stats(mean, np.full(d, 0.01, np.float32)),
        environment_state=Stats(np.zeros(e, np.float32), np.ones(e, np.float32)) if e else None,
    )
    meta = PolicyMetadata(tuple(state_names), tuple(action_names), tuple(position_indices), control_hz)
    save_checkpoint(path, ACTModel(cfg), norm, meta, policy_id=policy_id)
    return path


def write_artifact(root: Path, kind: ArtifactKind, name: str, files: dict[str, bytes]) -> None:
    d = root / kind.value / name
    d.mkdir(parents=True, exist_ok=True)
    for f, data in files.items():
        (d / f).write_bytes(data)


def stage_session_artifacts(root: Path, policy: Path, *, threshold: float = 1e6) -> None:
    """A calibration "cal" and a checkpoint DB "db" for ``policy``: what a monitor session needs to
    open before the robot has been calibrated (the threshold is a placeholder, never reached)."""
    spec = read_spec(policy)
    cal = Calibration(
        mode=CalibrationMode.POOLED,
        alpha=0.01,
        n_scores=1000,
        threshold=threshold,
        trim=0,
        tide=TideSettings(action_scale=spec.action_scale),
        chunk_size=spec.chunk_size,
        policy_digest=spec.digest,
    )
    write_artifact(
        root, ArtifactKind.CALIBRATION, "cal", {"calibration.json": (cal.to_json() + "\n").encode()}
    )
    rng = np.random.default_rng(0)
    db = CheckpointDB(("slot0", "slot1"), normalize_rows(rng.normal(size=(2, spec.feature_dim))), spec.digest)
    tmp = root / "_db"
    db.save(tmp)
    write_artifact(
        root,
        ArtifactKind.CHECKPOINT_DB,
        "db",
        {f: (tmp / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files},
    )


@dataclass
class Services:
    safeguard: str  # host:port
    inference: str


class _Loop:
    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="services", daemon=True)
        self.thread.start()

    def run(self, coro: Any, timeout: float = 120.0) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)
        self.loop.close()


@contextmanager
def running_services(policy: Path, artifacts: Path) -> Iterator[Services]:
    """Real inference (serving ``policy``) and safeguard (local ``artifacts``) servers on port 0."""
    from services.inference.server import create_server as create_inference
    from services.inference.settings import InferenceSettings
    from services.safeguard.server import create_server as create_safeguard
    from services.safeguard.settings import SafeguardSettings

    loop = _Loop()
    try:

        async def start() -> tuple[Any, Any]:
            inference = create_inference(
                InferenceSettings(port=0, policies=str(policy), max_wait_ms=0.5, torch_threads=1)
            )
            await inference.start()
            safeguard = create_safeguard(
                SafeguardSettings(port=0, artifacts_dir=artifacts, inference_target=inference.address)
            )
            await safeguard.start()
            return inference, safeguard

        inference, safeguard = loop.run(start())
        try:
            yield Services(safeguard=safeguard.address, inference=inference.address)
        finally:

            async def stop() -> None:
                await safeguard.stop(0)
                await inference.stop(0)

            loop.run(stop())
    finally:
        loop.close()
