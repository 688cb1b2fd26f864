"""A synthetic rollout generator shared by the safeguard tests (no policy, no sim).

The "policy" tracks a smooth joint trajectory: its chunk at step t is the next K reference
actions plus small noise, so consecutive chunks agree (low TIDE) until an injected failure,
after which every chunk is offset at random (inconsistent, high TIDE). The encoder feature
sweeps past each slot template in turn, peaking at ``slot_steps``.
"""

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from rewind.templates import CheckpointDB, normalize_rows

K, D, FEAT, HZ = 20, 14, 32, 30.0


@dataclass
class Rollout:
    chunks: np.ndarray  # (T, K, D) float32
    features: np.ndarray  # (T, FEAT) float32
    reference: np.ndarray  # (T + K, D) float32


def reference_path(n: int) -> np.ndarray:
    t = np.arange(n)[:, None] / HZ
    freq = np.linspace(0.2, 0.6, D)[None, :]
    return (0.4 * np.sin(freq * t) + 0.02 * np.arange(D)[None, :]).astype(np.float32)


def templates(n_slots: int = 3) -> np.ndarray:
    rng = np.random.default_rng(1234)
    q, _ = np.linalg.qr(rng.normal(size=(FEAT, n_slots + 1)))
    return normalize_rows(q.T[:n_slots])


def make_rollout(
    seed: int,
    length: int,
    fail_at: int | None = None,
    slot_steps: tuple[int, ...] = (40, 110, 180),
    noise: float = 0.002,
) -> Rollout:
    rng = np.random.default_rng(seed)
    ref = reference_path(length + K)
    chunks = np.empty((length, K, D), np.float32)
    for t in range(length):
        c = ref[t : t + K] + noise * rng.standard_normal((K, D))
        if fail_at is not None and t >= fail_at:
            c = c + 0.3 * rng.standard_normal((1, D)) + 0.05 * rng.standard_normal((K, D))
        chunks[t] = c
    tmpl = templates(len(slot_steps))
    base = np.random.default_rng(999).normal(size=FEAT) * 0.3
    feats = np.empty((length, FEAT), np.float32)
    for t in range(length):
        bumps = np.exp(-0.5 * ((t - np.asarray(slot_steps)) / 12.0) ** 2)
        feats[t] = base + bumps @ tmpl + 0.01 * rng.standard_normal(FEAT)
    return Rollout(chunks, feats, ref)


@pytest.fixture
def synth() -> SimpleNamespace:
    """The generator and its constants (fixtures rather than imports: conftest is not a module)."""
    return SimpleNamespace(K=K, D=D, FEAT=FEAT, HZ=HZ, make_rollout=make_rollout, templates=templates)


@pytest.fixture
def slot_db() -> CheckpointDB:
    return CheckpointDB(("reach", "grasp", "lift"), templates(3), "policy-x", (0, 1, 2))
