"""The AgileX Piper arm as MJCF, built from the vendor's modified-DH parameters.

Each link body's frame is the DH frame of that joint, so MuJoCo's ``qpos`` for joint *i* is the
angle the real arm reports for joint *i* (the DH angle minus the vendor's offset), and a joint
vector recorded in sim means the same pose on the robot (DH table and offsets from the vendor SDK,
piper_sdk ``kinematics/piper_fk.py``, ``C_PiperForwardKinematics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

# The vendor's DH table and limits: one copy, shared with the safeguard (`rewind.kinematics`).
from rewind.kinematics import (  # noqa: F401 (re-exported)
    DH_A,
    DH_ALPHA,
    DH_D,
    DH_THETA_OFFSET,
    JOINT_LOWER,
    JOINT_UPPER,
    TCP_OFFSET,
    _rot_z,
    dh_link_transform,
    forward_kinematics,
)

GRIPPER_MAX_OPENING = 0.07  # m, distance between the finger pads at full stroke

# Position-servo gains and torque limits, sized so the arm tracks a 30 Hz target stream within a
# few millimetres under gravity compensation, and stays below the real motors' torques.
_KP = (300.0, 400.0, 300.0, 60.0, 50.0, 30.0)
_KV = (20.0, 25.0, 15.0, 3.0, 2.0, 1.0)
_FORCE = (60.0, 60.0, 40.0, 12.0, 10.0, 8.0)
_MASS = (0.8, 1.0, 0.5, 0.4, 0.3, 0.3)  # kg per link; the real arm is ~4.2 kg with the gripper
GRIPPER_KP = 1500.0
GRIPPER_FORCE = 30.0  # N, squeeze force limit


def _quat(m: npt.NDArray[np.float64]) -> str:
    """MuJoCo wxyz quaternion string for the rotation part of a (4, 4) transform."""
    r = m[:3, :3]
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    if w > 1e-6:
        x = (r[2, 1] - r[1, 2]) / (4 * w)
        y = (r[0, 2] - r[2, 0]) / (4 * w)
        z = (r[1, 0] - r[0, 1]) / (4 * w)
    else:  # 180° rotation: recover the axis from the diagonal
        x = math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
        y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 1])
        z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[0, 2])
    return f"{w:.9f} {x:.9f} {y:.9f} {z:.9f}"


def _vec(v: npt.ArrayLike) -> str:
    return " ".join(f"{float(x):.6f}" for x in np.asarray(v).ravel())


@dataclass(frozen=True, slots=True)
class ArmNames:
    """MJCF element names of one arm (all carry the arm's prefix, e.g. ``left_``)."""

    prefix: str

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(f"{self.prefix}joint{i}" for i in range(1, 7))

    @property
    def fingers(self) -> tuple[str, str]:
        return (f"{self.prefix}finger_left", f"{self.prefix}finger_right")

    @property
    def actuators(self) -> tuple[str, ...]:
        return (*(f"{self.prefix}act{i}" for i in range(1, 7)), f"{self.prefix}act_gripper")

    @property
    def tendon(self) -> str:
        return f"{self.prefix}gripper_opening"

    @property
    def tcp_site(self) -> str:
        return f"{self.prefix}tcp"

    @property
    def wrist_camera(self) -> str:
        return f"{self.prefix}wrist" if self.prefix == "" else f"wrist_{self.prefix.rstrip('_')}"

    @property
    def gripper_body(self) -> str:
        return f"{self.prefix}gripper"

    @property
    def finger_geoms(self) -> tuple[str, str]:
        return (f"{self.prefix}pad_left", f"{self.prefix}pad_right")


# Robot geoms: contype 2 / conaffinity 1 so they touch the environment (contype 1 / conaffinity 3)
# but never each other; self-collision is not what these tasks test and would make the folded home
# pose a contact soup.
ROBOT_CONTACT = 'contype="2" conaffinity="1"'


def arm_body_xml(
    names: ArmNames, base_pos: tuple[float, float, float], base_yaw: float, rgba: str, pedestal: float
) -> str:
    """The kinematic tree of one arm, to place inside ``<worldbody>``.

    pedestal: height [m] of the riser block under the base (drawn from the base down to the table).
    """
    p = names.prefix
    lines: list[str] = []
    yaw_q = _quat(_rot_z(base_yaw))
    lines.append(f'<body name="{p}base" pos="{_vec(base_pos)}" quat="{yaw_q}">')
    lines.append(
        f'<geom type="cylinder" size="0.05 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.22 1" {ROBOT_CONTACT} mass="1"/>'
    )
    if pedestal > 0:
        lines.append(
            f'<geom type="box" size="0.08 0.08 {pedestal / 2}" pos="0 0 {-pedestal / 2}" '
            f'rgba="0.35 0.35 0.38 1" {ROBOT_CONTACT} mass="0"/>'
        )
    close = 1
    for i in range(6):
        m = dh_link_transform(i, 0.0)
        pos = m[:3, 3]
        # The link from the parent frame's origin to this joint is drawn in the parent body.
        if np.linalg.norm(pos) > 1e-6:
            lines.append(
                f'<geom type="capsule" fromto="0 0 0 {_vec(pos)}" size="0.032" rgba="{rgba}" {ROBOT_CONTACT} mass="0"/>'
            )
        lines.append(f'<body name="{p}link{i + 1}" pos="{_vec(pos)}" quat="{_quat(m)}" gravcomp="1">')
        lines.append(
            f'<joint name="{p}joint{i + 1}" axis="0 0 1" range="{JOINT_LOWER[i]} {JOINT_UPPER[i]}" '
            f'armature="0.02" damping="0.5" actuatorgravcomp="true"/>'
        )
        lines.append(
            f'<geom type="cylinder" size="0.038 0.035" rgba="0.15 0.15 0.17 1" {ROBOT_CONTACT} mass="{_MASS[i]}"/>'
        )
        close += 1
    # Gripper on the flange: palm, two slide fingers, TCP site, wrist camera.
    lines.append(f'<body name="{p}gripper" pos="0 0 0" gravcomp="1">')
    lines.append(
        f'<geom type="box" size="0.03 0.045 0.03" pos="0 0 0.035" rgba="0.25 0.25 0.28 1" {ROBOT_CONTACT} mass="0.3"/>'
    )
    lines.append(
        f'<camera name="{names.wrist_camera}" pos="0.07 0 0.03" xyaxes="0 -1 0 -0.82 0 -0.57" fovy="75"/>'
    )
    lines.append(f'<site name="{p}tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 0.5" group="4"/>')
    half = GRIPPER_MAX_OPENING / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        lines.append(f'<body name="{p}finger_{side}" pos="0 0 0.065" gravcomp="1">')
        lines.append(
            f'<joint name="{p}finger_{side}" type="slide" axis="0 {sign} 0" range="0 {half}" '
            f'armature="0.01" damping="2" actuatorgravcomp="true"/>'
        )
        # The pad's inner face sits on the gripper's mid-plane when the joint is at 0.
        lines.append(
            f'<geom name="{p}pad_{side}" type="box" size="0.012 0.006 0.025" pos="0 {sign * 0.006} 0.07" '
            f'rgba="0.8 0.8 0.82 1" {ROBOT_CONTACT} friction="1.5 0.02 0.002" condim="4" '
            f'solref="0.004 1" mass="0.05"/>'
        )
        lines.append("</body>")
    lines.append("</body>")  # gripper
    lines.extend(["</body>"] * close)
    return "\n".join(lines)


def arm_actuator_xml(names: ArmNames) -> str:
    """Position servos for the 6 joints and the gripper's opening (a tendon over both fingers)."""
    out = []
    for i, j in enumerate(names.joints):
        out.append(
            f'<position name="{names.actuators[i]}" joint="{j}" kp="{_KP[i]}" kv="{_KV[i]}" '
            f'ctrlrange="{JOINT_LOWER[i]} {JOINT_UPPER[i]}" forcerange="{-_FORCE[i]} {_FORCE[i]}"/>'
        )
    out.append(
        f'<position name="{names.actuators[6]}" tendon="{names.tendon}" kp="{GRIPPER_KP}" kv="30" '
        f'ctrlrange="0 {GRIPPER_MAX_OPENING}" forcerange="{-GRIPPER_FORCE} {GRIPPER_FORCE}"/>'
    )
    return "\n".join(out)


def arm_tendon_equality_xml(names: ArmNames) -> tuple[str, str]:
    """(tendon, equality) MJCF: the opening is the sum of both slides, kept symmetric like the real linkage."""
    fl, fr = names.fingers
    tendon = (
        f'<fixed name="{names.tendon}"><joint joint="{fl}" coef="1"/><joint joint="{fr}" coef="1"/></fixed>'
    )
    equality = f'<joint joint1="{fl}" joint2="{fr}" polycoef="0 1 0 0 0" solref="0.005 1"/>'
    return tendon, equality
