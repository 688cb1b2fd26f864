"""Piper CAN frames: exact bytes, big-endian, 0.001° / 0.001 mm units, signed values (as the vendor
SDK piper_sdk ``piper_msgs/msg_v2/transmit`` and ``feedback`` define them)."""

import math

import pytest

from clients.robot import protocol as p


def test_joint_targets_are_big_endian_signed_millidegrees():
    f12, f34, f56 = p.encode_joint_targets([0.5, -1.0, math.pi / 2, -math.pi / 4, 0.0, -0.0])
    assert (f12.arbitration_id, f34.arbitration_id, f56.arbitration_id) == (0x155, 0x156, 0x157)
    # 0.5 rad = 28647.9 m° -> 28648 = 0x00006FE8; -1 rad = -57295.8 -> -57296 = 0xFFFF2030
    assert f12.data == bytes.fromhex("00006fe8ffff2030")
    # 90° = 90000 = 0x00015F90; -45° = -45000 = 0xFFFF5038
    assert f34.data == bytes.fromhex("00015f90ffff5038")
    assert f56.data == bytes(8)


def test_joint_feedback_decodes_to_radians():
    fb = p.decode_joint_feedback(p.Frame(0x2A6, bytes.fromhex("00015f90ffff5038")))
    assert fb.first_joint == 2
    assert fb.angles_rad == pytest.approx((math.pi / 2, -math.pi / 4), abs=1e-12)
    round_trip = [
        p.decode_joint_feedback(f) for f in p.encode_joint_feedback([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    ]
    angles = [a for pair in round_trip for a in pair.angles_rad]
    # Quantisation is 0.001° = 1.75e-5 rad.
    assert angles == pytest.approx([0.1, -0.2, 0.3, -0.4, 0.5, -0.6], abs=1e-5)


def test_gripper_command_bytes():
    frame = p.encode_gripper(0.035, 1.0)
    assert frame.arbitration_id == 0x159
    # stroke 35000 µm = 0x000088B8, effort 1000 (0.001 N·m) = 0x03E8, code 0x01 enable, set_zero 0
    assert frame.data == bytes.fromhex("000088b803e80100")
    assert p.encode_gripper(0.0, 0.0, clear_error=True).data == bytes.fromhex("0000000000000300")


def test_gripper_feedback_decodes_signed_effort():
    fb = p.decode_gripper_feedback(p.Frame(0x2A8, bytes.fromhex("00011170fe0c4000")))
    assert fb.opening_m == pytest.approx(0.07)
    assert fb.effort_nm == pytest.approx(-0.5)
    assert fb.status == 0x40


def test_high_speed_motor_feedback_gives_velocity_and_effort_from_current():
    fb = p.decode_motor_high_speed(p.Frame(0x252, bytes.fromhex("fa2407d000000064")))
    assert fb.joint == 1
    assert fb.speed_rad_s == pytest.approx(-1.5)
    assert fb.current_a == pytest.approx(2.0)
    assert fb.effort_nm == pytest.approx(2.0 * 1.18125)  # J1-J3 constant
    assert fb.position_raw == 100
    j4 = p.decode_motor_high_speed(p.encode_motor_high_speed(3, 0.25, -1.0))
    assert (j4.joint, j4.speed_rad_s, j4.effort_nm) == (3, pytest.approx(0.25), pytest.approx(-0.95844))


def test_low_speed_feedback_enabled_bit_and_arm_status():
    on = p.decode_motor_low_speed(p.Frame(0x263, bytes.fromhex("00f0001e1f400064")))
    assert (on.joint, on.voltage_v, on.driver_temp_c, on.motor_temp_c, on.enabled) == (2, 24.0, 30, 31, True)
    assert on.bus_current_a == pytest.approx(0.1)
    assert not p.decode_motor_low_speed(p.encode_motor_low_speed(0, enabled=False)).enabled
    status = p.decode_arm_status(p.Frame(0x2A1, bytes.fromhex("0100010000000102")))
    assert (status.ctrl_mode, status.mode_feed, status.error_code) == (1, 1, 0x0102)


def test_command_frames_exact():
    assert p.encode_motion_control(50).data == bytes.fromhex("0101320000000000")
    assert p.encode_motion_control(50).arbitration_id == 0x151
    enable = p.encode_motor_enable()
    assert (enable.arbitration_id, enable.data) == (0x471, bytes.fromhex("0702000000000000"))
    estop = p.encode_emergency_stop()
    assert (estop.arbitration_id, estop.data) == (0x150, bytes.fromhex("0100000000000000"))
    assert not hasattr(p, "encode_emergency_resume")  # the power-cutting reset has no encoder


def test_decode_feedback_dispatch_and_unknown_ids():
    assert isinstance(p.decode_feedback(p.Frame(0x2A5, bytes(8))), p.JointPairFeedback)
    assert isinstance(p.decode_feedback(p.Frame(0x256, bytes(8))), p.MotorHighSpeedFeedback)
    assert p.decode_feedback(p.Frame(0x2A2, bytes(8))) is None  # end-pose frames are not used


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: p.Frame(0x155, bytes(7)), "8 bytes"),
        (lambda: p.Frame(0x800, bytes(8)), "11-bit"),
        (lambda: p.decode_joint_feedback(p.Frame(0x2A1, bytes(8))), "expected frame id"),
        (lambda: p.encode_joint_targets([0.0] * 5), "6 joint"),
        (lambda: p.encode_joint_targets([math.nan] + [0.0] * 5), "finite"),
        (lambda: p.encode_joint_targets([1e9] + [0.0] * 5), "int32"),
        (lambda: p.encode_gripper(0.01, 6.0), "effort"),
        (lambda: p.encode_motion_control(101), "speed_percent"),
        (lambda: p.encode_motor_enable(0), "motor"),
    ],
)
def test_bad_input_is_a_clear_error(call, match):
    with pytest.raises(p.ProtocolError, match=match):
        call()


def test_there_is_no_way_to_encode_a_motor_disable():
    # The codec can only produce enable flags; disabling drops the arm.
    names = [n for n in dir(p) if n.startswith("encode_")]
    assert not [n for n in names if "disable" in n]
    for motor in range(1, 8):
        assert p.encode_motor_enable(motor).data[1] == p.MOTOR_FLAG_ENABLE
