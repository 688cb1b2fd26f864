"""The detector suite (rewind.detectors) and the product default's recovery in SafeguardSession."""

import dataclasses
import json
import math

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.detectors import (
    Detector,
    DetectorSet,
    DetectorState,
    DetectorThreshold,
    SuiteRecord,
    calibrate_suite,
    first_alarm_step,
    fit_threshold,
    grip_series,
    hold_series,
    score_series,
    steady_mask,
    steps_since_gripper_motion,
    suite_scores,
)
from rewind.safeguard import DecisionKind, RespawnTarget, SafeguardConfig, SafeguardSession
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

D = 3  # two joints and a gripper (index 2)
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
FC = np.array([0.0, 0.0, 1.0], np.float32)


def detset(progress_s: float = 0.5, change: float = 0.5, tide: bool = False) -> DetectorSet:
    e = [DetectorThreshold(Detector.PROGRESS, progress_s, 0.02, 40, 0.02),
         DetectorThreshold(Detector.CHANGE, change, 0.02, 40, 0.02)]  # fmt: skip
    if tide:
        e.append(DetectorThreshold(Detector.TIDE, 0.5, 0.02, 40, 0.02))
    return DetectorSet(tuple(e), 0.06 if tide else 0.04, control_hz=HZ, gate_steps=3)


def suite_cal(dets: DetectorSet | None = None, trim: int = 0, tide_thr: float = 0.5) -> Calibration:
    return Calibration(
        "episode_max", 0.05, 40, tide_thr, trim, TideSettings(np.ones(D, np.float32)), 4, "p",
        detectors=detset() if dets is None else dets,
    )  # fmt: skip


def db3() -> CheckpointDB:
    return CheckpointDB(("a", "b", "c"), np.eye(3, dtype=np.float32), "p")


def cfg(**kw) -> SafeguardConfig:  # type: ignore[no-untyped-def]
    base = {
        "control_hz": HZ,
        "peak_gap_s": 0.1,
        "gripper_dims": (2,),
        "max_joint_speed_rad_s": 5.0,
        "max_gripper_speed_m_s": 1.0,
    }
    base.update(kw)
    return SafeguardConfig(**base)  # type: ignore[arg-type]


def chunk(x: float, g: float = 0.05) -> np.ndarray:
    return np.tile(np.array([x, x, g], np.float32), (4, 1))


def pos(x: float, g: float = 0.05) -> np.ndarray:
    return np.array([x, x, g], np.float32)


# --- the online state and its offline twin -----------------------------------------------------
def test_detector_state_progress_and_change() -> None:
    st = DetectorState(3, margin=1e-3)
    assert st.progress(0, math.inf, 1) == 0
    assert st.stage == 1
    assert st.progress(4, 1e-4) == 4  # below the margin: no progress
    assert st.progress(5, 0.01, 2) == 0
    assert st.stage == 2
    assert math.isnan(st.change(0, FA))  # no previous feature
    assert st.change(1, 2 * FA) == pytest.approx(0.0)
    assert st.change(2, FB) == pytest.approx(1.0)
    assert math.isnan(st.change(4, FB))  # step 3 had no feature: undefined, not a jump
    with pytest.raises(ValueError, match="non-zero"):
        st.change(5, np.zeros(3, np.float32))


def test_fit_threshold_is_the_conformal_rank_or_the_largest() -> None:
    maxima = np.arange(1, 101, dtype=float)  # n = 100
    t = fit_threshold(Detector.PROGRESS, maxima, 0.05)
    assert t.threshold == 96.0
    assert t.alpha_effective == 0.05
    small = fit_threshold(Detector.CHANGE, [0.3, 0.1, 0.2], 0.05)
    assert small.threshold == 0.3
    assert small.alpha_effective == pytest.approx(0.25)
    with pytest.raises(ValueError, match="at least one episode"):
        fit_threshold(Detector.CHANGE, [], 0.05)


def test_steady_mask_blinds_after_gripper_motion() -> None:
    p = np.zeros((10, 3), np.float32)
    a = np.zeros((10, 3), np.float32)
    a[4:, 2] = 0.05  # the gripper command moves at step 4
    m = steady_mask(p, a, (2,), eps=1e-3, steps=3)
    assert m.tolist() == [True] * 4 + [False] * 4 + [True] * 2


def _trace(n: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    feats = np.abs(rng.normal(size=(n, 3))).astype(np.float32) + 0.1
    feats[12:20] = feats[12]  # a stall
    feats[24] = FC * 5  # a jump
    positions = np.tile(pos(0.0), (n, 1))
    actions = positions.copy()
    return feats, positions, actions


def test_offline_scores_match_the_online_session() -> None:
    feats, positions, actions = _trace()
    dets = detset(progress_s=100.0, change=100.0)  # never alarms: compare the raw scores
    s = SafeguardSession(cfg(), suite_cal(dets), db3())
    online_p, online_c = [], []
    for t in range(feats.shape[0]):
        d = s.step(chunk(0.0), feats[t], positions[t])
        assert d.kind is DecisionKind.ACT
        online_p.append(d.progress_s)
        online_c.append(d.change)
    off = score_series(feats, db3().templates, control_hz=HZ)
    np.testing.assert_allclose(off.progress_s, online_p)
    np.testing.assert_allclose(off.change, online_c, equal_nan=True, rtol=1e-5, atol=1e-6)
    assert off.progress_s[19] >= 0.7  # the stall: at least seven steps without progress
    rec = SuiteRecord(np.zeros(feats.shape[0]), feats, positions, actions)
    sc = suite_scores(rec, db3().templates, control_hz=HZ, gripper_dims=(2,), gate_steps=3)
    t, which = first_alarm_step(sc, detset(progress_s=0.5, change=5.0), start=0)
    assert which == "progress"
    assert t == int(np.flatnonzero(off.progress_s > 0.5)[0])
    assert t <= 18
    t, which = first_alarm_step(sc, detset(progress_s=10.0, change=0.5), start=0)
    assert which == "change"
    assert t == 24


def test_the_decision_says_whether_the_gate_was_open_as_the_offline_mask() -> None:
    """``Decision.steady`` (kept in the service's trace) is the offline gate of `suite_scores`:
    what a fleet calibration of the change score from traces needs."""
    feats, _, _ = _trace()
    s = SafeguardSession(cfg(), suite_cal(detset(progress_s=100.0, change=100.0)), db3())
    grip = [0.05] * 6 + [0.05 + 0.01 * k for k in range(6)] + [0.11] * 18  # the gripper moves at 6..11
    steady, executed = [], []
    for t in range(feats.shape[0]):
        d = s.step(chunk(0.0, g=grip[t]), feats[t], pos(0.0, g=grip[t]))
        assert d.kind is DecisionKind.ACT
        steady.append(d.steady)
        executed.append(d.action)
    offline = steady_mask(
        np.stack([pos(0.0, g=g) for g in grip]), np.stack(executed), (2,), eps=1e-3, steps=3
    )
    assert steady == offline.tolist()
    assert not all(steady)
    assert any(steady)


def test_gate_from_leaves_the_startup_transient_out_of_the_gate_online_as_offline() -> None:
    """``gate_from``: gripper-command moves before that step (the first chunks' disagreement)
    do not close the gates; later moves do, as before. The session and the offline mask agree,
    and the setting survives the calibration file."""
    feats, _, _ = _trace()
    grip = [0.05, 0.06, 0.05, 0.07] + [0.07] * 8 + [0.08] + [0.07] * 17  # wobbles at 1..3, a blip at 12
    base = detset(progress_s=100.0, change=100.0)
    for gate_from in (-1, 8):
        dets = dataclasses.replace(base, gate_from=gate_from)
        assert DetectorSet.from_dict(dets.to_dict()) == dets
        s = SafeguardSession(cfg(), suite_cal(dets), db3())
        steady, executed = [], []
        for t in range(feats.shape[0]):
            d = s.step(chunk(0.0, g=grip[t]), feats[t], pos(0.0, g=grip[t]))
            steady.append(d.steady)
            executed.append(d.action)
        offline = steady_mask(
            np.stack([pos(0.0, g=g) for g in grip]), np.stack(executed), (2,), eps=1e-3, steps=3,
            from_step=gate_from,
        )  # fmt: skip
        assert steady == offline.tolist()
        # The executed (ensembled) command moves at 1..6 (the wobble), then at 12 and 16.
        if gate_from < 0:  # the wobble blinds the gate through the approach
            assert not any(steady[1:10])
        else:  # open through the approach
            assert all(steady[:12])
        assert not any(steady[12:20])  # a move after gate_from closes it as before
        assert all(steady[20:])
    assert "gate_from" not in base.to_dict()  # a file made before the setting reads as before


def _with_grip(dets: DetectorSet, grip_m: float) -> DetectorSet:
    g = DetectorThreshold(Detector.GRIP, grip_m, 0.02, 40, 0.02)
    return DetectorSet((*dets.entries, g), dets.alpha_total, control_hz=HZ, gate_steps=3, grip_gate_steps=2)


def _grip_run() -> tuple[list[float], list[float]]:
    """Commanded gripper and measured gripper per step: the robot closes the gripper at steps 4..7
    (the command moves; the fingers follow and stop on the object at 0.03 m), then holds; at
    step 16 the object is pulled out and the fingers close further under the same command."""
    command = [0.05] * 4 + [0.04, 0.03, 0.02, 0.0] + [0.0] * 22
    measured = [0.05] * 4 + [0.045, 0.035, 0.03, 0.03] + [0.03] * 8 + [0.012, 0.002] + [0.0] * 12
    return command, measured


def test_the_grip_score_matches_offline_and_sees_the_object_pulled_from_the_hand() -> None:
    feats, _, _ = _trace()
    command, measured = _grip_run()
    dets = _with_grip(detset(progress_s=100.0, change=100.0), 1.0)  # never alarms: raw scores
    s = SafeguardSession(cfg(), suite_cal(dets), db3())
    online, executed = [], []
    for t in range(feats.shape[0]):
        d = s.step(chunk(0.0, g=command[t]), feats[t], pos(0.0, g=measured[t]))
        assert d.kind is DecisionKind.ACT
        online.append(d.grip)
        executed.append(d.action)
    positions = np.stack([pos(0.0, g=m) for m in measured])
    steady = steady_mask(positions, np.stack(executed), (2,), eps=1e-3, steps=2)  # the grip gate's window
    offline = grip_series(positions, steady, (2,))
    np.testing.assert_array_equal(np.isnan(offline), np.isnan(online))
    np.testing.assert_allclose(offline, online, equal_nan=True)
    # The robot's own closing (the executed command moves at 4..10, the grip gate stays shut 2
    # more steps) is not scored; nor is step 0 (no previous position).
    assert np.isnan(online[4:13]).all()
    assert math.isnan(online[0])
    assert not np.isnan(online[13:]).any()
    assert online[16] == pytest.approx(0.018, abs=1e-6)  # the object pulled out: 18 mm at once
    assert np.nanmax(np.delete(np.asarray(online), [16, 17, 18])) < 1e-6  # nothing else moved
    # Offline and online name the same first alarm.
    rec = SuiteRecord(np.zeros(feats.shape[0]), feats, positions, np.stack(executed))
    sc = suite_scores(rec, db3().templates, control_hz=HZ, gripper_dims=(2,), gate_steps=3, grip_gate_steps=2)
    np.testing.assert_allclose(sc[Detector.GRIP], offline, equal_nan=True)
    t, which = first_alarm_step(sc, _with_grip(detset(progress_s=100.0, change=100.0), 0.005), start=0)
    assert (t, which) == (16, "grip")


def test_grip_alarms_on_the_step_the_fingers_move_under_a_steady_command() -> None:
    feats, _, _ = _trace()
    command, measured = _grip_run()
    s = SafeguardSession(cfg(), suite_cal(_with_grip(detset(progress_s=100.0, change=100.0), 0.005)), db3())
    for t in range(16):
        d = s.step(chunk(0.0, g=command[t]), feats[t], pos(0.0, g=measured[t]))
        assert d.kind is DecisionKind.ACT, (t, d.reason)
    d = s.step(chunk(0.0, g=command[16]), feats[16], pos(0.0, g=measured[16]))
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "grip"
    assert "gripper moved 18 mm in a step > 5 mm" in d.reason
    # The same finger motion while the gripper is being commanded is the robot's own grasp.
    s = SafeguardSession(cfg(), suite_cal(_with_grip(detset(progress_s=100.0, change=100.0), 0.005)), db3())
    for t in range(8):
        d = s.step(chunk(0.0, g=command[t]), feats[t], pos(0.0, g=measured[t]))
        assert d.kind is DecisionKind.ACT, (t, d.reason)
        assert math.isnan(d.grip) == (t == 0 or t >= 4)


def test_a_calibration_with_grip_round_trips_and_older_files_still_load(tmp_path) -> None:  # type: ignore[no-untyped-def]
    feats, _, _ = _trace()
    command, measured = _grip_run()
    positions = np.stack([pos(0.0, g=m) for m in measured])
    actions = np.stack([pos(0.0, g=c) for c in command])
    recs = [SuiteRecord(np.zeros(feats.shape[0]), feats, positions, actions)] * 3
    dset, _ = calibrate_suite(
        recs, db3().templates, ["progress", "change", "grip"], alpha_total=0.06, trim=0, control_hz=HZ,
        gripper_dims=(2,), gate_steps=3, grip_gate_steps=2,
    )  # fmt: skip
    assert dset.grip_gate_steps == 2
    assert dset.names == ("progress", "change", "grip")
    assert dset.threshold(Detector.GRIP) == pytest.approx(0.018, abs=1e-6)  # the largest of 3
    back = DetectorSet.from_dict(json.loads(dset.to_json()))
    assert back == dset
    assert detset().threshold(Detector.GRIP) == math.inf  # a suite without it never grip-alarms


def test_calibrate_suite_and_json_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    feats, positions, actions = _trace()
    recs = [
        SuiteRecord(np.full(30, 0.01 * i), feats[i % 3 :], positions[i % 3 :], actions[i % 3 :])
        for i in range(6)
    ]
    dset, tide = calibrate_suite(
        recs,
        db3().templates,
        ("progress", "change"),
        alpha_total=0.5,
        trim=2,
        control_hz=HZ,
        gripper_dims=(2,),
    )
    assert dset.names == ("progress", "change")
    assert [e.alpha for e in dset.entries] == [0.25, 0.25]
    maxima = [
        float(np.nanmax(score_series(r.features, db3().templates, control_hz=HZ).progress_s[2:]))
        for r in recs
    ]
    assert dset.threshold(Detector.PROGRESS) == fit_threshold(Detector.PROGRESS, maxima, 0.25).threshold
    assert dset.threshold(Detector.TIDE) == math.inf  # not in the set: never alarms
    assert tide.alpha == 0.5
    cal = suite_cal(dset)
    path = tmp_path / "detectors.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back == cal
    assert back.detectors == dset
    legacy = json.loads(path.read_text())
    del legacy["detectors"]
    assert Calibration.from_json(json.dumps(legacy)).detectors is None  # older files still load
    with pytest.raises(ValueError, match="malformed"):
        DetectorSet.from_dict({"entries": [], "alpha_total": 0.05})


def test_per_stage_scales_split_the_calibration_set() -> None:
    feats, positions, actions = _trace()
    recs = [SuiteRecord(np.zeros(30), feats, positions, actions) for _ in range(4)]
    dset, _ = calibrate_suite(
        recs, db3().templates, ("progress",), alpha_total=0.5, trim=0, control_hz=HZ, gripper_dims=(2,),
        per_stage=True,
    )  # fmt: skip
    assert len(dset.progress_scale) == 3
    assert min(dset.progress_scale) >= 0.5
    assert dset.entries[0].n_scores == 2  # the other half fixed the scales


# --- the product default in the session ---------------------------------------------------------
def test_progress_stall_respawns_to_the_start_pose() -> None:
    s = SafeguardSession(cfg(), suite_cal(), db3())
    d = s.step(chunk(0.2), FA, pos(0.2))
    for t in range(1, 6):  # no new similarity high: the clock runs
        d = s.step(chunk(0.2), FA, pos(0.2))
        assert d.kind is DecisionKind.ACT
        assert d.progress_s == pytest.approx(t / HZ)
    d = s.step(chunk(0.2), FA, pos(0.2))  # 0.6 s > 0.5 s
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "progress"
    assert d.failing
    assert d.respawn is not None
    assert d.respawn.slot_name == "start"
    np.testing.assert_array_equal(d.respawn.target_action, pos(0.2))
    assert "no progress for 0.60 s > 0.50 s" in d.reason


def test_change_alarms_only_while_the_grippers_are_steady() -> None:
    s = SafeguardSession(cfg(), suite_cal(), db3())
    for _ in range(5):
        assert s.step(chunk(0.1), FA, pos(0.1)).kind is DecisionKind.ACT
    d = s.step(chunk(0.1), FB, pos(0.1))
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "change"
    assert d.change == pytest.approx(1.0)
    # The same jump right after the gripper moved is the robot's own doing: no alarm.
    s = SafeguardSession(cfg(), suite_cal(), db3())
    for t in range(5):
        assert s.step(chunk(0.1, g=0.01 * t), FA, pos(0.1, g=0.01 * t)).kind is DecisionKind.ACT
    d = s.step(chunk(0.1, g=0.04), FB, pos(0.1, g=0.04))
    assert d.kind is DecisionKind.ACT
    assert not d.failing
    assert d.change == pytest.approx(1.0)


def test_no_alarm_before_the_calibrated_trim() -> None:
    s = SafeguardSession(cfg(), suite_cal(trim=8), db3())
    for _ in range(8):
        d = s.step(chunk(0.2), FA, pos(0.2))
        assert d.kind is DecisionKind.ACT
        assert not d.failing
    assert s.step(chunk(0.2), FA, pos(0.2)).detector == "progress"


def _stall_until_respawn(s: SafeguardSession, feature: np.ndarray, x: float, g: float) -> tuple[int, object]:
    for i in range(40):
        d = s.step(chunk(x, g), feature, pos(x, g))
        if d.kind is DecisionKind.RESPAWN:
            return i, d
    raise AssertionError("no respawn")


def test_ladder_skips_closed_gripper_checkpoints_then_steps_down() -> None:
    config = cfg(
        respawn_target=RespawnTarget.LADDER,
        ladder_window_s=2.0,
        gripper_open_min_m=0.04,
        max_joint_speed_rad_s=0.5,
    )
    two = CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], "p")
    s = SafeguardSession(config, suite_cal(detset(change=5.0)), two)  # progress alone
    s.step(chunk(0.1, 0.05), FA, pos(0.1, 0.05))  # slot a peaks with the gripper open
    s.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0))  # slot b peaks with the gripper (nearly) closed
    _, d = _stall_until_respawn(s, FB, 0.3, 0.0)
    assert d.respawn.slot_name == "a"  # type: ignore[attr-defined]  # b holds something: not a target
    while not s.needs_chunk:
        s.step(None, FA, pos(0.1, 0.05))
    _, d = _stall_until_respawn(s, FA, 0.1, 0.05)  # stalls again soon after: one rung lower
    assert d.respawn.slot_name == "start"  # type: ignore[attr-defined]


def test_respawn_forgets_later_slots_and_tracks_during_the_trajectory() -> None:
    config = cfg(respawn_target=RespawnTarget.LADDER, gripper_open_min_m=0.04, max_joint_speed_rad_s=0.5)
    s = SafeguardSession(config, suite_cal(detset(change=5.0)), db3())  # progress alone
    s.step(chunk(0.1), FA, pos(0.1))
    s.step(chunk(0.3), FB, pos(0.3))
    s.step(chunk(0.5, 0.0), FC, pos(0.5, 0.0))  # slot c peaks holding something
    _, d = _stall_until_respawn(s, FC, 0.5, 0.0)
    assert d.respawn.slot_name == "b"  # type: ignore[attr-defined]
    tr = s._tracker
    assert tr is not None
    assert tr.best_step[2] == -1
    assert tr.best_step[1] == 1
    assert s.wants_feature
    assert not s.needs_chunk
    s.step(None, FC, pos(0.5))  # a trajectory row: tracking goes on
    assert tr.best_step[2] >= 0
    # The paper keeps all slot data.
    p = SafeguardSession(SafeguardConfig.paper(HZ, peak_gap_s=0.1, gripper_dims=(2,)), suite_cal(), db3())
    assert p.config.forget_later_slots is False
    assert p.config.respawn_target is RespawnTarget.LATEST_PEAKED


def test_respawn_budget_then_hold() -> None:
    s = SafeguardSession(cfg(max_respawns=1), suite_cal(), db3())
    _stall_until_respawn(s, FA, 0.2, 0.05)
    while not s.needs_chunk:
        s.step(None, FA, pos(0.2))
    for _ in range(40):
        d = s.step(chunk(0.2), FA, pos(0.2))
        if d.kind is not DecisionKind.ACT:
            break
    assert d.kind is DecisionKind.HOLD
    assert "respawn budget" in d.reason
    assert d.detector == "progress"
    assert s.step(None, FA, pos(0.2)).kind is DecisionKind.HOLD  # sticky


def test_retry_jitter_is_seeded_and_for_stalls_only() -> None:
    def first_target(**kw):  # type: ignore[no-untyped-def]
        s = SafeguardSession(cfg(retry_jitter_rad=0.1, **kw), suite_cal(), db3())
        _, d = _stall_until_respawn(s, FA, 0.2, 0.05)
        return d.respawn.target_action  # type: ignore[attr-defined]

    a, b = first_target(), first_target()
    np.testing.assert_array_equal(a, b)
    assert 0 < np.abs(a[:2] - 0.2).max() <= 0.1
    assert a[2] == np.float32(0.05)


def test_tide_smoothing_survives_a_respawn_unless_asked() -> None:
    dets = detset(progress_s=100.0, change=100.0, tide=True)
    tide = TideSettings(np.ones(D, np.float32), ema=0.5)
    cal = Calibration("episode_max", 0.05, 40, 0.5, 0, tide, 4, "p", detectors=dets)
    for reset in (False, True):
        s = SafeguardSession(cfg(reset_statistic_on_respawn=reset), cal, db3())
        s.step(chunk(0.0), FA, pos(0.0))
        d = s.step(chunk(3.0), FA, pos(0.0))
        assert d.detector == "tide"
        assert math.isnan(s._stat.smoothed) is reset


def test_the_change_score_watches_from_its_own_calibrated_start() -> None:
    dets = DetectorSet(detset().entries, 0.04, control_hz=HZ, gate_steps=3, change_from=2)
    s = SafeguardSession(cfg(), suite_cal(dets, trim=8), db3())
    s.step(chunk(0.1), FA, pos(0.1))
    s.step(chunk(0.1), FA, pos(0.1))
    d = s.step(chunk(0.1), FB, pos(0.1))  # step 2 < trim 8, but >= change_from
    assert d.detector == "change"
    feats = np.stack([FA, FA, FB, FB]).astype(np.float32)
    sc = suite_scores(SuiteRecord(np.zeros(4), feats, np.tile(pos(0.1), (4, 1)), np.tile(pos(0.1), (4, 1))),
                      db3().templates, control_hz=HZ, gripper_dims=(2,), gate_steps=3)  # fmt: skip
    assert first_alarm_step(sc, dets, start=8) == (2, "change")
    late = DetectorSet(detset().entries, 0.04, control_hz=HZ, gate_steps=3)
    assert first_alarm_step(sc, late, start=8) == (None, "")


# --- observing only (monitor mode) ---------------------------------------------------------------
def test_observing_only_reports_every_alarm_scores_as_a_guard_and_always_acts() -> None:
    """``intervene=False``: the same scores, similarities and actions as a guarded session that
    never alarms, every alarm flagged as a guarded session flags it, and the decision stays ACT
    (no respawn, no hold even past the respawn budget)."""
    feats, positions, _ = _trace(40)
    feats[30] = FA * 3  # a second jump: several alarms in one episode
    chunks = [chunk(3.0 if t in (9, 33) else 0.0) for t in range(40)]  # TIDE spikes at 9 and 33
    cal = suite_cal(detset(tide=True))
    observer = SafeguardSession(cfg(intervene=False, max_respawns=1), cal, db3())
    quiet = SafeguardSession(cfg(), suite_cal(detset(progress_s=100.0, change=100.0)), db3())
    guard = SafeguardSession(cfg(), cal, db3())
    first_guard = None
    flagged: list[str] = []
    for t in range(40):
        d = observer.step(chunks[t], feats[t], positions[t])
        q = quiet.step(chunks[t], feats[t], positions[t])
        assert d.kind is DecisionKind.ACT
        assert d.respawn is None
        assert not q.failing
        np.testing.assert_array_equal(d.action, q.action)
        np.testing.assert_array_equal(d.similarities, q.similarities)
        for a, b in ((d.tide, q.tide), (d.progress_s, q.progress_s), (d.change, q.change)):
            assert (math.isnan(a) and math.isnan(b)) or a == b
        assert d.steady == q.steady
        assert d.failing == bool(d.detector)
        if d.failing:
            assert d.reason.endswith("observing only (intervene=false): acting")
            flagged.append(d.detector)
        if first_guard is None:
            g = guard.step(chunks[t], feats[t], positions[t])
            if g.kind is not DecisionKind.ACT:
                first_guard = (t, g.detector)
                assert d.failing
                assert d.detector == g.detector  # flagged at the same step, by the same detectors
                assert g.reason.split(";")[0] == d.reason.split(";")[0]
    assert first_guard is not None
    assert {"progress", "change", "tide"} <= {x for f in flagged for x in f.split("+")}
    assert observer.respawn_count == 0


def test_observing_only_is_a_runtime_setting_not_state() -> None:
    """The session state holds no trace of the setting: the same bytes (format, size) as a guarded
    session's, and a state restored under it continues bit for bit."""
    feats, positions, _ = _trace()
    config = cfg(intervene=False)
    assert SafeguardConfig().intervene is True
    assert SafeguardConfig().with_overrides({"intervene": "false"}).intervene is False
    a = SafeguardSession(config, suite_cal(), db3())
    b = SafeguardSession(cfg(), suite_cal(), db3())
    for t in range(15):
        a.step(chunk(0.0), feats[t], positions[t])
        b.step(chunk(0.0), feats[t], positions[t])
    assert len(a.to_bytes()) == len(b.to_bytes())
    restored = SafeguardSession.from_bytes(a.to_bytes(), config, suite_cal(), db3())
    for t in range(15, 30):
        x = a.step(chunk(0.0), feats[t], positions[t])
        y = restored.step(chunk(0.0), feats[t], positions[t])
        assert (x.kind, x.failing, x.detector, x.reason) == (y.kind, y.failing, y.detector, y.reason)
        np.testing.assert_array_equal(x.action, y.action)
    assert a.to_bytes() == restored.to_bytes()


def test_a_detector_with_no_score_in_any_episode_is_refused_not_set_to_zero() -> None:
    """The change score blinded by the gripper gate on every step of every success: no bound to
    take. Refused with the reason (a threshold of 0 would alarm on any score, +inf never)."""
    feats, positions, actions = _trace()
    moving = actions.copy()
    moving[:, 2] = 0.05 + 0.01 * np.arange(feats.shape[0])  # the gripper command moves every step
    recs = [SuiteRecord(np.full(30, 0.01), feats, positions, moving) for _ in range(4)]
    kw = {"alpha_total": 0.5, "trim": 2, "control_hz": HZ, "gripper_dims": (2,), "gate_steps": 3}
    with pytest.raises(ValueError, match=r"change: no successful episode has a change score from step 5 on"):
        calibrate_suite(recs, db3().templates, ("progress", "change"), **kw)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"progress: .* from step 40 on"):
        calibrate_suite(recs, db3().templates, ("progress",), **{**kw, "trim": 40})  # type: ignore[arg-type]
    # The same episodes calibrate progress alone; change, with a steady gripper, gets a real bound.
    dset, _ = calibrate_suite(recs, db3().templates, ("progress",), **kw)  # type: ignore[arg-type]
    assert dset.threshold(Detector.PROGRESS) > 0
    steady = [SuiteRecord(r.tide, r.features, r.positions, actions) for r in recs]
    dset, _ = calibrate_suite(steady, db3().templates, ("change",), **kw)  # type: ignore[arg-type]
    assert dset.threshold(Detector.CHANGE) == pytest.approx(
        max(float(np.nanmax(score_series(feats, db3().templates, control_hz=HZ).change[5:])), 0.0)
    )


def _with_hold(dets: DetectorSet, opening_m: float) -> DetectorSet:
    h = DetectorThreshold(Detector.HOLD, -opening_m, 0.02, 40, 0.02)  # alarms below opening_m
    return DetectorSet((*dets.entries, h), dets.alpha_total, control_hz=HZ, gate_steps=3, grip_gate_steps=2)


def test_hold_alarms_when_a_still_gripper_closes_past_every_successful_hold_online_as_offline() -> None:
    feats, _, _ = _trace()
    command, measured = _grip_run()  # holds the object at 30 mm; pulled out at step 16
    dets = _with_hold(detset(progress_s=100.0, change=100.0), 0.025)
    positions = np.stack([pos(0.0, g=m) for m in measured])
    s = SafeguardSession(cfg(), suite_cal(dets), db3())
    for t in range(16):
        d = s.step(chunk(0.0, g=command[t]), feats[t], pos(0.0, g=measured[t]))
        assert d.kind is DecisionKind.ACT, (t, d.reason)  # closing on the object is the grasp
    d = s.step(chunk(0.0, g=command[16]), feats[16], pos(0.0, g=measured[16]))
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "hold"
    assert "gripper closed to 12 mm, below every successful hold (25 mm)" in d.reason
    # Offline, on the actions a session executes when nothing alarms: the same gate, the same first alarm.
    quiet = SafeguardSession(
        cfg(), suite_cal(_with_hold(detset(progress_s=100.0, change=100.0), -1.0)), db3()
    )
    actions = np.stack(
        [
            quiet.step(chunk(0.0, g=command[t]), feats[t], pos(0.0, g=measured[t])).action
            for t in range(len(command))
        ]
    )
    rec = SuiteRecord(np.zeros(feats.shape[0]), feats, positions, actions)
    sc = suite_scores(rec, db3().templates, control_hz=HZ, gripper_dims=(2,), gate_steps=3, grip_gate_steps=2)
    since = steps_since_gripper_motion(positions, actions, (2,), eps=1e-3)
    np.testing.assert_allclose(sc[Detector.HOLD], hold_series(positions, since > 2, (2,)), equal_nan=True)
    assert np.isnan(sc[Detector.HOLD][4:13]).all()  # blind while the command moves, and 2 steps after
    assert sc[Detector.HOLD][13] == pytest.approx(-0.03)
    assert first_alarm_step(sc, dets, start=0) == (16, "hold")
    # A suite calibrated on successes that hold the object bounds the opening just below it.
    ok_measured = measured[:16] + [0.03] * (len(measured) - 16)
    ok_pos = np.stack([pos(0.0, g=m) for m in ok_measured])
    recs = [SuiteRecord(np.zeros(feats.shape[0]), feats, ok_pos, actions)] * 3
    dset, _ = calibrate_suite(
        recs, db3().templates, ["progress", "hold"], alpha_total=0.06, trim=0, control_hz=HZ,
        gripper_dims=(2,), gate_steps=3, grip_gate_steps=2,
    )  # fmt: skip
    assert dset.threshold(Detector.HOLD) == pytest.approx(-0.03)
    assert dset.names == ("progress", "hold")
