"""The ladder's scene match (SafeguardConfig.scene_match_m): a checkpoint whose recorded scene no
longer matches is skipped; off by default; the recorded scenes survive the state round trip."""

import dataclasses

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.observation import Observation
from rewind.safeguard import DecisionKind, RespawnTarget, SafeguardConfig, SafeguardSession
from rewind.scene import scene_points
from rewind.sim.tasks import Drawer
from rewind.slots import SlotTracker
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

D = 3  # two joints and a gripper (index 2), as in test_detectors
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)


def suite_cal() -> Calibration:
    # The change bound at 5 never fires: the progress clock alone alarms.
    dets = DetectorSet(
        (
            DetectorThreshold(Detector.PROGRESS, 0.5, 0.02, 40, 0.02),
            DetectorThreshold(Detector.CHANGE, 5.0, 0.02, 40, 0.02),
        ),
        0.04,
        control_hz=HZ,
        gate_steps=3,
    )
    return Calibration(
        "episode_max", 0.05, 40, 0.5, 0, TideSettings(np.ones(D, np.float32)), 4, "p", detectors=dets
    )


def cfg(**kw) -> SafeguardConfig:  # type: ignore[no-untyped-def]
    base = {"control_hz": HZ, "peak_gap_s": 0.1, "gripper_dims": (2,), "max_joint_speed_rad_s": 5.0,
            "max_gripper_speed_m_s": 1.0}  # fmt: skip
    base.update(kw)
    return SafeguardConfig(**base)  # type: ignore[arg-type]


def chunk(x: float, g: float = 0.05) -> np.ndarray:
    return np.tile(np.array([x, x, g], np.float32), (4, 1))


def pos(x: float, g: float = 0.05) -> np.ndarray:
    return np.array([x, x, g], np.float32)


S0 = np.array([0.25, 0.15, 0.02, 0.40, -0.10, 0.0], np.float32)  # a cube and a fixture, metres
NUDGED = S0 + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)  # the cube slid 5 cm
JIGGLED = S0 + np.array([0.01, 0.01, 0.0, 0.0, 0.0, 0.0], np.float32)  # 1.4 cm: still a match


def two() -> CheckpointDB:
    return CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], "p")


def ladder(**kw) -> SafeguardConfig:  # type: ignore[no-untyped-def]
    return cfg(respawn_target=RespawnTarget.LADDER, gripper_open_min_m=0.04, **kw)


def run(config: SafeguardConfig, later: np.ndarray | None, first: np.ndarray | None = S0):  # type: ignore[no-untyped-def]
    """Slot a peaks with the gripper open (a valid rung) seeing ``first``; slot b with it closed
    (not a target); then a stall seeing ``later`` until the progress detector respawns."""
    s = SafeguardSession(config, suite_cal(), two())  # progress alone
    s.step(chunk(0.1, 0.05), FA, pos(0.1, 0.05), scene=first)
    s.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0), scene=first)
    for _ in range(40):
        d = s.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0), scene=later)
        if d.kind is DecisionKind.RESPAWN:
            return s, d
    raise AssertionError("no respawn")


def test_a_checkpoint_whose_scene_moved_is_skipped_for_the_start_pose() -> None:
    config = ladder(scene_match_m=0.035)
    _, d = run(config, NUDGED)
    assert d.respawn is not None
    assert d.respawn.slot_name == "start"
    assert "'a' (5 cm): skipped" in d.reason
    _, d = run(config, JIGGLED)  # within the tolerance: the checkpoint still matches
    assert d.respawn is not None
    assert d.respawn.slot_name == "a"
    assert "skipped" not in d.reason
    _, d = run(config, None)  # no scene at the alarm: nothing to compare, the plain ladder
    assert d.respawn is not None
    assert d.respawn.slot_name == "a"
    _, d = run(config, NUDGED, first=None)  # recorded without a scene: counts as matching
    assert d.respawn is not None
    assert d.respawn.slot_name == "a"


def test_a_failed_recovery_steps_one_rung_below_the_last_target_then_past_mismatches() -> None:
    """Rungs are counted in the whole ladder: after a respawn to c, an alarm soon after goes to b
    (the rung below c), not one below the first rung that still matches."""
    db = CheckpointDB(("a", "b", "c"), np.eye(3, dtype=np.float32), "p")
    s = SafeguardSession(ladder(scene_match_m=0.035), suite_cal(), db)
    fc = np.array([0.0, 0.0, 1.0], np.float32)
    s.step(chunk(0.1), FA, pos(0.1), scene=S0)
    s.step(chunk(0.2), FB, pos(0.2), scene=S0)
    s.step(chunk(0.3), fc, pos(0.3), scene=NUDGED)  # c reached after the cube moved

    def stall(scene: np.ndarray) -> object:
        for _ in range(40):
            d = s.step(chunk(0.3), fc, pos(0.3), scene=scene)
            if d.kind is DecisionKind.RESPAWN:
                return d
        raise AssertionError("no respawn")

    d = stall(NUDGED)
    assert d.respawn.slot_name == "c"  # type: ignore[attr-defined]  # a and b saw the cube elsewhere
    while not s.needs_chunk:
        s.step(None, fc, pos(0.3), scene=S0)  # the cube is put back where a and b saw it
    d = stall(S0)
    assert d.respawn.slot_name == "b"  # type: ignore[attr-defined]
    assert s.ladder_rung == 1


def test_off_by_default_the_scene_is_not_read_and_nothing_changes() -> None:
    assert SafeguardConfig().scene_match_m is None
    assert SafeguardConfig.paper().scene_match_m is None
    with_scene, d1 = run(ladder(), NUDGED)
    without, d2 = run(ladder(), None, first=None)
    assert d1.respawn is not None
    assert d1.respawn.slot_name == "a"
    assert d1.reason == d2.reason
    assert d1.step_index == d2.step_index
    np.testing.assert_array_equal(d1.respawn.trajectory, d2.respawn.trajectory)  # type: ignore[union-attr]
    assert with_scene.to_bytes() == without.to_bytes()  # the state too: the v4 layout, as before
    # A malformed scene is not even looked at when the option is off.
    s = SafeguardSession(ladder(), suite_cal(), two())
    s.step(chunk(0.1), FA, pos(0.1), scene=np.zeros(4, np.float32))


def test_recorded_scenes_survive_the_state_round_trip_and_v4_states_load() -> None:
    config = ladder(scene_match_m=0.035)
    cal = suite_cal()
    a = SafeguardSession(config, cal, two())
    a.step(chunk(0.1, 0.05), FA, pos(0.1, 0.05), scene=S0)
    a.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0), scene=S0)
    blob = a.to_bytes()
    assert blob[4:6] == (5).to_bytes(2, "little")  # v5 while scenes are recorded
    b = SafeguardSession.from_bytes(blob, config, cal, two())
    assert b.to_bytes() == blob
    for _ in range(40):
        da = a.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0), scene=NUDGED)
        db = b.step(chunk(0.3, 0.0), FB, pos(0.3, 0.0), scene=NUDGED)
        assert (da.kind, da.reason) == (db.kind, db.reason)
        np.testing.assert_array_equal(da.action, db.action)
        if da.kind is DecisionKind.RESPAWN:
            break
    assert da.respawn is not None
    assert da.respawn.slot_name == "start"
    assert a.to_bytes() == b.to_bytes()
    # A v4 state (from a session without scenes) loads into a scene-matching one: no scene known.
    old = SafeguardSession(ladder(), cal, two())
    old.step(chunk(0.1, 0.05), FA, pos(0.1, 0.05))
    v4 = old.to_bytes()
    assert v4[4:6] == (4).to_bytes(2, "little")
    c = SafeguardSession.from_bytes(v4, config, cal, two())
    assert c.to_bytes() == v4
    # Loading a v4 state clears the scenes a session had recorded.
    a.load_bytes(v4)
    assert a.to_bytes() == v4
    with pytest.raises(ValueError, match="checksum"):
        b.load_bytes(blob[:-5] + blob[-4:])


def test_scene_input_and_the_setting_are_validated() -> None:
    s = SafeguardSession(ladder(scene_match_m=0.03), suite_cal(), two())
    before = s.to_bytes()
    for bad, err in ((np.zeros(4, np.float32), ValueError), (np.zeros((2, 3), np.float32), ValueError),
                     ([0.0, 0.0, 0.0], TypeError), (np.array([0.0, np.nan, 0.0], np.float32), ValueError)):  # fmt: skip
        with pytest.raises(err):
            s.step(chunk(0.1), FA, pos(0.1), scene=bad)  # type: ignore[arg-type]
    assert s.to_bytes() == before
    s.step(chunk(0.1), FA, pos(0.1), scene=S0)
    with pytest.raises(ValueError, match="shape"):
        s.step(chunk(0.1), FA, pos(0.1), scene=S0[:3])  # the size is fixed by the first scene
    for v in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="scene_match_m"):
            SafeguardConfig(scene_match_m=v)
    assert SafeguardConfig().with_overrides({"scene_match_m": "0.035"}).scene_match_m == 0.035
    assert SafeguardConfig(scene_match_m=0.02).with_overrides({"scene_match_m": "none"}).scene_match_m is None
    assert dataclasses.replace(SafeguardConfig(), scene_match_m=1).scene_match_m == 1.0


def test_tracker_keeps_the_scene_at_each_slot_maximum() -> None:
    tr = SlotTracker(np.eye(2, dtype=np.float32), 0, 3)
    assert tr.scene_dim == 0
    tr.record(np.array([0.5, 0.1], np.float32), np.zeros(3, np.float32), 0, np.ones(3, np.float32))
    assert tr.scenes.shape == (2, 0)  # not recording: nothing kept
    tr.set_scene_dim(3)
    tr.record(np.array([0.6, 0.1], np.float32), np.zeros(3, np.float32), 1, np.ones(3, np.float32))
    tr.record(np.array([0.2, 0.9], np.float32), np.zeros(3, np.float32), 2, np.full(3, 2.0, np.float32))
    tr.record(np.array([0.1, 0.8], np.float32), np.zeros(3, np.float32), 3, np.full(3, 9.0, np.float32))
    np.testing.assert_array_equal(tr.scenes, [[1, 1, 1], [2, 2, 2]])  # at the maxima, not later
    tr.forget_after(1)
    assert np.isnan(tr.scenes[1]).all()
    assert (tr.scenes[0] == 1).all()
    tr.reset()
    assert np.isnan(tr.scenes).all()


def test_scene_points_of_the_drawer() -> None:
    names = Drawer.env_state_names
    env = np.zeros(len(names), np.float32)
    env[[0, 1, 2, 3, 7, 8, 9]] = [0.30, -0.10, 0.05, 1.0, 0.10, 0.40, -0.10]  # cube in the open drawer

    def obs(e: np.ndarray) -> Observation:
        return Observation(state=np.zeros(21, np.float32), environment_state=e, images={}, timestamp_ns=0,
                           step_index=0)  # fmt: skip

    world, fixture = scene_points(names, "world"), scene_points(names, "fixture")
    w = world(obs(env)).reshape(-1, 3)
    np.testing.assert_allclose(w, [[0.30, -0.10, 0.05], [0.40, -0.10, 0.0], [0.10, 0.0, 0.0]], atol=1e-6)
    reopened = env.copy()
    reopened[7] += 0.03  # pulled 3 cm further open: the cube rides along in the tray
    reopened[0] -= 0.03
    f0, f1 = fixture(obs(env)).reshape(-1, 3), fixture(obs(reopened)).reshape(-1, 3)
    np.testing.assert_allclose(f1[0], f0[0], atol=1e-6)  # in the drawer's frame the cube stayed
    np.testing.assert_allclose(f1[2] - f0[2], [0.03, 0.0, 0.0], atol=1e-6)  # the handle moved
    w1 = world(obs(reopened)).reshape(-1, 3)
    assert np.linalg.norm(w1[0] - w[0]) == pytest.approx(0.03, abs=1e-6)
    objects = scene_points(names, "objects")  # the cube alone, in the drawer's frame
    np.testing.assert_allclose(objects(obs(env)), f0[0], atol=1e-6)
    np.testing.assert_allclose(objects(obs(reopened)), f0[0], atol=1e-6)
    with pytest.raises(ValueError, match="frame"):
        scene_points(names, "drawer")
