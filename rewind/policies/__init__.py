"""Action-chunked policies: ACT with a CVAE or a flow-matching head.

Importing this package does not import torch (the spec reader and the rollout records are
torch-free); `load_policy` imports it when called.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from rewind.policies.base import CameraSpec, ChunkPolicy, PolicyKind, PolicySpec
from rewind.policies.spec import CheckpointError, read_spec

if TYPE_CHECKING:
    import torch

__all__ = [
    "CameraSpec",
    "CheckpointError",
    "ChunkPolicy",
    "PolicyKind",
    "PolicySpec",
    "load_policy",
    "read_spec",
]


def load_policy(path: str | Path, *, device: str | torch.device = "cpu") -> ChunkPolicy:
    """Load a verified checkpoint directory as a `ChunkPolicy` (raises CheckpointError).

    Rewind's own ACT checkpoints and ACTs imported from LeRobot (`rewind import-lerobot`) alike;
    a LeRobot ``pretrained_model/`` directory itself is refused with a pointer to the importer.
    """
    from rewind.policies.lerobot_act import LeRobotACTPolicy, is_imported_checkpoint

    if is_imported_checkpoint(path):
        return LeRobotACTPolicy.load(path, device=device)
    from rewind.policies.act_policy import ACTPolicy

    return ACTPolicy.load(path, device=device)
