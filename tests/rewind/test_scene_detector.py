"""The scene detector: the objects' largest one-step move, online (SafeguardSession) as offline
(rewind.detectors.scene_series), its calibration, its session state, and rollout records that
keep the environment state it is computed from."""

import json
import math

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.detectors import (
    Detector,
    DetectorSet,
    DetectorThreshold,
    SuiteRecord,
    calibrate_suite,
    first_alarm_step,
    scene_series,
    suite_scores,
)
from rewind.safeguard import Decision, DecisionKind, SafeguardConfig, SafeguardSession
from rewind.scene import scenes_of_states
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

D = 3  # two joints and a gripper (index 2)
HZ = 10.0
N = 30


def _dets(scene_m: float, frame: str = "world") -> DetectorSet:
    e = (
        DetectorThreshold(Detector.PROGRESS, 100.0, 0.02, 40, 0.02),
        DetectorThreshold(Detector.SCENE, scene_m, 0.02, 40, 0.02),
    )
    return DetectorSet(e, 0.04, control_hz=HZ, gate_steps=3, change_from=2, scene_frame=frame)


def _cal(dets: DetectorSet) -> Calibration:
    return Calibration(
        "episode_max", 0.05, 40, 0.5, 0, TideSettings(np.ones(D, np.float32)), 4, "p", detectors=dets
    )


def _db() -> CheckpointDB:
    return CheckpointDB(("a", "b", "c"), np.eye(3, dtype=np.float32), "p")


def _config() -> SafeguardConfig:
    return SafeguardConfig(
        control_hz=HZ, peak_gap_s=0.1, gripper_dims=(2,), max_joint_speed_rad_s=5.0, max_gripper_speed_m_s=1.0
    )


def _run() -> tuple[np.ndarray, np.ndarray]:
    """Features and scenes of one episode: two objects; the first is carried 1 cm a step from
    step 8 to 14, the second is taken away (a 12 cm jump) at step 20."""
    rng = np.random.default_rng(0)
    feats = np.abs(rng.normal(size=(N, 3))).astype(np.float32) + 0.1
    scenes = np.zeros((N, 6), np.float32)
    scenes[:, 3:] = (0.3, 0.1, 0.02)
    for t in range(1, N):
        scenes[t, :3] = scenes[t - 1, :3] + (0.01 if 8 <= t <= 14 else 0.0)
    scenes[20:, 3] += 0.12
    return feats, scenes


def _chunk() -> np.ndarray:
    return np.tile(np.array([0.0, 0.0, 0.05], np.float32), (4, 1))


def _pos() -> np.ndarray:
    return np.array([0.0, 0.0, 0.05], np.float32)


def test_scene_series_is_the_largest_one_step_move_of_any_point() -> None:
    _, scenes = _run()
    s = scene_series(scenes)
    assert math.isnan(s[0])
    assert s[10] == pytest.approx(math.sqrt(3) * 0.01, rel=1e-5)  # carried: 1 cm along each axis
    assert s[20] == pytest.approx(0.12, rel=1e-5)  # taken away
    assert s[3] == 0.0
    gap = scenes.copy()
    gap[5] = np.nan  # a step without a scene: neither it nor the next is scored
    g = scene_series(gap)
    assert np.isnan(g[5:7]).all()
    assert not np.isnan(g[7])
    with pytest.raises(ValueError, match="3P"):
        scene_series(np.zeros((4, 4)))


def test_the_session_scores_the_scene_as_offline_and_alarms_on_the_jump() -> None:
    feats, scenes = _run()
    quiet = SafeguardSession(_config(), _cal(_dets(1.0)), _db())  # never alarms: the raw scores
    online = [quiet.step(_chunk(), feats[t], _pos(), scene=scenes[t]).scene for t in range(N)]
    np.testing.assert_array_equal(np.asarray(online), scene_series(scenes))  # to the bit
    s = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    for t in range(20):
        d = s.step(_chunk(), feats[t], _pos(), scene=scenes[t])
        assert d.kind is DecisionKind.ACT, (t, d.reason)  # carrying at 1.7 cm a step is below 5 cm
    d = s.step(_chunk(), feats[20], _pos(), scene=scenes[20])
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "scene"
    assert "an object moved 12 cm in a step > 5 cm" in d.reason
    # Offline, the same first alarm.
    rec = SuiteRecord(np.zeros(N), feats, np.tile(_pos(), (N, 1)), np.tile(_pos(), (N, 1)), scenes)
    sc = suite_scores(rec, _db().templates, control_hz=HZ, gripper_dims=(2,), gate_steps=3)
    assert first_alarm_step(sc, _dets(0.05), start=0) == (20, "scene")


def test_without_scenes_or_without_the_detector_nothing_is_scored() -> None:
    feats, scenes = _run()
    s = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    for t in range(N):  # no scene passed: blind, never alarms
        d = s.step(_chunk(), feats[t], _pos())
        assert math.isnan(d.scene)
        assert d.kind is DecisionKind.ACT
    # A gap: the step after a missing scene is not compared with an older one.
    s = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    for t in range(N):
        d = s.step(_chunk(), feats[t], _pos(), scene=None if t == 19 else scenes[t])
        assert d.kind is DecisionKind.ACT, (t, d.reason)
        assert math.isnan(d.scene) == (t in (0, 19, 20))
    # A calibration without the scene detector does not read the scene at all.
    plain = DetectorSet((DetectorThreshold(Detector.PROGRESS, 100.0, 0.02, 40, 0.02),), 0.02, control_hz=HZ)
    s = SafeguardSession(_config(), _cal(plain), _db())
    for t in range(N):
        d = s.step(_chunk(), feats[t], _pos(), scene=scenes[t][:4])  # a malformed scene: not read
        assert math.isnan(d.scene)


def test_a_bad_scene_is_refused_and_changes_nothing() -> None:
    feats, scenes = _run()
    s = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    s.step(_chunk(), feats[0], _pos(), scene=scenes[0])
    before = s.to_bytes()
    for bad, err in (
        (scenes[1][:3], ValueError),  # the session's scenes have two points
        (np.full(6, np.nan, np.float32), ValueError),
        (list(scenes[1]), TypeError),
    ):
        with pytest.raises(err):
            s.step(_chunk(), feats[1], _pos(), scene=bad)  # type: ignore[arg-type]
        assert s.to_bytes() == before
    fresh = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    with pytest.raises(ValueError, match="3P"):
        fresh.step(_chunk(), feats[0], _pos(), scene=np.zeros(4, np.float32))


def _same(a: Decision, b: Decision) -> bool:
    return (
        a.kind == b.kind
        and np.array_equal(a.action, b.action)
        and a.detector == b.detector
        and a.reason == b.reason
        and (a.scene == b.scene or (math.isnan(a.scene) and math.isnan(b.scene)))
    )


def test_the_previous_scene_survives_a_restore_at_every_step() -> None:
    feats, scenes = _run()
    ref = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    expected = [ref.step(_chunk(), feats[t], _pos(), scene=scenes[t]) for t in range(N)]
    s = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    for t in range(N):
        blob = s.to_bytes()
        s = SafeguardSession.from_bytes(blob, _config(), _cal(_dets(0.05)), _db())
        chunk = _chunk() if s.needs_chunk else None
        feature = feats[t] if (s.needs_chunk or s.wants_feature) else None
        d = s.step(chunk, feature, _pos(), scene=scenes[t])
        if expected[t].kind is DecisionKind.ACT:
            assert _same(d, expected[t]), t
    assert expected[20].detector == "scene"
    # The state holds the previous scene (v6); a session that never saw one writes the old v4.
    blob = s.to_bytes()
    assert int.from_bytes(blob[4:6], "little") == 6
    quiet = SafeguardSession(_config(), _cal(_dets(0.05)), _db())
    quiet.step(_chunk(), feats[0], _pos())
    assert int.from_bytes(quiet.to_bytes()[4:6], "little") == 4
    # A state with a previous scene does not load into a session without the scene detector.
    plain = DetectorSet((DetectorThreshold(Detector.PROGRESS, 100.0, 0.02, 40, 0.02),), 0.02, control_hz=HZ)
    with pytest.raises(ValueError, match="scene section"):
        SafeguardSession.from_bytes(blob, _config(), _cal(plain), _db())


def test_calibrating_the_scene_detector_needs_scenes_and_records_its_frame() -> None:
    feats, scenes = _run()
    ok = scenes.copy()
    ok[20:, 3] -= 0.12  # successes: nothing taken away
    pos = np.tile(_pos(), (N, 1))
    recs = [SuiteRecord(np.zeros(N), feats, pos, pos, ok)] * 3
    dset, _ = calibrate_suite(
        recs, _db().templates, ["progress", "scene"], alpha_total=0.06, trim=0, control_hz=HZ, gripper_dims=(2,),
        scene_frame="world",
    )  # fmt: skip
    assert dset.scene_frame == "world"
    assert dset.threshold(Detector.SCENE) == pytest.approx(math.sqrt(3) * 0.01, rel=1e-5)  # the carry
    assert DetectorSet.from_dict(json.loads(dset.to_json())) == dset
    with pytest.raises(ValueError, match="scene_frame"):
        calibrate_suite(
            recs, _db().templates, ["progress", "scene"], alpha_total=0.06, trim=0, control_hz=HZ,
            gripper_dims=(2,),
        )  # fmt: skip
    no_scenes = [SuiteRecord(np.zeros(N), feats, pos, pos)] * 3
    with pytest.raises(ValueError, match="needs its scenes"):
        calibrate_suite(
            no_scenes, _db().templates, ["progress", "scene"], alpha_total=0.06, trim=0, control_hz=HZ,
            gripper_dims=(2,), scene_frame="world",
        )  # fmt: skip
    with pytest.raises(ValueError, match="scene_frame"):
        DetectorSet(dset.entries, 0.06, scene_frame="")
    with pytest.raises(ValueError, match="unknown scene_frame"):
        DetectorSet(dset.entries, 0.06, scene_frame="camera")
    # A file written before the scene detector existed still loads, with no frame.
    doc = json.loads(dset.to_json())
    doc["entries"] = doc["entries"][:1]
    del doc["scene_frame"]
    assert DetectorSet.from_dict(doc).scene_frame == ""


def test_scenes_of_states_are_the_points_a_step_passes() -> None:
    names = ("cube_x", "cube_y", "cube_z", "cube_qw", "cube_qx", "cube_qy", "cube_qz", "bin_x", "bin_y")
    states = np.zeros((2, len(names)), np.float32)
    states[1, :3] = (0.1, 0.2, 0.3)
    states[:, 7:] = (0.5, -0.5)
    sc = scenes_of_states(states, names, "world")
    assert sc.shape == (2, 6)
    np.testing.assert_allclose(sc[1], [0.1, 0.2, 0.3, 0.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="environment states"):
        scenes_of_states(states[:, :3], names)


def test_records_keep_the_environment_state_and_older_records_are_simulated_again(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from rewind.eval.records import _cached
    from rewind.policies.rollout import ExecutionMode, RolloutMeta, RolloutRecord, read_rollout, write_rollout

    n, k, d = 5, 2, 3
    meta = RolloutMeta(
        episode_index=0, task="t", seed=7, success=True, policy_id="p", policy_digest="abc",
        mode=ExecutionMode.ENSEMBLE, n_execute=1, control_hz=HZ, steps=n,
    )  # fmt: skip
    z = np.zeros((n, d), np.float32)
    env = np.arange(n * 4, dtype=np.float32).reshape(n, 4)
    rec = RolloutRecord(
        meta, np.zeros((n, k, d), np.float32), np.ones((n, 2), np.float32), z, z, np.zeros(n, np.int64),
        np.ones(n, bool), env,
    )  # fmt: skip
    write_rollout(tmp_path / "with", rec)
    back = read_rollout(tmp_path / "with" / "episode_000000.npz")
    assert back.environment_states is not None
    np.testing.assert_array_equal(back.environment_states, env)
    old = RolloutRecord(meta, rec.chunks, rec.features, z, z, rec.phases, rec.queried)
    write_rollout(tmp_path / "old", old)
    assert _cached(tmp_path / "old", 0, 7, "abc") is not None
    assert _cached(tmp_path / "old", 0, 7, "abc", environment=True) is None  # simulated again
    assert _cached(tmp_path / "with", 0, 7, "abc", environment=True) is not None
    with pytest.raises(ValueError, match="environment_states"):
        RolloutRecord(meta, rec.chunks, rec.features, z, z, rec.phases, rec.queried, env[:3])
