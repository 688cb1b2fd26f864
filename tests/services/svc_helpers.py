"""Helpers for the service tests: tiny calibrations and checkpoint DBs, synthetic episodes."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
from rewind.api.v1 import safeguard_service_pb2_grpc as sg_grpc
from rewind.conformal import Calibration, CalibrationMode
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings
from services.common.artifacts import ArtifactKind, artifact_digest
from services.common.channel import aio_channel
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings

REPO = Path(__file__).resolve().parents[2]
TINY_POLICY = REPO / "tests" / "artifacts" / "policies" / "act_cvae_tiny" / "checkpoint"


def make_calibration(digest: str, *, action_dim: int, chunk_size: int, threshold: float) -> Calibration:
    return Calibration(
        mode=CalibrationMode.POOLED,
        alpha=0.01,
        n_scores=1000,
        threshold=threshold,
        trim=0,
        tide=TideSettings(action_scale=np.ones(action_dim, dtype=np.float32)),
        chunk_size=chunk_size,
        policy_digest=digest,
    )


def make_db(digest: str, *, feature_dim: int, n_slots: int = 2, seed: int = 0) -> CheckpointDB:
    rng = np.random.default_rng(seed)
    return CheckpointDB(
        slot_names=tuple(f"slot{i}" for i in range(n_slots)),
        templates=normalize_rows(rng.normal(size=(n_slots, feature_dim))),
        policy_digest=digest,
    )


def db_files(db: CheckpointDB, tmp: Path) -> dict[str, bytes]:
    db.save(tmp)
    return {f: (tmp / f).read_bytes() for f in ArtifactKind.CHECKPOINT_DB.files}


def cal_files(cal: Calibration) -> dict[str, bytes]:
    return {"calibration.json": (cal.to_json() + "\n").encode()}


def write_local(root: Path, kind: ArtifactKind, name: str, files: dict[str, bytes]) -> str:
    d = root / kind.value / name
    d.mkdir(parents=True, exist_ok=True)
    for f, data in files.items():
        (d / f).write_bytes(data)
    return artifact_digest(files)


def write_suite_artifacts(
    root: Path, digest: str, *, progress_s: float, change: float, hz: float, action_dim: int = 3
) -> tuple[Calibration, CheckpointDB]:
    """A calibration holding the progress clock and the change score (a 3-D arm, index 2 the
    gripper, unless ``action_dim`` says otherwise; 3-step gate; 3-D features) as ``cal``, and a
    two-slot DB (``a``, ``b``: the first two feature axes) as ``db``, written under ``root``."""
    dets = DetectorSet(
        (
            DetectorThreshold(Detector.PROGRESS, progress_s, 0.02, 40, 0.02),
            DetectorThreshold(Detector.CHANGE, change, 0.02, 40, 0.02),
        ),
        0.04,
        control_hz=hz,
        gate_steps=3,
    )
    cal = Calibration(
        "episode_max",
        0.05,
        40,
        0.5,
        0,
        TideSettings(np.ones(action_dim, np.float32)),
        4,
        digest,
        detectors=dets,
    )
    db = CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], digest)
    write_local(root, ArtifactKind.CALIBRATION, "cal", cal_files(cal))
    write_local(root, ArtifactKind.CHECKPOINT_DB, "db", db_files(db, root / "_db_tmp"))
    return cal, db


async def open_guard_session(stub: sg_grpc.SafeguardServiceStub, overrides: dict[str, object]) -> str:
    """A guard session on ``write_suite_artifacts``' ``db`` and ``cal``, with ``overrides`` as strings."""
    req = sg_pb2.OpenSessionRequest(
        robot_id="arm", checkpoint_db="db", calibration="cal", mode=sg_pb2.SESSION_MODE_GUARD,
        config_overrides=[sg_pb2.ConfigOverride(key=k, string_value=str(v)) for k, v in overrides.items()],
    )  # fmt: skip
    return (await stub.OpenSession(req)).session_id


@contextlib.asynccontextmanager
async def safeguard_stub(
    root: Path, state_url: str = "memory://"
) -> AsyncIterator[sg_grpc.SafeguardServiceStub]:
    """A real safeguard service on port 0 over ``root``'s artifacts, and a stub to it."""
    server = create_server(SafeguardSettings(port=0, artifacts_dir=root, state_url=state_url))
    await server.start()
    channel = aio_channel(server.address)
    try:
        yield sg_grpc.SafeguardServiceStub(channel)
    finally:
        await channel.close()
        await server.stop(0)


@dataclass(frozen=True)
class Setup:
    """Artifacts in a local directory for a policy with K, D, d."""

    root: Path
    digest: str
    chunk_size: int
    action_dim: int
    feature_dim: int
    calibration: Calibration
    db: CheckpointDB


def local_setup(
    root: Path, digest: str, *, chunk_size: int, action_dim: int, feature_dim: int, threshold: float = 0.05
) -> Setup:
    cal = make_calibration(digest, action_dim=action_dim, chunk_size=chunk_size, threshold=threshold)
    db = make_db(digest, feature_dim=feature_dim)
    write_local(root, ArtifactKind.CALIBRATION, "cal", cal_files(cal))
    write_local(root, ArtifactKind.CHECKPOINT_DB, "db", db_files(db, root / "_db_tmp"))
    return Setup(root, digest, chunk_size, action_dim, feature_dim, cal, db)


def episode(setup: Setup, steps: int, *, seed: int = 0, jump_at: int | None = None):
    """Synthetic (chunk (K, D), feature (d,), proprio (D,)) float32 per step.

    A smooth plan whose chunks agree step to step; features sit near template 0 early on (so slot 0
    peaks) and wander later; ``jump_at`` shifts every chunk from then on (a TIDE spike: a failure).
    """
    rng = np.random.default_rng(seed)
    k, d, fd = setup.chunk_size, setup.action_dim, setup.feature_dim
    t0 = setup.db.templates[0]
    out = []
    for t in range(steps):
        times = (t + np.arange(k))[:, None] / 30.0
        chunk = np.sin(times + np.arange(d)[None, :]).astype(np.float32)
        if jump_at is not None and t >= jump_at:
            chunk = chunk + 1.0
        w = max(0.0, 1.0 - abs(t - 5) / 10.0)
        feature = (w * t0 + (1 - w) * rng.normal(size=fd) * 0.3 + 0.01).astype(np.float32)
        proprio = chunk[0].copy()
        out.append((chunk, feature, proprio))
    return out


def evaluate_request(sid: str, t: int, step):  # type: ignore[no-untyped-def]
    """The EvaluateRequest of step ``t`` of an `episode` (chunk, feature, proprio)."""
    from rewind.api.v1 import safeguard_service_pb2 as sg_pb2
    from services.common.tensors import encode_tensor

    c, f, p = step
    return sg_pb2.EvaluateRequest(
        session_id=sid,
        step_index=t,
        chunk=encode_tensor(c),
        feature=encode_tensor(f),
        proprio=encode_tensor(p),
    )


def reference(setup: Setup, steps):  # type: ignore[no-untyped-def]
    """What one in-process core decides on the same steps (the default configuration)."""
    from rewind.safeguard import SafeguardConfig, SafeguardSession

    core = SafeguardSession(SafeguardConfig(), setup.calibration, setup.db)
    return [core.step(*s) for s in steps]


def assert_same(d, ref, *, similarities: bool = False) -> None:  # type: ignore[no-untyped-def]
    """A wire Decision equals a core decision: kind, action, TIDE (and the slot similarities)."""
    from services.common.tensors import decode_tensor

    assert d.kind == int(ref.kind), d.reason
    np.testing.assert_array_equal(decode_tensor(d.action), ref.action)
    assert (np.isnan(d.tide) and np.isnan(ref.tide)) or d.tide == ref.tide
    if similarities:
        np.testing.assert_array_equal(np.asarray(d.slot_similarities, np.float32), ref.similarities)
