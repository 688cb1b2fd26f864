"""SafeguardConfig.respawn_lift_m: a respawn opens each Piper gripper in place, lifts each tool
straight up (the vendor's kinematics), then travels to its target, every row within the speed
limits; off (the default, and the paper) it is the straight joint line, row for row; the state
keeps a lifted trajectory in flight bit for bit (format v7) and older states still load."""

import math
import zlib

import numpy as np
import pytest

from rewind.conformal import Calibration
from rewind.detectors import Detector, DetectorSet, DetectorThreshold
from rewind.kinematics import JOINT_LOWER, JOINT_UPPER, lifted_joints, tool_pose
from rewind.safeguard import (
    DecisionKind,
    RespawnTarget,
    SafeguardConfig,
    SafeguardSession,
    lift_waypoints,
    line_trajectory,
    respawn_step_limits,
    via_trajectory,
)
from rewind.templates import CheckpointDB
from rewind.tide import TideSettings

HZ = 10.0
LIFT = 0.06
FA = np.array([1.0, 0.0, 0.0], np.float32)
FB = np.array([0.0, 1.0, 0.0], np.float32)
# An arm reaching down in front of its base, gripper nearly closed (7: six joints, the gripper).
LOW = np.array([0.2, 1.6, -1.3, 0.0, 0.9, 0.0, 0.01], np.float32)
# Stretched out forward and up to the limits: no lift is in reach.
STRETCHED = np.array([0.0, 3.14, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)


def test_lifted_joints_raise_the_tool_straight_up_keeping_its_orientation() -> None:
    q = LOW[:6].astype(np.float64)
    lifted = lifted_joints(q, LIFT)
    assert lifted is not None
    before, after = tool_pose(q), tool_pose(lifted)
    np.testing.assert_allclose(after[:3, 3] - before[:3, 3], [0.0, 0.0, LIFT], atol=2e-3)
    np.testing.assert_allclose(after[:3, :3], before[:3, :3], atol=0.02)
    assert np.all(lifted >= JOINT_LOWER)
    assert np.all(lifted <= JOINT_UPPER)


def test_a_lift_out_of_reach_is_none() -> None:
    assert lifted_joints(STRETCHED[:6].astype(np.float64), LIFT) is None
    with pytest.raises(ValueError, match="6 finite"):
        lifted_joints(np.full(6, math.nan), LIFT)


def test_lift_waypoints_open_each_gripper_first_then_lift_each_arm() -> None:
    origin = np.concatenate([LOW, STRETCHED])  # two arms: one can lift, one cannot
    target = np.concatenate([LOW + 0.1, STRETCHED]).astype(np.float32)
    target[6], target[13] = 0.05, 0.0
    released, lifted = lift_waypoints(origin, target, LIFT)
    np.testing.assert_array_equal(released[:6], origin[:6])  # joints untouched while releasing
    assert released[6] == lifted[6] == np.float32(0.05)  # opened to the wider of now and target
    assert released[13] == lifted[13] == origin[13]  # already as wide as the target's
    z = tool_pose(lifted[:6].astype(np.float64))[2, 3] - tool_pose(origin[:6].astype(np.float64))[2, 3]
    assert z == pytest.approx(LIFT, abs=2e-3)
    np.testing.assert_array_equal(lifted[7:13], origin[7:13])  # out of reach: stays where it is


def test_via_trajectory_of_one_leg_is_the_line_row_for_row() -> None:
    a, b = LOW, (LOW + 0.3).astype(np.float32)
    np.testing.assert_array_equal(via_trajectory((a, b), (12,), 3), line_trajectory(a, b, 12, 3))
    with pytest.raises(ValueError, match="one more point"):
        via_trajectory((a, b), (1, 2))


def cal() -> Calibration:
    # The change score alarms on a feature turned by 90 degrees; the progress clock is long.
    dets = DetectorSet(
        (
            DetectorThreshold(Detector.PROGRESS, 100.0, 0.02, 40, 0.02),
            DetectorThreshold(Detector.CHANGE, 0.3, 0.02, 40, 0.02),
        ),
        0.04,
        control_hz=HZ,
        gate_steps=3,
    )
    tide = TideSettings(np.ones(7, np.float32))
    return Calibration("episode_max", 0.05, 40, 0.5, 0, tide, 4, "p", detectors=dets)


def config(**kw) -> SafeguardConfig:  # type: ignore[no-untyped-def]
    base = {"control_hz": HZ, "peak_gap_s": 0.1, "max_joint_speed_rad_s": 1.0, "max_gripper_speed_m_s": 0.1,
            "respawn_target": RespawnTarget.START, "respawn_lift_m": LIFT}  # fmt: skip
    base.update(kw)
    return SafeguardConfig(**base)  # type: ignore[arg-type]


def db() -> CheckpointDB:
    return CheckpointDB(("a", "b"), np.eye(3, dtype=np.float32)[:2], "p")


START = np.array([0.0, 1.0, -0.8, 0.0, 0.5, 0.0, 0.03], np.float32)


def chunk(p: np.ndarray) -> np.ndarray:
    return np.tile(p, (4, 1))


def respawned(c: SafeguardConfig) -> tuple[SafeguardSession, list]:
    """Start at START, walk to LOW (the gripper closing), then a disturbance: the respawn
    decision and the rows it plans are returned with the session."""
    s = SafeguardSession(c, cal(), db())
    path = [START + (LOW - START) * (i / 9) for i in range(10)] + [LOW] * 5  # then still: steady
    for p in path:
        assert s.step(chunk(p), FA, p.astype(np.float32)).kind is DecisionKind.ACT
    d = s.step(chunk(LOW), FB, LOW)
    assert d.kind is DecisionKind.RESPAWN
    assert d.respawn is not None
    return s, [d]


def test_a_lifted_respawn_opens_then_lifts_then_travels_within_the_speed_limits() -> None:
    c = config()
    s, (d,) = respawned(c)
    traj = d.respawn.trajectory  # type: ignore[union-attr]
    legs = s.lift_legs
    assert legs is not None
    assert sum(legs) == traj.shape[0]
    assert d.reason.endswith(f"in {traj.shape[0]} steps (open {legs[0]}, lift {legs[1]}, travel {legs[2]})")
    rows = np.vstack([LOW[None], traj])
    limit = respawn_step_limits(c, 7)
    assert np.all(np.abs(np.diff(rows.astype(np.float64), axis=0)) <= limit + 1e-6)
    np.testing.assert_allclose(traj[-1], START, atol=1e-6)  # ends at the target
    released, lifted = lift_waypoints(LOW, START, LIFT)
    opening = int(np.argmax(np.all(traj == released, axis=1)))  # the release leg: the gripper only
    assert opening > 0
    np.testing.assert_array_equal(traj[: opening + 1, :6], np.tile(LOW[:6], (opening + 1, 1)))
    assert np.all(np.diff(traj[: opening + 1, 6]) >= 0)
    up = int(np.argmax(np.all(traj == lifted, axis=1)))  # the lift leg: the tool rises, gripper open
    assert up > opening
    z = [tool_pose(r[:6].astype(np.float64))[2, 3] for r in traj[opening : up + 1]]
    assert np.all(np.diff(z) > 0)
    assert z[-1] - z[0] == pytest.approx(LIFT, abs=2e-3)
    assert np.all(traj[opening : up + 1, 6] == released[6])
    straight = respawned(config(respawn_lift_m=0.0))[1][0].respawn.trajectory
    assert traj.shape[0] > straight.shape[0]  # the detour costs rows
    # it plays out row for row, then the policy goes on
    for i in range(1, traj.shape[0]):
        e = s.step(chunk(LOW), FA, traj[i - 1])
        np.testing.assert_array_equal(e.action, traj[i])
    assert s.step(chunk(START), FA, START).kind is DecisionKind.ACT
    assert s.lift_legs is None


def test_off_a_respawn_is_the_straight_line() -> None:
    c = config(respawn_lift_m=0.0)
    _, (d,) = respawned(c)
    n = d.respawn.trajectory.shape[0]  # type: ignore[union-attr]
    np.testing.assert_array_equal(d.respawn.trajectory, line_trajectory(LOW, START, n))  # type: ignore[union-attr]
    assert SafeguardConfig.paper().respawn_lift_m == 0.0
    assert SafeguardConfig().respawn_lift_m == 0.0


def test_the_state_keeps_a_lifted_trajectory_bit_for_bit_and_drops_v7_after_it() -> None:
    c = config()
    s, (d,) = respawned(c)
    traj = d.respawn.trajectory  # type: ignore[union-attr]
    for i in range(1, 5):
        s.step(chunk(LOW), FA, traj[i - 1])
    blob = s.to_bytes()
    assert int.from_bytes(blob[4:6], "little") == 7
    r = SafeguardSession.from_bytes(blob, c, cal(), db())
    assert r.to_bytes() == blob
    for i in range(5, traj.shape[0]):
        a, b = s.step(chunk(LOW), FA, traj[i - 1]), r.step(chunk(LOW), FA, traj[i - 1])
        np.testing.assert_array_equal(a.action, b.action)
        assert a.kind == b.kind
        assert a.reason == b.reason
    s.step(chunk(START), FA, START)
    assert int.from_bytes(s.to_bytes()[4:6], "little") == 4  # the trajectory done: as before


def test_a_v7_state_whose_legs_do_not_add_up_is_refused() -> None:
    c = config()
    s, _ = respawned(c)
    blob = bytearray(s.to_bytes()[:-4])
    # the legs sit right before the (2, 7) float32 waypoints
    at = len(blob) - 2 * 7 * 4 - 12
    blob[at : at + 4] = (int.from_bytes(blob[at : at + 4], "little") + 1).to_bytes(4, "little")
    blob += zlib.crc32(bytes(blob)).to_bytes(4, "little")
    fresh = SafeguardSession(c, cal(), db())
    before = fresh.to_bytes()
    with pytest.raises(ValueError, match="lifted trajectory out of range"):
        fresh.load_bytes(bytes(blob))
    assert fresh.to_bytes() == before  # nothing changed
    with pytest.raises(ValueError, match="lifted trajectory out of range"):  # nor without the lift
        SafeguardSession(config(respawn_lift_m=0.0), cal(), db()).load_bytes(s.to_bytes())


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"respawn_lift_m": -0.01}, "respawn_lift_m must be in"),
        ({"respawn_lift_m": 0.25}, "respawn_lift_m must be in"),
        ({"respawn_lift_m": math.nan}, "respawn_lift_m must be in"),
        ({"gripper_dims": (6,)}, "needs the Piper layout"),
    ],
)
def test_bad_lift_settings_are_refused(kw, match) -> None:
    with pytest.raises(ValueError, match=match):
        config(**kw)


def test_the_lift_is_a_string_override_and_needs_piper_arms() -> None:
    c = SafeguardConfig().with_overrides({"respawn_lift_m": "0.06"})
    assert c.respawn_lift_m == pytest.approx(0.06)
    tide = TideSettings(np.ones(6, np.float32))
    six = Calibration("episode_max", 0.05, 40, 0.5, 0, tide, 4, "p")
    with pytest.raises(ValueError, match="7 action dims each"):
        SafeguardSession(config(), six, None)
