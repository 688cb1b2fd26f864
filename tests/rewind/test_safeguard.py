"""SafeguardSession decisions (Algorithm 1), trajectories, config overrides, input validation."""

import math

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.safeguard import (
    Decision,
    DecisionKind,
    NoPeakPolicy,
    SafeguardConfig,
    SafeguardSession,
    plan_trajectory,
)
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

D = 3


def cal(threshold: float = 0.5, k: int = 4) -> Calibration:
    return Calibration("pooled", 0.01, 1000, threshold, 0, TideSettings(np.ones(D, np.float32)), k, "p")


def db() -> CheckpointDB:
    return CheckpointDB(("a", "b"), np.eye(2, dtype=np.float32), "p")


def const(v: float, k: int = 4) -> np.ndarray:
    return np.full((k, D), v, np.float32)


FA = np.array([1.0, 0.0], np.float32)  # matches slot a
FB = np.array([0.0, 1.0], np.float32)  # matches slot b
ZERO = np.zeros(D, np.float32)
CFG = SafeguardConfig.paper(control_hz=10.0, peak_gap_s=0.2, cooldown_s=0.3, gripper_dims=(2,),
                      max_joint_speed_rad_s=1.0, max_gripper_speed_m_s=0.1)  # fmt: skip


def test_plan_trajectory_respects_per_dim_speed() -> None:
    start = np.array([0.0, 0.0, 0.0], np.float32)
    target = np.array([1.0, -0.25, 0.02], np.float32)
    traj = plan_trajectory(start, target, np.array([0.1, 0.1, 0.001]))
    assert traj.shape == (20, 3)  # gripper 0.02 at 0.001/step is the slowest
    steps = np.abs(np.diff(np.concatenate([start[None], traj]), axis=0))
    assert (steps <= np.array([0.1, 0.1, 0.001]) + 1e-7).all()
    np.testing.assert_array_equal(traj[-1], target)
    assert plan_trajectory(target, target, np.ones(3)).shape == (1, 3)


def run_until_respawn(session: SafeguardSession) -> Decision:
    # slot a peaks at step 0, slot b at step 1; consistent chunks; then a jump at step 5
    for t in range(5):
        d = session.step(const(0.1 * t), FA if t == 0 else FB if t == 1 else (FA + FB), ZERO + 0.1 * t)
        assert d.kind is DecisionKind.ACT
        assert not d.failing
    return session.step(const(5.0), FA + FB, ZERO + 0.4)


def test_respawn_then_trajectory_then_cooldown() -> None:
    s = SafeguardSession(CFG, cal(), db())
    d = run_until_respawn(s)
    assert d.kind is DecisionKind.RESPAWN
    assert d.failing
    assert d.respawn is not None
    assert d.respawn.slot_name == "b"
    assert d.respawn.slot_index == 1
    target = d.respawn.target_action
    w = np.exp(-0.01)
    np.testing.assert_allclose(target, 0.1 * w / (1 + w), rtol=1e-6)  # ensembled action of step 1
    n = d.respawn.trajectory.shape[0]
    rows = [d.action]
    for _ in range(n - 1):
        d2 = s.step(None, None, rows[-1])  # no chunk needed while the arm is driven
        assert d2.kind is DecisionKind.RESPAWN
        assert d2.respawn is None
        rows.append(d2.action)
    np.testing.assert_array_equal(np.array(rows), d.respawn.trajectory)
    assert s.needs_chunk
    # ensembler was reset: the first chunk after the trajectory has no overlap
    d3 = s.step(const(9.0), FA + FB, target)
    assert math.isnan(d3.tide)
    assert d3.kind is DecisionKind.ACT
    # cooldown: a failing step does not respawn again
    d4 = s.step(const(0.0), FA + FB, target)
    assert d4.failing
    assert d4.kind is DecisionKind.ACT
    assert "cooldown" in d4.reason
    assert s.respawn_count == 1
    # slot data was kept across the respawn
    assert s._tracker.best_step.tolist() == [0, 1]


@pytest.mark.parametrize(
    ("policy", "kind"),
    [
        (NoPeakPolicy.ACT, DecisionKind.ACT),
        (NoPeakPolicy.HOLD, DecisionKind.HOLD),
        (NoPeakPolicy.RESPAWN_START, DecisionKind.RESPAWN),
    ],
)
def test_no_peak_policies(policy: NoPeakPolicy, kind: DecisionKind) -> None:
    s = SafeguardSession(CFG.with_overrides({"no_peak_policy": policy.value}), cal(), None)
    start = np.array([0.5, 0.5, 0.01], np.float32)
    s.step(const(0.0), None, start)
    d = s.step(const(3.0), None, ZERO)
    assert d.failing
    assert d.kind is kind
    if kind is DecisionKind.HOLD:
        np.testing.assert_array_equal(d.action, ZERO)
        again = s.step(const(0.0), None, ZERO + 1)
        assert again.kind is DecisionKind.HOLD
        assert "no peaked slot" in again.reason
        np.testing.assert_array_equal(again.action, ZERO)  # holds where it stopped
        s.reset_episode()
        assert s.step(const(0.0), None, ZERO).kind is DecisionKind.ACT
    if kind is DecisionKind.RESPAWN:
        assert d.respawn.slot_index == -1
        np.testing.assert_array_equal(d.respawn.target_action, start)


def test_verification_failure_holds_with_reason() -> None:
    s = SafeguardSession(
        CFG.with_overrides({"verify_after_respawn": "true", "verify_min_similarity": 0.9}), cal(), db()
    )
    d = run_until_respawn(s)
    for _ in range(d.respawn.trajectory.shape[0] - 1):
        s.step(None, None, ZERO)
    h = s.step(const(0.0), FA, ZERO)  # similarity to b is 0 < 0.9
    assert h.kind is DecisionKind.HOLD
    assert "gate" in h.reason
    assert "'b'" in h.reason
    ok = SafeguardSession(CFG.with_overrides({"verify_after_respawn": True}), cal(), db())
    d = run_until_respawn(ok)
    for _ in range(d.respawn.trajectory.shape[0] - 1):
        ok.step(None, None, ZERO)
    assert ok.step(const(0.0), FB, ZERO).kind is DecisionKind.ACT


def test_similarity_gates_block_unconfident_slots() -> None:
    gated = db().with_gates(np.array([0.5, 1.5], np.float32))  # slot b can never pass
    s = SafeguardSession(CFG.with_overrides({"use_similarity_gates": True}), cal(), gated)
    d = run_until_respawn(s)
    assert d.respawn is not None
    assert d.respawn.slot_name == "a"
    with pytest.raises(ValueError, match="gates"):
        SafeguardSession(CFG.with_overrides({"use_similarity_gates": True}), cal(), db())


def test_bad_input_raises_without_state_change() -> None:
    s = SafeguardSession(CFG, cal(), db())
    s.step(const(0.0), FA, ZERO)
    before = s.to_bytes()
    bad = [
        (const(np.nan), FA, ZERO),
        (const(0.0, k=3), FA, ZERO),
        (const(0.0), np.zeros(2, np.float32), ZERO),
        (const(0.0), np.ones(3, np.float32), ZERO),
        (const(0.0), FA, np.array([np.inf, 0, 0], np.float32)),
        (None, FA, ZERO),
        (const(0.0).astype(np.int32), FA, ZERO),
    ]
    for chunk, feat, pos in bad:
        with pytest.raises((ValueError, TypeError)):
            s.step(chunk, feat, pos)
        assert s.to_bytes() == before
    assert s.step_index == 1


def test_config_validation_and_overrides() -> None:
    c = SafeguardConfig().with_overrides({"peak_gap_s": "2", "cooldown_s": 0, "gripper_dims": "6,13",
                                          "execution": "queue", "n_execute": 10.0})  # fmt: skip
    assert c.peak_gap_steps == 60
    assert c.gripper_dims == (6, 13)
    assert c.n_execute == 10
    with pytest.raises(ValueError, match="unknown"):
        SafeguardConfig().with_overrides({"peak_gap": 1.0})
    with pytest.raises(ValueError, match="control_hz"):
        SafeguardConfig().with_overrides({"control_hz": -1})
    with pytest.raises(ValueError, match="bool"):
        SafeguardConfig().with_overrides({"verify_after_respawn": "maybe"})
    with pytest.raises(ValueError, match="integer"):
        SafeguardConfig().with_overrides({"n_execute": 2.5})
    with pytest.raises(ValueError, match="n_execute"):
        SafeguardConfig(n_execute=3)
    with pytest.raises(ValueError, match="calibration"):
        SafeguardSession(SafeguardConfig(execution="queue", n_execute=2), cal(), None)
    with pytest.raises(ValueError, match="gripper_dims"):
        SafeguardSession(SafeguardConfig(gripper_dims=(5,)), cal(), None)


def test_time_varying_threshold_is_applied_per_step() -> None:
    band = Calibration("time_varying", 0.1, 10, 1.0, 0, TideSettings(np.ones(D, np.float32)), 4, "p",
                       band_mean=np.array([0.0, 0.0, 10.0]), band_scale=np.ones(3))  # fmt: skip
    s = SafeguardSession(CFG, band, None)
    assert s.step(const(0.0), None, ZERO).threshold == 1.0
    assert s.step(const(2.0), None, ZERO).failing  # 4 > 0 + 1 * 1
    s.reset_episode()
    s.step(const(0.0), None, ZERO)
    s.step(const(0.0), None, ZERO)
    d = s.step(const(2.0), None, ZERO)
    assert d.threshold == 11.0
    assert not d.failing


# --- bounds on respawn trajectories and durations (issue 14, items 4 and 7) ---------------------


def test_an_absurd_position_at_an_alarm_holds_instead_of_planning() -> None:
    s = SafeguardSession(CFG, cal(), db())
    for t in range(5):
        s.step(const(0.1 * t), FA if t == 0 else FB if t == 1 else (FA + FB), ZERO + 0.1 * t)
    far = np.full(D, 1e4, np.float32)  # a corrupt proprio reading: 1e4 rad from the target
    d = s.step(const(5.0), FA + FB, far)
    assert d.kind is DecisionKind.HOLD
    assert d.failing
    assert d.respawn is None
    assert "max_respawn_s" in d.reason
    np.testing.assert_array_equal(d.action, far)
    state = s.to_bytes()
    assert len(state) < 2048
    # The HOLD survives a restore, reason and all, and stays a HOLD.
    back = SafeguardSession(CFG, cal(), db())
    back.load_bytes(state)
    again = back.step(const(5.0), FA + FB, far)
    assert again.kind is DecisionKind.HOLD
    assert again.reason == s.step(const(5.0), FA + FB, far).reason


def test_max_respawn_s_bounds_the_trajectory_length() -> None:
    cfg = SafeguardConfig.paper(
        control_hz=10.0, peak_gap_s=0.2, gripper_dims=(2,), max_joint_speed_rad_s=1.0,
        max_gripper_speed_m_s=0.1, max_respawn_s=3.0,
    )  # fmt: skip
    for offset, kind in ((2.5, DecisionKind.RESPAWN), (3.5, DecisionKind.HOLD)):
        s = SafeguardSession(cfg, cal(), db())
        for t in range(5):
            s.step(const(0.1 * t), FA if t == 0 else FB if t == 1 else (FA + FB), ZERO + 0.1 * t)
        pos = np.array([0.1 + offset, 0.0, 0.0], np.float32)  # joint 0: `offset` rad at 1 rad/s
        d = s.step(const(5.0), FA + FB, pos)
        assert d.kind is kind, d.reason
        if d.respawn is not None:
            assert d.respawn.trajectory.shape[0] <= 30


def test_state_keeps_a_trajectory_as_its_ends_and_rebuilds_it_exactly() -> None:
    s = SafeguardSession(CFG, cal(), db())
    for t in range(5):
        s.step(const(0.1 * t), FA if t == 0 else FB if t == 1 else (FA + FB), ZERO + 0.1 * t)
    size_before = len(s.to_bytes())
    d = s.step(const(5.0), FA + FB, np.array([2.0, -1.0, 0.05], np.float32))
    assert d.respawn is not None
    traj = d.respawn.trajectory
    assert traj.shape[0] > 10
    assert len(s.to_bytes()) == size_before  # independent of the trajectory's length
    rows = [d.action]
    while len(rows) < traj.shape[0]:
        restored = SafeguardSession(CFG, cal(), db())
        restored.load_bytes(s.to_bytes())
        a, b = s.step(None, None, rows[-1]), restored.step(None, None, rows[-1])
        np.testing.assert_array_equal(a.action, b.action)
        rows.append(a.action)
    np.testing.assert_array_equal(np.array(rows), traj)  # bit for bit the planned rows


def test_respawn_settle_holds_the_target_before_the_policy_resumes() -> None:
    settled = CFG.with_overrides({"respawn_settle_s": "0.3"})  # 3 steps at 10 Hz
    assert (settled.settle_steps, CFG.settle_steps, SafeguardConfig.paper().settle_steps) == (3, 0, 0)
    plain, s = SafeguardSession(CFG, cal(), db()), SafeguardSession(settled, cal(), db())
    target = np.array([2.0, -1.0, 0.05], np.float32)
    for session in (plain, s):
        for t in range(5):
            session.step(const(0.1 * t), FA if t == 0 else FB if t == 1 else (FA + FB), ZERO + 0.1 * t)
    line = plain.step(const(5.0), FA + FB, target).respawn
    d = s.step(const(5.0), FA + FB, target)
    assert d.respawn is not None
    assert line is not None
    traj, n = d.respawn.trajectory, line.trajectory.shape[0]
    assert traj.shape[0] == n + 3
    np.testing.assert_array_equal(traj[:n], line.trajectory)  # the same line, then the target held
    np.testing.assert_array_equal(traj[n:], np.repeat(traj[n - 1 : n], 3, axis=0))
    rows = [d.action]
    while len(rows) < traj.shape[0]:  # the state round trip rebuilds the settle rows too
        restored = SafeguardSession(settled, cal(), db())
        restored.load_bytes(s.to_bytes())
        a, b = s.step(None, None, rows[-1]), restored.step(None, None, rows[-1])
        assert a.kind is DecisionKind.RESPAWN
        np.testing.assert_array_equal(a.action, b.action)
        rows.append(a.action)
    np.testing.assert_array_equal(np.array(rows), traj)
    assert s.needs_chunk
    assert s.step(const(0.0), FA + FB, rows[-1]).kind is DecisionKind.ACT  # then the policy again
    with pytest.raises(ValueError, match="respawn_settle_s must be finite and >= 0"):
        SafeguardConfig(respawn_settle_s=-0.1)


@pytest.mark.parametrize("key", ["peak_gap_s", "cooldown_s", "ladder_window_s", "max_respawn_s"])
def test_durations_that_overflow_the_step_counters_are_refused(key: str) -> None:
    with pytest.raises(ValueError, match=key):
        SafeguardConfig().with_overrides({key: 1e308})
    with pytest.raises(ValueError, match="below 2147483647 steps"):
        SafeguardConfig(control_hz=1e9)  # every duration in steps overflows at this rate
    with pytest.raises(ValueError, match="retry_jitter_rad"):
        SafeguardConfig(retry_jitter_rad=1e308)


def _after_respawn(s: SafeguardSession) -> None:
    d = run_until_respawn(s)
    assert d.respawn is not None
    row = d.action
    for _ in range(d.respawn.trajectory.shape[0] - 1):
        row = s.step(None, None, row).action


def _varied(t: int, k: int = 4) -> np.ndarray:
    # rows that differ from each other and from step to step, too little for TIDE to fire
    return (0.3 + 1e-3 * np.arange(k)[:, None] + 1e-4 * t + np.zeros((k, D))).astype(np.float32)


def test_retry_n_execute_runs_the_chunks_open_loop_after_a_respawn() -> None:
    import dataclasses

    s = SafeguardSession(dataclasses.replace(CFG, retry_n_execute=2), cal(), db())
    plain = SafeguardSession(CFG, cal(), db())
    for session in (s, plain):
        _after_respawn(session)
    chunks = [_varied(t) for t in range(6)]
    got = [s.step(c, FA + FB, ZERO).action.copy() for c in chunks]
    ens = [plain.step(c, FA + FB, ZERO).action.copy() for c in chunks]
    # steps 0-1 execute rows 0-1 of chunk 0, steps 2-3 rows 0-1 of chunk 2, ...
    want = [chunks[2 * (i // 2)][i % 2] for i in range(6)]
    np.testing.assert_array_equal(np.array(got), np.array(want))
    assert not np.array_equal(np.array(ens), np.array(want))  # the ensemble would not
    # before any respawn the session executes the ensemble, as the plain one does
    fresh, ref = (
        SafeguardSession(dataclasses.replace(CFG, retry_n_execute=2), cal(), db()),
        SafeguardSession(CFG, cal(), db()),
    )
    for t, c in enumerate(chunks):
        np.testing.assert_array_equal(fresh.step(c, FA, ZERO + t).action, ref.step(c, FA, ZERO + t).action)


def test_retry_n_execute_survives_the_state_round_trip_and_v3_states_load() -> None:
    import dataclasses
    import struct
    import zlib

    cfg = dataclasses.replace(CFG, retry_n_execute=3)
    s = SafeguardSession(cfg, cal(), db())
    _after_respawn(s)
    s.step(_varied(0), FA + FB, ZERO)  # mid-plan: row 0 of 3 executed
    restored = SafeguardSession.from_bytes(s.to_bytes(), cfg, cal(), db())
    for t in range(1, 7):
        a, b = s.step(_varied(t), FA + FB, ZERO), restored.step(_varied(t), FA + FB, ZERO)
        np.testing.assert_array_equal(a.action, b.action)
    assert s.to_bytes() == restored.to_bytes()
    # A v3 state (no retry section) from before the field existed: loads, no retry running.
    fresh = SafeguardSession(cfg, cal(), db())
    fresh.step(_varied(0), FA, ZERO)
    v4 = fresh.to_bytes()
    hdr = struct.calcsize("<4sHIIIIBIqqBBBBIIiiiidddqqBiqqBi")
    body = bytearray(v4[:hdr]) + v4[hdr + struct.calcsize("<Bi") : -4]
    struct.pack_into("<H", body, 4, 3)
    v3 = bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))
    old = SafeguardSession.from_bytes(v3, cfg, cal(), db())
    assert old.to_bytes() == v4


def test_retry_n_execute_is_validated() -> None:
    with pytest.raises(ValueError, match="retry_n_execute"):
        SafeguardConfig(retry_n_execute=-1)
    with pytest.raises(ValueError, match="retry_n_execute"):
        SafeguardConfig(execution="queue", n_execute=5, retry_n_execute=5)
    with pytest.raises(ValueError, match="chunk size"):
        SafeguardSession(SafeguardConfig(retry_n_execute=5), cal(k=4), db())
    assert SafeguardConfig().with_overrides({"retry_n_execute": "25"}).retry_n_execute == 25
    assert SafeguardConfig.paper().retry_n_execute == 0
