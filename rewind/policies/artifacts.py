"""The shipped models (package data under ``rewind/artifacts/<task>/<name>/``).

Each shipped directory is a policy checkpoint (``config.json``, ``model.safetensors``,
``manifest.json``) with its calibrations (``calibration/pooled.json``, ``calibration/smoothed/pooled.json``,
``calibration/alpha_0.05/``, the detector suite ``calibration/detectors.json``) and checkpoint DBs (``checkpoint_db/``), all pinned to the
policy's digest. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rewind.policies.spec import MANIFEST_FILE

ARTIFACTS_ROOT = Path(__file__).resolve().parents[1] / "artifacts"
DEFAULT_POLICY = "pick_place/act"


@dataclass(frozen=True, slots=True)
class ShippedPolicy:
    """Paths of one shipped model and what belongs to it."""

    policy_id: str
    checkpoint: Path
    calibration_pooled: Path
    checkpoint_db: Path


def shipped_policy(policy_id: str = DEFAULT_POLICY) -> ShippedPolicy:
    """The shipped model ``<task>/<name>``; raises FileNotFoundError naming what is available."""
    parts = policy_id.split("/")
    if len(parts) != 2 or not all(p.isidentifier() for p in parts):
        raise ValueError(f"policy id must be '<task>/<name>', got {policy_id!r}")
    root = ARTIFACTS_ROOT / parts[0] / parts[1]
    if not (root / MANIFEST_FILE).is_file():
        raise FileNotFoundError(f"no shipped policy {policy_id!r}; available: {list_shipped()}")
    return ShippedPolicy(
        policy_id=policy_id,
        checkpoint=root,
        calibration_pooled=root / "calibration" / "pooled.json",
        checkpoint_db=root / "checkpoint_db",
    )


def list_shipped() -> list[str]:
    return sorted(
        f"{p.parent.parent.name}/{p.parent.name}" for p in ARTIFACTS_ROOT.glob(f"*/*/{MANIFEST_FILE}")
    )
