"""Session state to bytes and back: every future decision bit-identical; bad bytes rejected."""

import math

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.safeguard import Decision, SafeguardConfig, SafeguardSession
from rewind.tide import Aggregation, TideSettings


def same(a: Decision, b: Decision) -> bool:
    tide_equal = (math.isnan(a.tide) and math.isnan(b.tide)) or a.tide == b.tide
    plans_equal = (a.respawn is None) == (b.respawn is None) and (
        a.respawn is None
        or (
            a.respawn.slot_index == b.respawn.slot_index
            and np.array_equal(a.respawn.trajectory, b.respawn.trajectory)
            and a.respawn.reason == b.respawn.reason
        )
    )
    return (
        a.kind == b.kind
        and np.array_equal(a.action, b.action)
        and tide_equal
        and a.threshold == b.threshold
        and a.failing == b.failing
        and np.array_equal(a.similarities, b.similarities, equal_nan=True)
        and a.step_index == b.step_index
        and a.reason == b.reason
        and plans_equal
    )


def _cal(synth, threshold: float, **tide_kwargs) -> Calibration:
    tide = TideSettings(np.full(synth.D, 0.5, np.float32), **tide_kwargs)
    return Calibration("pooled", 0.001, 5000, threshold, 0, tide, synth.K, "policy-x")


@pytest.mark.parametrize(
    ("config", "tide_kwargs"),
    [
        (SafeguardConfig.paper(cooldown_s=0.5, max_joint_speed_rad_s=2.0), {"ema": 0.3, "step_decay": 0.95}),
        (SafeguardConfig.paper(verify_after_respawn=True, verify_min_similarity=0.99), {}),
        (
            SafeguardConfig.paper(execution="queue", n_execute=5, no_peak_policy="respawn_start"),
            {"aggregation": Aggregation.QUEUE, "n_execute": 5},
        ),
    ],
)
def test_restore_at_every_step_is_bit_identical(synth, slot_db, config, tide_kwargs) -> None:
    # Two injected failures: respawn, trajectory, cooldown (and hold after failed verification).
    ro = synth.make_rollout(5, 500, fail_at=260)
    cal = _cal(synth, 0.02, **tide_kwargs)
    a = SafeguardSession(config, cal, slot_db)
    b = SafeguardSession(config, cal, slot_db)
    position = ro.reference[0].copy()
    kinds = set()
    for t in range(500):
        feature = ro.features[t] if t % 7 else None  # some steps without a feature
        da = a.step(ro.chunks[t], feature, position)
        b = SafeguardSession.from_bytes(b.to_bytes(), config, cal, slot_db)
        db_ = b.step(ro.chunks[t], feature, position)
        assert same(da, db_), f"diverged at step {t}"
        kinds.add(da.kind)
        position = da.action
    assert a.to_bytes() == b.to_bytes()
    assert a.respawn_count >= 1
    assert len(kinds) >= 2


def test_rejects_corrupt_and_mismatched_state(synth, slot_db) -> None:
    cal = _cal(synth, 1.0)
    s = SafeguardSession(SafeguardConfig(), cal, slot_db)
    ro = synth.make_rollout(0, 5)
    for t in range(5):
        s.step(ro.chunks[t], ro.features[t], ro.reference[t])
    data = s.to_bytes()
    flipped = bytearray(data)
    flipped[40] ^= 1
    with pytest.raises(ValueError, match="checksum"):
        SafeguardSession.from_bytes(bytes(flipped), SafeguardConfig(), cal, slot_db)
    with pytest.raises(ValueError, match="short"):
        SafeguardSession.from_bytes(b"RWSS", SafeguardConfig(), cal, slot_db)
    with pytest.raises(ValueError, match="shapes"):
        SafeguardSession.from_bytes(data, SafeguardConfig(), cal, None)
    other = SafeguardSession(SafeguardConfig(), cal, slot_db)
    before = other.to_bytes()
    with pytest.raises(ValueError, match="checksum"):
        other.load_bytes(data[:-8] + data[-4:])
    assert other.to_bytes() == before  # failed load leaves the session untouched


def test_product_default_with_a_detector_suite_restores_bit_identically(synth, slot_db) -> None:
    """The default's extra state (progress clock, previous feature, gripper gate, ladder rung,
    respawn budget) survives to_bytes at every step: decisions stay identical."""
    import dataclasses

    from rewind.detectors import Detector, DetectorSet, DetectorThreshold

    ro = synth.make_rollout(3, 400, fail_at=200)
    dets = DetectorSet(
        (DetectorThreshold(Detector.PROGRESS, 0.4, 0.02, 40, 0.02), DetectorThreshold(Detector.CHANGE, 0.05, 0.02, 40, 0.02)),
        0.04, control_hz=30.0, gate_steps=5, change_from=3,
    )  # fmt: skip
    cal = dataclasses.replace(_cal(synth, 0.02), detectors=dets)
    for config in (
        SafeguardConfig(max_respawns=3),
        SafeguardConfig(respawn_target="ladder", retry_jitter_rad=0.05),
        SafeguardConfig(max_respawns=3, retry_n_execute=5),  # open-loop chunks after a respawn
    ):
        a = SafeguardSession(config, cal, slot_db)
        b = SafeguardSession(config, cal, slot_db)
        position = ro.reference[0].copy()
        fired = set()
        for t in range(400):
            feature = ro.features[t] if t % 11 else None
            chunk = ro.chunks[t] if a.needs_chunk or a.wants_feature else None
            da = a.step(chunk, feature, position)
            b = SafeguardSession.from_bytes(b.to_bytes(), config, cal, slot_db)
            db_ = b.step(chunk, feature, position)
            assert same(da, db_), f"diverged at step {t}"
            assert (da.detector, da.progress_s == da.progress_s and da.progress_s) == (
                db_.detector, db_.progress_s == db_.progress_s and db_.progress_s,
            )  # fmt: skip
            fired.add(da.detector)
            position = da.action
        assert a.to_bytes() == b.to_bytes()
        assert a.respawn_count >= 1
        assert fired - {""}
