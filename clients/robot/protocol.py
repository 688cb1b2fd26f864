"""AgileX Piper CAN frames: pure encode/decode, no bus and no threads.

The layouts are the vendor SDK's (github.com/agilexrobotics/piper_sdk: the message classes in
``piper_sdk/piper_msgs/msg_v2/transmit`` and ``feedback``, the parser in
``piper_sdk/protocol/protocol_v2/piper_protocol_v2.py``).

Every frame is an 11-bit standard ID with 8 data bytes; multi-byte fields are big-endian. Angles
travel in 0.001°, gripper stroke in 0.001 mm (1 µm), speeds in 0.001 rad/s, currents in 0.001 A,
torques in 0.001 N·m. This module converts between those integers and SI floats (rad, m, rad/s,
A, N·m) so nothing above it ever sees a wire unit.

There is deliberately no encoder for the three frames that cut motor power, so no code path
through this module can produce them:

- the motor-disable flag (0x471 with 0x01) and the gripper "disable" codes (0x159 with 0x00 or
  0x02): disabling cuts motor power and the arm falls;
- 0x150 with byte 0 = 0x02. The SDK lists it as the "resume" value of ``EmergencyStop`` /
  ``MotionCtrl_1``, but its ``ResetPiper()`` sends exactly this frame and is documented as "the
  robot will immediately lose power and fall down, clearing all errors and internal flags"
  (piper_sdk ``interface/piper_interface_v2.py``). It is the only way out of an emergency stop,
  so it exists in this client once, in ``clients/robot/resume.py``, behind an at-rest check of
  the arm's own feedback and an operator's confirmation that the arm is supported.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

# ---- arbitration IDs -----------------------------------------------------------------------------
ID_EMERGENCY_STOP = 0x150
ID_MOTION_CONTROL = 0x151
ID_JOINT_TARGET_12 = 0x155
ID_JOINT_TARGET_34 = 0x156
ID_JOINT_TARGET_56 = 0x157
ID_GRIPPER_CONTROL = 0x159
ID_MOTOR_ENABLE = 0x471

ID_ARM_STATUS = 0x2A1
ID_JOINT_FEEDBACK_12 = 0x2A5
ID_JOINT_FEEDBACK_34 = 0x2A6
ID_JOINT_FEEDBACK_56 = 0x2A7
ID_GRIPPER_FEEDBACK = 0x2A8
ID_MOTOR_HIGH_SPEED_FIRST = 0x251  # 0x251..0x256: motor 1..6
ID_MOTOR_LOW_SPEED_FIRST = 0x261  # 0x261..0x266: motor 1..6

JOINT_TARGET_IDS = (ID_JOINT_TARGET_12, ID_JOINT_TARGET_34, ID_JOINT_TARGET_56)
JOINT_FEEDBACK_IDS = (ID_JOINT_FEEDBACK_12, ID_JOINT_FEEDBACK_34, ID_JOINT_FEEDBACK_56)
MOTOR_HIGH_SPEED_IDS = tuple(range(ID_MOTOR_HIGH_SPEED_FIRST, ID_MOTOR_HIGH_SPEED_FIRST + 6))
MOTOR_LOW_SPEED_IDS = tuple(range(ID_MOTOR_LOW_SPEED_FIRST, ID_MOTOR_LOW_SPEED_FIRST + 6))

NUM_JOINTS = 6
FRAME_BYTES = 8
ALL_MOTORS = 7

# ---- field values --------------------------------------------------------------------------------
CTRL_MODE_CAN = 0x01
MOVE_MODE_JOINT = 0x01  # MOVE J
MIT_MODE_POSITION_VELOCITY = 0x00
MOTOR_FLAG_ENABLE = 0x02
MOTOR_FLAG_DISABLE = 0x01  # never sent; named so tests and the simulated arm can recognise it
GRIPPER_CODE_DISABLE = 0x00  # never sent, for the same reason
GRIPPER_CODE_DISABLE_CLEAR_ERROR = 0x02  # never sent: a disable too
GRIPPER_CODE_ENABLE = 0x01
GRIPPER_CODE_ENABLE_CLEAR_ERROR = 0x03
# 0x150 byte 0 (piper_sdk ``ArmMsgMotionCtrl_1.emergency_stop``); bytes 1-7 (trajectory and
# drag-teach commands, trajectory index, name index, crc) are always 0 in this client.
ESTOP_STOP = 0x01  # the firmware's emergency stop: the joints are damped and the arm sinks slowly
ESTOP_RESET = 0x02  # "resume" = ResetPiper(): motor power is cut, the arm falls (see module doc)
LOW_SPEED_STATUS_ENABLED_BIT = 6
ARM_STATUS_NORMAL = 0x00
ARM_STATUS_EMERGENCY_STOP = 0x01  # 0x2A1 byte 1

# Motor current [A] -> joint torque [N·m] (vendor SDK constants).
EFFORT_PER_AMP = (1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844)

GRIPPER_EFFORT_MAX_NM = 5.0  # u16 field, 0..5000 in 0.001 N·m

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_MILLIDEG_PER_RAD = 180_000.0 / math.pi
_MICROMETRES_PER_M = 1_000_000.0

_TWO_INT32 = struct.Struct(">ii")
_GRIPPER_FB = struct.Struct(">ihBx")
_GRIPPER_CMD = struct.Struct(">iHBB")
_HIGH_SPEED = struct.Struct(">hhi")
_LOW_SPEED = struct.Struct(">HhbBH")
_ARM_STATUS = struct.Struct(">BBBBBBH")


class ProtocolError(ValueError):
    """A frame has the wrong ID or length, or a value does not fit its wire field."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN frame: 11-bit ID and exactly 8 data bytes."""

    arbitration_id: int
    data: bytes

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id <= 0x7FF:
            raise ProtocolError(f"arbitration id {self.arbitration_id:#x} is not an 11-bit standard id")
        if len(self.data) != FRAME_BYTES:
            raise ProtocolError(
                f"frame {self.arbitration_id:#x} needs {FRAME_BYTES} bytes, got {len(self.data)}"
            )


def _check(frame: Frame, expected_id: int | tuple[int, ...]) -> None:
    ids = (expected_id,) if isinstance(expected_id, int) else expected_id
    if frame.arbitration_id not in ids:
        want = ", ".join(f"{i:#x}" for i in ids)
        raise ProtocolError(f"expected frame id {want}, got {frame.arbitration_id:#x}")


def _to_int32(value: float, scale: float, what: str) -> int:
    if not math.isfinite(value):
        raise ProtocolError(f"{what} must be finite, got {value}")
    raw = round(value * scale)
    if not _INT32_MIN <= raw <= _INT32_MAX:
        raise ProtocolError(f"{what} {value} does not fit an int32 field")
    return raw


def rad_to_millideg(angle_rad: float) -> int:
    return _to_int32(angle_rad, _MILLIDEG_PER_RAD, "joint angle")


def millideg_to_rad(raw: int) -> float:
    return raw / _MILLIDEG_PER_RAD


def m_to_micrometres(opening_m: float) -> int:
    return _to_int32(opening_m, _MICROMETRES_PER_M, "gripper stroke")


def micrometres_to_m(raw: int) -> float:
    return raw / _MICROMETRES_PER_M


# ---- commands ------------------------------------------------------------------------------------
def encode_motion_control(speed_percent: int, *, residence: int = 0, install_pos: int = 0) -> Frame:
    """0x151: CAN control, MOVE J, position-velocity mode, at ``speed_percent`` of the rated speed."""
    if not 0 <= speed_percent <= 100:
        raise ProtocolError(f"speed_percent must be in 0..100, got {speed_percent}")
    return Frame(
        ID_MOTION_CONTROL,
        bytes(
            [
                CTRL_MODE_CAN,
                MOVE_MODE_JOINT,
                speed_percent,
                MIT_MODE_POSITION_VELOCITY,
                residence & 0xFF,
                install_pos & 0xFF,
                0,
                0,
            ]
        ),
    )


def encode_joint_targets(joints_rad: tuple[float, ...] | list[float]) -> tuple[Frame, Frame, Frame]:
    """0x155/0x156/0x157: six joint targets [rad] as int32 0.001° pairs (J1J2, J3J4, J5J6).

    No clamping here: limits are the arm layer's job, the codec only refuses what cannot be encoded.
    """
    if len(joints_rad) != NUM_JOINTS:
        raise ProtocolError(f"need {NUM_JOINTS} joint targets, got {len(joints_rad)}")
    raw = [rad_to_millideg(float(q)) for q in joints_rad]
    return (
        Frame(ID_JOINT_TARGET_12, _TWO_INT32.pack(raw[0], raw[1])),
        Frame(ID_JOINT_TARGET_34, _TWO_INT32.pack(raw[2], raw[3])),
        Frame(ID_JOINT_TARGET_56, _TWO_INT32.pack(raw[4], raw[5])),
    )


def encode_gripper(opening_m: float, effort_nm: float, *, clear_error: bool = False) -> Frame:
    """0x159: gripper stroke target [m] with a squeeze-torque limit [N·m]; always an *enable* code."""
    if not 0.0 <= effort_nm <= GRIPPER_EFFORT_MAX_NM:
        raise ProtocolError(f"gripper effort must be in 0..{GRIPPER_EFFORT_MAX_NM} N·m, got {effort_nm}")
    code = GRIPPER_CODE_ENABLE_CLEAR_ERROR if clear_error else GRIPPER_CODE_ENABLE
    return Frame(
        ID_GRIPPER_CONTROL, _GRIPPER_CMD.pack(m_to_micrometres(opening_m), round(effort_nm * 1000), code, 0)
    )


def encode_motor_enable(motor: int = ALL_MOTORS) -> Frame:
    """0x471: enable one motor (1..6) or all (7). There is intentionally no disable counterpart."""
    if not 1 <= motor <= ALL_MOTORS:
        raise ProtocolError(f"motor must be 1..6 or 7 (all), got {motor}")
    return Frame(ID_MOTOR_ENABLE, bytes([motor, MOTOR_FLAG_ENABLE, 0, 0, 0, 0, 0, 0]))


def encode_emergency_stop() -> Frame:
    """0x150 byte0 0x01, as ``MotionCtrl_1(0x01, 0x00, 0x00)``: the firmware's emergency stop.

    There is no counterpart for byte0 0x02 here (see the module docstring).
    """
    return Frame(ID_EMERGENCY_STOP, bytes([ESTOP_STOP, 0, 0, 0, 0, 0, 0, 0]))


def is_power_cutting(frame: Frame) -> bool:
    """Whether sending ``frame`` cuts motor power: a motor or gripper disable, or the 0x150 reset."""
    fid, d = frame.arbitration_id, frame.data
    return (
        (fid == ID_MOTOR_ENABLE and d[1] == MOTOR_FLAG_DISABLE)
        or (fid == ID_GRIPPER_CONTROL and d[6] in (GRIPPER_CODE_DISABLE, GRIPPER_CODE_DISABLE_CLEAR_ERROR))
        or (fid == ID_EMERGENCY_STOP and d[0] == ESTOP_RESET)
    )


# ---- feedback ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ArmStatus:
    """0x2A1 arm status as the firmware reports it (raw codes; see the vendor manual)."""

    ctrl_mode: int
    arm_status: int
    mode_feed: int
    teach_status: int
    motion_status: int
    trajectory_num: int
    error_code: int


@dataclass(frozen=True, slots=True)
class JointPairFeedback:
    """0x2A5/0x2A6/0x2A7: two joint angles [rad]; ``first_joint`` is the 0-based index of the first."""

    first_joint: int
    angles_rad: tuple[float, float]


@dataclass(frozen=True, slots=True)
class GripperFeedback:
    """0x2A8: opening [m], effort [N·m], raw status byte."""

    opening_m: float
    effort_nm: float
    status: int


@dataclass(frozen=True, slots=True)
class MotorHighSpeedFeedback:
    """0x251..0x256: one motor's speed [rad/s], current [A] and the derived joint torque [N·m]."""

    joint: int  # 0-based
    speed_rad_s: float
    current_a: float
    effort_nm: float
    position_raw: int


@dataclass(frozen=True, slots=True)
class MotorLowSpeedFeedback:
    """0x261..0x266: one motor driver's voltage [V], temperatures [°C], status and bus current [A]."""

    joint: int  # 0-based
    voltage_v: float
    driver_temp_c: int
    motor_temp_c: int
    status: int
    bus_current_a: float

    @property
    def enabled(self) -> bool:
        return bool(self.status >> LOW_SPEED_STATUS_ENABLED_BIT & 1)


Feedback = ArmStatus | JointPairFeedback | GripperFeedback | MotorHighSpeedFeedback | MotorLowSpeedFeedback


def decode_arm_status(frame: Frame) -> ArmStatus:
    _check(frame, ID_ARM_STATUS)
    return ArmStatus(*_ARM_STATUS.unpack(frame.data))


def decode_joint_feedback(frame: Frame) -> JointPairFeedback:
    _check(frame, JOINT_FEEDBACK_IDS)
    a, b = _TWO_INT32.unpack(frame.data)
    return JointPairFeedback(
        first_joint=2 * JOINT_FEEDBACK_IDS.index(frame.arbitration_id),
        angles_rad=(millideg_to_rad(a), millideg_to_rad(b)),
    )


def decode_gripper_feedback(frame: Frame) -> GripperFeedback:
    _check(frame, ID_GRIPPER_FEEDBACK)
    stroke, effort, status = _GRIPPER_FB.unpack(frame.data)
    return GripperFeedback(opening_m=micrometres_to_m(stroke), effort_nm=effort / 1000.0, status=status)


def decode_motor_high_speed(frame: Frame) -> MotorHighSpeedFeedback:
    _check(frame, MOTOR_HIGH_SPEED_IDS)
    joint = frame.arbitration_id - ID_MOTOR_HIGH_SPEED_FIRST
    speed, current, position = _HIGH_SPEED.unpack(frame.data)
    current_a = current / 1000.0
    return MotorHighSpeedFeedback(
        joint=joint,
        speed_rad_s=speed / 1000.0,
        current_a=current_a,
        effort_nm=current_a * EFFORT_PER_AMP[joint],
        position_raw=position,
    )


def decode_motor_low_speed(frame: Frame) -> MotorLowSpeedFeedback:
    _check(frame, MOTOR_LOW_SPEED_IDS)
    voltage, driver_temp, motor_temp, status, bus_current = _LOW_SPEED.unpack(frame.data)
    return MotorLowSpeedFeedback(
        joint=frame.arbitration_id - ID_MOTOR_LOW_SPEED_FIRST,
        voltage_v=voltage / 10.0,
        driver_temp_c=driver_temp,
        motor_temp_c=motor_temp,
        status=status,
        bus_current_a=bus_current / 1000.0,
    )


def decode_feedback(frame: Frame) -> Feedback | None:
    """Decode any feedback frame; None for IDs this client does not use (e.g. end-pose frames)."""
    fid = frame.arbitration_id
    if fid == ID_ARM_STATUS:
        return decode_arm_status(frame)
    if fid in JOINT_FEEDBACK_IDS:
        return decode_joint_feedback(frame)
    if fid == ID_GRIPPER_FEEDBACK:
        return decode_gripper_feedback(frame)
    if fid in MOTOR_HIGH_SPEED_IDS:
        return decode_motor_high_speed(frame)
    if fid in MOTOR_LOW_SPEED_IDS:
        return decode_motor_low_speed(frame)
    return None


# ---- feedback encoders (what the arm sends; used by the simulated arm and by tests) -------------
def encode_arm_status(status: ArmStatus) -> Frame:
    return Frame(
        ID_ARM_STATUS,
        _ARM_STATUS.pack(
            status.ctrl_mode,
            status.arm_status,
            status.mode_feed,
            status.teach_status,
            status.motion_status,
            status.trajectory_num,
            status.error_code,
        ),
    )


def encode_joint_feedback(joints_rad: tuple[float, ...] | list[float]) -> tuple[Frame, Frame, Frame]:
    targets = encode_joint_targets(joints_rad)
    return tuple(Frame(fid, f.data) for fid, f in zip(JOINT_FEEDBACK_IDS, targets, strict=True))  # type: ignore[return-value]


def encode_gripper_feedback(opening_m: float, effort_nm: float, status: int = 0) -> Frame:
    return Frame(
        ID_GRIPPER_FEEDBACK,
        _GRIPPER_FB.pack(m_to_micrometres(opening_m), _fit_int16(effort_nm * 1000, "gripper effort"), status),
    )


def encode_motor_high_speed(joint: int, speed_rad_s: float, current_a: float, position_raw: int = 0) -> Frame:
    if not 0 <= joint < NUM_JOINTS:
        raise ProtocolError(f"joint must be 0..5, got {joint}")
    return Frame(
        ID_MOTOR_HIGH_SPEED_FIRST + joint,
        _HIGH_SPEED.pack(
            _fit_int16(speed_rad_s * 1000, "motor speed"),
            _fit_int16(current_a * 1000, "motor current"),
            position_raw,
        ),
    )


def encode_motor_low_speed(
    joint: int,
    *,
    enabled: bool,
    voltage_v: float = 24.0,
    driver_temp_c: int = 30,
    motor_temp_c: int = 30,
    bus_current_a: float = 0.0,
) -> Frame:
    if not 0 <= joint < NUM_JOINTS:
        raise ProtocolError(f"joint must be 0..5, got {joint}")
    status = (1 << LOW_SPEED_STATUS_ENABLED_BIT) if enabled else 0
    return Frame(
        ID_MOTOR_LOW_SPEED_FIRST + joint,
        _LOW_SPEED.pack(
            round(voltage_v * 10), driver_temp_c, motor_temp_c, status, round(bus_current_a * 1000)
        ),
    )


def _fit_int16(value: float, what: str) -> int:
    raw = round(value)
    if not -32768 <= raw <= 32767:
        raise ProtocolError(f"{what} {value} does not fit an int16 field")
    return raw
