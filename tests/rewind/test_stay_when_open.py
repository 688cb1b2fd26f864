"""SafeguardConfig.stay_when_open: an alarm of the instant detectors with every gripper open lets
the policy re-plan in place (the stale plan dropped); a second alarm within the window respawns
(on the ladder to its first rung); any other alarm, a closed gripper, the paper's target or the
option off respawn at once; the state keeps the stay."""

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.safeguard import DecisionKind, RespawnTarget, SafeguardConfig, SafeguardSession
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

D = 3  # two joints and a gripper (index 2)
HZ = 10.0
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
OPEN, CLOSED = 0.05, 0.0


def cal(progress_s: float = 100.0) -> Calibration:
    # The change score alarms on a feature turned by 90 degrees (1 - cos = 1 > 0.3); the progress
    # clock only where ``progress_s`` is short.
    dets = DetectorSet(
        (
            DetectorThreshold(Detector.PROGRESS, progress_s, 0.02, 40, 0.02),
            DetectorThreshold(Detector.CHANGE, 0.3, 0.02, 40, 0.02),
        ),
        0.04,
        control_hz=HZ,
        gate_steps=3,
    )
    return Calibration(
        "episode_max", 0.05, 40, 0.5, 0, TideSettings(np.ones(D, np.float32)), 4, "p", detectors=dets
    )


def config(**kw) -> SafeguardConfig:  # type: ignore[no-untyped-def]
    base = {"control_hz": HZ, "peak_gap_s": 0.1, "gripper_dims": (2,), "max_joint_speed_rad_s": 5.0,
            "max_gripper_speed_m_s": 1.0, "respawn_target": RespawnTarget.LADDER,
            "gripper_open_min_m": 0.04, "stay_when_open": True}  # fmt: skip
    base.update(kw)
    return SafeguardConfig(**base)  # type: ignore[arg-type]


def db() -> CheckpointDB:
    return CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], "p")


def chunk() -> np.ndarray:
    return np.tile(np.array([0.1, 0.1, OPEN], np.float32), (4, 1))  # the gripper command never moves


def pos(g: float = OPEN) -> np.ndarray:
    return np.array([0.1, 0.1, g], np.float32)


def settled(c: SafeguardConfig, progress_s: float = 100.0) -> SafeguardSession:
    """Slot a reached and peaked with the gripper open (a valid rung), then quiet steps."""
    s = SafeguardSession(c, cal(progress_s), db())
    for _ in range(5):
        d = s.step(chunk(), FA, pos())
        assert d.kind is DecisionKind.ACT
        assert not d.failing
    return s


def test_an_instant_alarm_with_the_grippers_open_lets_the_policy_go_on_then_a_second_respawns() -> None:
    s = settled(config())
    d = s.step(chunk(), FB, pos())  # the feature jumps: something moved
    assert d.kind is DecisionKind.ACT
    assert d.failing
    assert d.detector == "change"
    assert "holding nothing: the policy re-plans from here" in d.reason
    np.testing.assert_array_equal(d.action, chunk()[0])  # the policy's own action
    assert s.respawn_count == 0
    assert s.ladder_rung == -1
    assert not s.step(chunk(), FB, pos()).failing  # quiet again
    d = s.step(chunk(), FA, pos())  # another jump within the window: the ladder's first rung,
    assert d.kind is DecisionKind.RESPAWN  # the latest valid checkpoint (b, seen after the jump)
    assert d.respawn is not None
    assert d.respawn.slot_name == "b"
    assert s.ladder_rung == 0
    assert s.respawn_count == 1


def test_after_the_window_the_next_instant_alarm_goes_on_again() -> None:
    s = settled(config(ladder_window_s=0.5))
    assert s.step(chunk(), FB, pos()).kind is DecisionKind.ACT
    for _ in range(6):  # past the 5-step window
        assert not s.step(chunk(), FB, pos()).failing
    d = s.step(chunk(), FA, pos())
    assert d.kind is DecisionKind.ACT
    assert d.failing
    assert "re-plans" in d.reason


@pytest.mark.parametrize(
    ("c", "grip"),
    [
        (config(stay_when_open=False), OPEN),  # off (the default): every alarm respawns
        (config(), CLOSED),  # a gripper closed: it may hold what moved
        (config(respawn_target=RespawnTarget.LATEST_PEAKED), OPEN),  # not in the paper's loop
    ],
    ids=["off", "closed", "latest_peaked"],
)
def test_otherwise_an_instant_alarm_respawns_at_once(c: SafeguardConfig, grip: float) -> None:
    s = settled(c)
    d = s.step(chunk(), FB, pos(grip))
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "change"
    assert "re-plans" not in d.reason


def test_a_stall_respawns_at_once_with_the_grippers_open() -> None:
    s = SafeguardSession(config(), cal(progress_s=0.3), db())
    for _ in range(10):
        d = s.step(chunk(), FA, pos())
        if d.failing:
            break
    assert d.kind is DecisionKind.RESPAWN
    assert d.detector == "progress"


def test_the_default_and_the_paper_keep_it_off() -> None:
    assert not SafeguardConfig().stay_when_open
    assert not SafeguardConfig.paper().stay_when_open
    assert SafeguardConfig().with_overrides({"stay_when_open": "true"}).stay_when_open


def test_the_stay_survives_a_restore() -> None:
    c = config()
    s, ref = settled(c), settled(c)
    for x in (s, ref):
        assert x.step(chunk(), FB, pos()).kind is DecisionKind.ACT
    s = SafeguardSession.from_bytes(s.to_bytes(), c, cal(), db())
    assert s.ladder_rung == -1
    d, want = s.step(chunk(), FA, pos()), ref.step(chunk(), FA, pos())
    assert d.kind is want.kind is DecisionKind.RESPAWN
    assert d.respawn is not None
    assert want.respawn is not None
    assert d.respawn.slot_name == want.respawn.slot_name
    assert d.reason == want.reason


@pytest.mark.parametrize("target", [RespawnTarget.LADDER, RespawnTarget.START])
def test_the_stay_drops_the_stale_plan(target: RespawnTarget) -> None:
    """After the stay the executed action is the fresh chunk's alone, where the ensemble would
    still mix in the chunks predicted before the scene changed."""
    fresh = np.tile(np.array([0.5, 0.5, OPEN], np.float32), (4, 1))
    acted = []
    for stay in (True, False):
        s = settled(config(respawn_target=target, stay_when_open=stay, ladder_window_s=0.0))
        d = s.step(chunk(), FB, pos())
        assert (d.kind is DecisionKind.ACT) is stay
        if not stay:
            while not s.needs_chunk:  # the respawn trajectory
                s.step(None, FB, pos())
        acted.append(s.step(fresh, FB, pos()).action)
    np.testing.assert_array_equal(acted[0], fresh[0])
    # the ensemble after a respawn starts afresh too; after a plain ACT it would not
    s = settled(config(stay_when_open=False))
    s.step(chunk(), FA, pos())
    mixed = s.step(fresh, FA, pos()).action
    assert not np.allclose(mixed, fresh[0])
