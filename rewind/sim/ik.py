"""Damped-least-squares inverse kinematics on MuJoCo's site Jacobians.

Solves on a private ``MjData`` so the simulation being controlled is never touched.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def top_down_rotation(yaw: float) -> F64:
    """(3, 3) TCP orientation pointing straight down, fingers closing along (-sin yaw, cos yaw, 0)."""
    y = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([np.cross(y, z), y, z])


def _rotation_error(target: F64, current: F64) -> F64:
    """(3,) axis-angle of target @ current.T (world frame)."""
    r = target @ current.T
    angle_cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.zeros(3)
    return axis / s * math.acos(angle_cos)


class ArmIK:
    """IK for one arm's TCP site over that arm's six joints.

    ``solve(q0, pos, rot)`` returns (6,) joint angles within limits whose TCP best matches the
    target pose: pos (3,) metres in world frame, rot (3, 3) world rotation.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        joint_names: tuple[str, ...],
        site_name: str,
        *,
        damping: float = 0.02,
        rotation_weight: float = 0.3,
    ) -> None:
        self._model = model
        self._data = mujoco.MjData(model)
        self._site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
        if self._site < 0:
            raise ValueError(f"no site {site_name!r}")
        joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names]
        if min(joint_ids) < 0:
            raise ValueError(f"unknown joint in {joint_names}")
        self._qadr = np.array([model.jnt_qposadr[j] for j in joint_ids])
        self._dadr = np.array([model.jnt_dofadr[j] for j in joint_ids])
        self._lo = model.jnt_range[joint_ids, 0].copy()
        self._hi = model.jnt_range[joint_ids, 1].copy()
        self._damping2 = damping**2
        # Radians are weighed against metres: 0.3 m per rad keeps both errors comparable at the TCP.
        self._w = np.array([1.0, 1.0, 1.0, rotation_weight, rotation_weight, rotation_weight])
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def tcp_pose(self, q: F64) -> tuple[F64, F64]:
        """(pos (3,), rot (3, 3)) of the TCP for joint angles q (6,) with other joints at qpos0."""
        self._set(q)
        return self._data.site_xpos[self._site].copy(), self._data.site_xmat[self._site].reshape(3, 3).copy()

    def _set(self, q: F64) -> None:
        self._data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self._model, self._data)
        mujoco.mj_comPos(self._model, self._data)

    def solve(self, q0: F64, pos: F64, rot: F64, *, iterations: int = 30, tol: float = 1e-4) -> F64:
        q = np.clip(np.asarray(q0, dtype=np.float64).copy(), self._lo, self._hi)
        for _ in range(iterations):
            self._set(q)
            err = np.concatenate(
                [
                    pos - self._data.site_xpos[self._site],
                    _rotation_error(rot, self._data.site_xmat[self._site].reshape(3, 3)),
                ]
            )
            werr = err * self._w
            if float(np.linalg.norm(werr)) < tol:
                break
            mujoco.mj_jacSite(self._model, self._data, self._jacp, self._jacr, self._site)
            jac = np.vstack([self._jacp[:, self._dadr], self._jacr[:, self._dadr]]) * self._w[:, None]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + self._damping2 * np.eye(6), werr)
            # Cap the step so a far target does not throw the arm across its workspace in one go.
            norm = float(np.linalg.norm(dq))
            if norm > 0.3:
                dq *= 0.3 / norm
            q = np.clip(q + dq, self._lo, self._hi)
        return q

    def pose_error(self, q: F64, pos: F64, rot: F64) -> tuple[float, float]:
        """(position error [m], rotation error [rad]) of q's TCP against the target."""
        p, r = self.tcp_pose(q)
        return float(np.linalg.norm(pos - p)), float(np.linalg.norm(_rotation_error(rot, r)))
