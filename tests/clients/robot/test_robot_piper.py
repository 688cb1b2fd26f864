"""The Piper driver against a simulated arm on python-can's virtual bus."""

import numpy as np
import pytest

from clients.robot import protocol as p
from clients.robot.piper import ArmError, EmergencyStopped, clamp_to_limits
from clients.robot.resume import RestCriteria, confirmed_by_flag, resume_from_emergency_stop

ENABLE_TIMEOUT_S = 5.0


def test_feedback_is_decoded_into_the_21_value_state(rig):
    fb = rig.bus.wait_for(lambda s: s.age_s(s.position_stamp_s or 0) < 1 and s.motor_stamp_s is not None, 5.0)
    assert fb is not None
    assert fb.positions_rad == pytest.approx([0.0, 0.5, -0.5, 0.0, 0.3, 0.0], abs=1e-5)
    assert fb.gripper_m == pytest.approx(0.02)
    state = fb.state_vector()
    assert state.shape == (21,)
    assert state.dtype == np.float32
    np.testing.assert_allclose(state[:7], [0.0, 0.5, -0.5, 0.0, 0.3, 0.0, 0.02], atol=1e-5)


def test_enable_sequence(rig):
    fb = rig.arm.enable(ENABLE_TIMEOUT_S)
    assert fb.all_enabled
    # The simulated arm handles frames on its own thread: wait for it to catch up.
    assert rig.sim.wait_until(lambda s: all(s.motors_enabled) and s.can_control and s.gripper_enabled, 5.0)
    sent = rig.sim.received()
    ids = [f.arbitration_id for f in sent]
    # CAN control + MOVE J first, then "stay where you are" targets, then the motor enable.
    first_enable = ids.index(p.ID_MOTOR_ENABLE)
    assert ids[0] == p.ID_MOTION_CONTROL
    assert {p.ID_JOINT_TARGET_12, p.ID_JOINT_TARGET_34, p.ID_JOINT_TARGET_56} <= set(ids[:first_enable])
    assert all(f.data == p.encode_motor_enable(7).data for f in sent if f.arbitration_id == p.ID_MOTOR_ENABLE)
    # The targets sent before enabling are the measured pose: enabling never moves the arm.
    pre = [f for f in sent[:first_enable] if f.arbitration_id in p.JOINT_TARGET_IDS]
    expected = p.encode_joint_targets(fb.positions_rad.tolist())
    assert [f.data for f in pre[:3]] == [f.data for f in expected]
    # The gripper is enabled at its measured opening, not opened or closed.
    grip = next(f for f in sent if f.arbitration_id == p.ID_GRIPPER_CONTROL)
    assert grip.data[6] == p.GRIPPER_CODE_ENABLE
    assert p.micrometres_to_m(int.from_bytes(grip.data[:4], "big", signed=True)) == pytest.approx(
        0.02, abs=1e-5
    )


def test_enable_without_feedback_is_a_clear_error(rig_factory):
    silent = rig_factory("silent", feedback_paused=True)
    with pytest.raises(ArmError, match="no joint/gripper feedback"):
        silent.arm.enable(0.2)
    assert not silent.sim.received([p.ID_MOTOR_ENABLE])  # never enable an arm whose pose is unknown


def test_targets_are_clamped_to_joint_limits(rig):
    rig.arm.enable(ENABLE_TIMEOUT_S)
    cmd = rig.arm.command([3.0, -0.5, 0.5, -2.0, 1.5, -3.0], 0.1)
    assert cmd.clamped
    np.testing.assert_allclose(cmd.joints_rad, [2.618, 0.0, 0.0, -1.745, 1.22, -2.094], atol=1e-6)
    assert cmd.gripper_m == pytest.approx(0.07)
    assert rig.sim.wait_until(lambda s: s.gripper_target_m == pytest.approx(0.07), 5.0)
    frames = rig.sim.received(p.JOINT_TARGET_IDS)[-3:]
    angles = [
        a
        for f in frames
        for a in p.decode_joint_feedback(p.Frame(f.arbitration_id + 0x150, f.data)).angles_rad
    ]
    np.testing.assert_allclose(angles, [2.618, 0.0, 0.0, -1.745, 1.22, -2.094], atol=2e-5)
    grip = rig.sim.received([p.ID_GRIPPER_CONTROL])[-1]
    assert int.from_bytes(grip.data[:4], "big", signed=True) == 70_000


@pytest.mark.parametrize(
    ("joints", "gripper", "expected", "expected_gripper"),
    [
        ([2.618, 3.14, -2.967, 1.745, 1.22, 2.094], 0.07, [2.618, 3.14, -2.967, 1.745, 1.22, 2.094], 0.07),
        ([-9, -9, -9, -9, -9, -9], -1.0, [-2.618, 0.0, -2.967, -1.745, -1.22, -2.094], 0.0),
        ([9, 9, 9, 9, 9, 9], 1.0, [2.618, 3.14, 0.0, 1.745, 1.22, 2.094], 0.07),
        ([0.1, 1.0, -1.0, 0.2, -0.2, 0.3], 0.03, [0.1, 1.0, -1.0, 0.2, -0.2, 0.3], 0.03),
    ],
)
def test_clamp_to_limits(joints, gripper, expected, expected_gripper):
    q, g, clamped = clamp_to_limits(joints, gripper)
    np.testing.assert_allclose(q, expected, atol=1e-6)
    assert g == pytest.approx(expected_gripper)
    assert clamped == (not np.allclose(joints, expected) or gripper != expected_gripper)


def test_clamp_refuses_nan():
    with pytest.raises(ValueError, match="finite"):
        clamp_to_limits([np.nan, 0, 0, 0, 0, 0], 0.0)


def test_arm_tracks_a_command(rig):
    rig.arm.enable(ENABLE_TIMEOUT_S)
    target = [0.3, 0.8, -0.7, 0.1, 0.2, -0.1]
    rig.arm.command(target, 0.04)
    fb = rig.bus.wait_for(lambda s: np.allclose(s.positions_rad, target, atol=1e-3), 5.0)
    assert fb is not None


def test_hold_commands_the_measured_position_and_keeps_the_grip(rig):
    rig.arm.enable(ENABLE_TIMEOUT_S)
    rig.arm.command([0.0, 0.5, -0.5, 0.0, 0.3, 0.0], 0.0)  # closing the gripper (e.g. on an object)
    fb = rig.arm.feedback()
    cmd = rig.arm.hold(fb)
    np.testing.assert_array_equal(cmd.joints_rad, fb.positions_rad)
    # A squeezing gripper keeps its narrower target instead of being commanded open to its width.
    assert cmd.gripper_m == pytest.approx(min(0.0, fb.gripper_m))


def test_emergency_stop_sends_0x150_and_latches(rig):
    rig.arm.enable(ENABLE_TIMEOUT_S)
    rig.arm.emergency_stop()
    assert rig.sim.wait_until(lambda s: s.estopped, 5.0)
    assert rig.sim.received([p.ID_EMERGENCY_STOP])[-1].data == bytes.fromhex("0100000000000000")
    with pytest.raises(EmergencyStopped):
        rig.arm.command([0.0] * 6, 0.0)
    with pytest.raises(EmergencyStopped):
        rig.arm.hold()
    with pytest.raises(EmergencyStopped):
        rig.arm.enable(ENABLE_TIMEOUT_S)
    # Only an explicit operator resume brings it back, through the enable sequence.
    resume_from_emergency_stop(
        rig.arm, confirmed_by_flag, timeout_s=ENABLE_TIMEOUT_S, criteria=RestCriteria(feedback_timeout_s=1.0)
    )
    rig.resets_expected = 1
    assert rig.sim.wait_until(lambda s: not s.estopped, 5.0)
    assert not rig.arm.emergency_stopped


def test_an_arm_already_in_emergency_stop_is_not_enabled_around_it(rig):
    with rig.sim._lock:
        rig.sim.estopped = True  # e.g. stopped by another program before this one started
    assert rig.bus.wait_for(lambda s: s.in_emergency_stop, 5.0) is not None
    with pytest.raises(EmergencyStopped, match="reports an emergency stop"):
        rig.arm.enable(ENABLE_TIMEOUT_S)
    assert not rig.sim.received([p.ID_MOTOR_ENABLE])
    resume_from_emergency_stop(  # the operator's --resume-estop
        rig.arm, confirmed_by_flag, timeout_s=ENABLE_TIMEOUT_S, criteria=RestCriteria(feedback_timeout_s=1.0)
    )
    rig.resets_expected = 1
    assert rig.sim.wait_until(lambda s: not s.estopped and all(s.motors_enabled), 5.0)
