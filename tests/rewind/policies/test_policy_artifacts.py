"""The shipped models verify, and their calibration and checkpoint DB pin the same digest."""

from __future__ import annotations

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.observation import Observation
from rewind.policies import load_policy, read_spec
from rewind.policies.artifacts import DEFAULT_POLICY, list_shipped, shipped_policy
from rewind.templates import CheckpointDB

SHIPPED = list_shipped()


def test_default_policy_is_shipped() -> None:
    assert DEFAULT_POLICY in SHIPPED
    with pytest.raises(FileNotFoundError, match="available"):
        shipped_policy("pick_place/nonexistent")


@pytest.mark.parametrize("policy_id", SHIPPED)
def test_shipped_artifacts_are_consistent(policy_id: str) -> None:
    shipped = shipped_policy(policy_id)
    spec = read_spec(shipped.checkpoint)
    assert spec.policy_id == policy_id
    # Every calibration shipped beside it (alpha 0.001, alpha 0.05, smoothed) pins this policy.
    root = shipped.calibration_pooled.parent
    paths = sorted(p for name in ("pooled.json", "episode_max.json") for p in root.glob(f"**/{name}"))
    assert shipped.calibration_pooled in paths
    assert root / "smoothed" / "pooled.json" in paths
    for path in paths:
        cal = Calibration.load(path)
        # None that never alarms: `rewind calibrate` refuses to write an infinite threshold.
        assert np.isfinite(cal.threshold), path
        assert cal.policy_digest == spec.digest
        assert cal.chunk_size == spec.chunk_size
        np.testing.assert_allclose(cal.tide.action_scale, spec.action_scale)
    db = CheckpointDB.load(shipped.checkpoint_db)
    assert db.policy_digest == spec.digest
    assert db.feature_dim == spec.feature_dim


def test_default_policy_predicts() -> None:
    policy = load_policy(shipped_policy().checkpoint)
    spec = policy.spec
    obs = Observation(
        state=np.zeros(spec.state_size, np.float32),
        environment_state=np.zeros(spec.environment_state_size, np.float32),
    )
    chunk, feature = policy.predict_chunk(obs)
    assert chunk.shape == (spec.chunk_size, spec.action_size)
    assert feature.shape == (spec.feature_dim,)
    assert np.isfinite(chunk).all()
