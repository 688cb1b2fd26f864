"""The AgileX Piper's kinematics, numpy only: forward kinematics from the vendor's modified-DH
table, and the joint angles that lift the tool straight up (a respawn's first move).

The DH table and offsets are the vendor SDK's (piper_sdk ``kinematics/piper_fk.py``,
``C_PiperForwardKinematics``); joint angles are in the convention the arm reports (the DH angle
minus the vendor's offset), the one the simulator (`rewind.sim.piper`, built from this table) and
the robot client use. The safeguard imports this module, so it needs no simulator.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

# Modified DH (Craig): T_i = RotX(alpha_i) TransX(a_i) RotZ(theta_i + offset_i) TransZ(d_i); metres.
DH_A = (0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0)
DH_ALPHA = (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2)
DH_D = (0.123, 0.0, 0.0, 0.25075, 0.0, 0.091)
# Firmware with the 2° J2/J3 offset (the current one).
DH_THETA_OFFSET = (0.0, math.radians(-172.22), math.radians(-102.78), 0.0, 0.0, 0.0)

JOINT_LOWER = (-2.618, 0.0, -2.967, -1.745, -1.22, -2.094)
JOINT_UPPER = (2.618, 3.14, 0.0, 1.745, 1.22, 2.094)

# Distance from the flange (DH frame 6) to the point midway between the finger pads.
TCP_OFFSET = 0.135

# How closely `lifted_joints` must reach the lifted pose, and how it weighs radians against metres.
LIFT_TOLERANCE_M = 2e-3
LIFT_TOLERANCE_RAD = 0.02
_ROTATION_WEIGHT = 0.3  # m per rad: both errors comparable at the tool


def _rot_x(t: float) -> F64:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=np.float64)


def _rot_z(t: float) -> F64:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def _trans(x: float, z: float) -> F64:
    t = np.eye(4)
    t[0, 3], t[2, 3] = x, z
    return t


def dh_link_transform(i: int, q: float = 0.0) -> F64:
    """(4, 4) transform from DH frame i-1 to frame i (0-based joint index i) at joint angle q."""
    return _rot_x(DH_ALPHA[i]) @ _trans(DH_A[i], 0.0) @ _rot_z(q + DH_THETA_OFFSET[i]) @ _trans(0.0, DH_D[i])


def forward_kinematics(q: npt.ArrayLike) -> F64:
    """(4, 4) flange pose in the arm base frame for joint angles q: (6,) rad (vendor convention)."""
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != (6,):
        raise ValueError(f"q must be (6,), got {qa.shape}")
    t = np.eye(4)
    for i in range(6):
        t = t @ dh_link_transform(i, float(qa[i]))
    return t


def tool_pose(q: npt.ArrayLike) -> F64:
    """(4, 4) pose of the point between the finger pads (the flange moved TCP_OFFSET along its z)."""
    t = forward_kinematics(q)
    t[:3, 3] += TCP_OFFSET * t[:3, 2]
    return t


def _error(target: F64, current: F64) -> F64:
    """(6,) weighted (position, rotation-vector) error of ``current`` against ``target``."""
    r = target[:3, :3] @ current[:3, :3].T
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = math.sin(angle)
    rot = axis * (angle / (2.0 * s)) if s > 1e-9 else 0.5 * axis
    return np.concatenate([target[:3, 3] - current[:3, 3], _ROTATION_WEIGHT * rot])


def _frames(q: F64) -> tuple[F64, F64, F64]:
    """(tool pose (4, 4), joint axes (6, 3), points on them (6, 3)) in the base frame."""
    t = np.eye(4)
    axes = np.empty((6, 3))
    points = np.empty((6, 3))
    for i in range(6):
        t = t @ _LEAD[i]  # RotX(alpha) TransX(a): joint i turns about this frame's z axis
        axes[i], points[i] = t[:3, 2], t[:3, 3]
        t = t @ _rot_z(float(q[i]) + DH_THETA_OFFSET[i]) @ _trans(0.0, DH_D[i])
    t[:3, 3] += TCP_OFFSET * t[:3, 2]
    return t, axes, points


_LEAD = tuple(_rot_x(DH_ALPHA[i]) @ _trans(DH_A[i], 0.0) for i in range(6))


def lifted_joints(q: npt.ArrayLike, lift_m: float, *, iterations: int = 30) -> F64 | None:
    """(6,) joint angles that put the tool ``lift_m`` metres higher in the base frame (straight
    up for an arm mounted upright), its orientation unchanged; None where no angles within the
    joint limits reach that pose within LIFT_TOLERANCE_M / LIFT_TOLERANCE_RAD (out of reach, or
    past a limit). Damped least squares from ``q`` on the geometric Jacobian (one forward pass
    per iteration: well under a millisecond each)."""
    q0 = np.asarray(q, dtype=np.float64)
    if q0.shape != (6,) or not np.isfinite(q0).all() or not math.isfinite(lift_m):
        raise ValueError("q must be 6 finite joint angles and lift_m finite")
    lo, hi = np.asarray(JOINT_LOWER), np.asarray(JOINT_UPPER)
    target = tool_pose(q0)
    target[2, 3] += lift_m
    x = np.clip(q0, lo, hi)
    jac = np.empty((6, 6))
    for _ in range(iterations):
        tool, axes, points = _frames(x)
        err = _error(target, tool)
        if (
            np.linalg.norm(err[:3]) < LIFT_TOLERANCE_M / 10
            and np.linalg.norm(err[3:]) < _ROTATION_WEIGHT * 1e-3
        ):
            break
        jac[:3] = np.cross(axes, tool[:3, 3] - points).T
        jac[3:] = _ROTATION_WEIGHT * axes.T
        step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
        norm = float(np.linalg.norm(step))
        if norm > 0.3:  # rad: a small move stays a small move
            step *= 0.3 / norm
        x = np.clip(x + step, lo, hi)
    err = _error(target, tool_pose(x))
    if (
        np.linalg.norm(err[:3]) > LIFT_TOLERANCE_M
        or np.linalg.norm(err[3:]) / _ROTATION_WEIGHT > LIFT_TOLERANCE_RAD
    ):
        return None
    return x
