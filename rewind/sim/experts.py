"""Scripted experts: Cartesian waypoints, solved by damped-least-squares IK into joint targets.

Each expert is a closed-loop state machine over the observation (joint positions from
``observation.state``, object poses from the privileged ``observation.environment_state``), so it
re-plans when a perturbation undoes a subtask, the way a human demonstrator would.
"""

from __future__ import annotations

import abc
import math

import numpy as np
import numpy.typing as npt

from rewind.observation import Observation
from rewind.sim.env import TaskEnv
from rewind.sim.ik import ArmIK, top_down_rotation
from rewind.sim.piper import GRIPPER_MAX_OPENING
from rewind.sim.scene import TABLE_TOP
from rewind.sim.tasks import Drawer, Handover, PickPlace

F64 = npt.NDArray[np.float64]

OPEN = GRIPPER_MAX_OPENING
CLOSED = 0.0  # the servo squeezes with its force limit until the pads stop on the object
FAST = 0.30  # m/s through free space
SLOW = 0.12  # m/s near contact
YAW_RATE = 2.0  # rad/s
HOLD_RADIUS = 0.035  # m between TCP and object centre that counts as "in hand"


def _yaw_of(quat: npt.ArrayLike) -> float:
    w, x, y, z = (float(v) for v in np.asarray(quat))
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(angle: float, period: float) -> float:
    """angle mapped into [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


class ArmMover:
    """Moves one arm's commanded TCP toward a target pose at a bounded speed.

    The commanded pose (not the measured one) is integrated, so the arm follows a smooth
    straight-line path and servo lag does not feed back into the plan.
    """

    def __init__(self, env: TaskEnv, arm_index: int) -> None:
        names = env.task.arms[arm_index].names
        self._ik = ArmIK(env.model, names.joints, names.tcp_site)
        self._offset = 21 * arm_index
        self._dt = 1.0 / env.spec.control_hz
        self.q = np.zeros(6)
        self.pos = np.zeros(3)
        self.yaw = 0.0
        self.gripper = OPEN
        self.home_pos = np.zeros(3)

    def measured_q(self, obs: Observation) -> F64:
        return obs.state[self._offset : self._offset + 6].astype(np.float64)

    def measured_opening(self, obs: Observation) -> float:
        return float(obs.state[self._offset + 6])

    def reset(self, obs: Observation) -> None:
        self.q = self.measured_q(obs)
        pos, rot = self._ik.tcp_pose(self.q)
        self.pos = pos
        # Fingers close along the TCP's y axis; recover the yaw from it.
        self.yaw = math.atan2(-rot[0, 1], rot[1, 1])
        self.gripper = self.measured_opening(obs)
        self.home_pos = pos.copy()

    def tcp(self, obs: Observation) -> F64:
        return self._ik.tcp_pose(self.measured_q(obs))[0]

    def move(self, target: npt.ArrayLike, yaw: float, speed: float) -> bool:
        """Advance one control step toward (target, yaw); True once the command has arrived."""
        t = np.asarray(target, dtype=np.float64)
        delta = t - self.pos
        dist = float(np.linalg.norm(delta))
        step = speed * self._dt
        self.pos = t.copy() if dist <= step else self.pos + delta * (step / dist)
        dyaw = _wrap(yaw - self.yaw, 2 * math.pi)
        max_dyaw = YAW_RATE * self._dt
        self.yaw += float(np.clip(dyaw, -max_dyaw, max_dyaw))
        self.q = self._ik.solve(self.q, self.pos, top_down_rotation(self.yaw), iterations=12)
        return dist <= step and abs(dyaw) <= max_dyaw

    def action(self) -> F64:
        return np.concatenate([self.q, [self.gripper]])


class Expert(abc.ABC):
    """Closed-loop scripted demonstrator: ``reset(obs)`` once per episode, then ``act(obs)``."""

    def __init__(self, env: TaskEnv) -> None:
        self._env = env
        self._arms = [ArmMover(env, i) for i in range(env.spec.num_arms)]
        self.stage = 0
        self._wait = 0

    def reset(self, obs: Observation) -> None:
        for arm in self._arms:
            arm.reset(obs)
        self.stage = 0
        self._wait = 0

    def act(self, obs: Observation) -> npt.NDArray[np.float32]:
        """(D,) float32 joint-position action for this observation."""
        if obs.environment_state is None:
            raise ValueError("scripted experts need the privileged environment_state")
        self._plan(obs, obs.environment_state.astype(np.float64))
        return np.concatenate([a.action() for a in self._arms]).astype(np.float32)

    def _dwell(self, steps: int) -> bool:
        """True once this has been called on ``steps`` consecutive control steps."""
        self._wait += 1
        if self._wait >= steps:
            self._wait = 0
            return True
        return False

    def _go(self, stage: int) -> None:
        self.stage = stage
        self._wait = 0

    @abc.abstractmethod
    def _plan(self, obs: Observation, es: F64) -> None:
        """Set each arm's command for this step from the observation and environment state."""


class PickPlaceExpert(Expert):
    APPROACH, DESCEND, GRASP, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)

    def _plan(self, obs: Observation, es: F64) -> None:
        arm = self._arms[0]
        cube, bin_xy = es[0:3], es[7:9]
        yaw = _wrap(_yaw_of(es[3:7]), math.pi / 2)
        half = PickPlace.CUBE_HALF
        in_hand = float(np.linalg.norm(arm.tcp(obs) - cube)) < HOLD_RADIUS
        s = self.stage
        if s in (self.LIFT, self.CARRY, self.LOWER) and not in_hand:
            self._go(s := self.APPROACH)  # dropped or knocked away: go pick it up again
        grasp_z = max(cube[2], TABLE_TOP + 0.03)
        lift_z = TABLE_TOP + 0.14
        if s == self.APPROACH:
            arm.gripper = OPEN
            if arm.move((cube[0], cube[1], grasp_z + 0.08), yaw, FAST):
                self._go(self.DESCEND)
        elif s == self.DESCEND:
            if arm.move((cube[0], cube[1], grasp_z), yaw, SLOW) and self._dwell(2):
                self._go(self.GRASP)
        elif s == self.GRASP:
            arm.gripper = CLOSED
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(10):
                self._go(self.LIFT)
        elif s == self.LIFT:
            if arm.move((arm.pos[0], arm.pos[1], lift_z), arm.yaw, SLOW):
                self._go(self.CARRY)
        elif s == self.CARRY:
            if arm.move((bin_xy[0], bin_xy[1], lift_z), 0.0, FAST):
                self._go(self.LOWER)
        elif s == self.LOWER:
            if arm.move((bin_xy[0], bin_xy[1], TABLE_TOP + 0.03 + half + 0.02), 0.0, SLOW):
                self._go(self.RELEASE)
        elif s == self.RELEASE:
            arm.gripper = OPEN
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(8):
                self._go(self.RETREAT)
        else:
            if not self._cube_in_bin(cube, bin_xy) and cube[2] < TABLE_TOP + 2 * half:
                self._go(self.APPROACH)
            else:
                arm.move((bin_xy[0], bin_xy[1], lift_z), 0.0, SLOW)

    @staticmethod
    def _cube_in_bin(cube: F64, bin_xy: F64) -> bool:
        return bool(np.all(np.abs(cube[:2] - bin_xy) < PickPlace.BIN_INNER / 2))


class DrawerExpert(Expert):
    (
        TO_HANDLE,
        DOWN_HANDLE,
        GRIP_HANDLE,
        PULL,
        LET_GO,
        UP,
        TO_CUBE,
        DOWN_CUBE,
        GRIP_CUBE,
        LIFT,
        TO_SLOT,
        LOWER,
        DROP,
        UP2,
        TO_HANDLE2,
        DOWN_HANDLE2,
        GRIP_HANDLE2,
        PUSH,
        LET_GO2,
        RETREAT,
    ) = range(20)
    PULL_TO = 0.13  # m of opening the expert aims for
    SLOT_X = 0.055  # m, drawer-frame x where the cube goes (inside the exposed part)

    def _plan(self, obs: Observation, es: F64) -> None:
        arm = self._arms[0]
        cube = es[0:3]
        opening, cab = float(es[7]), es[8:10]
        yaw = _wrap(_yaw_of(es[3:7]), math.pi / 2)
        handle = np.array([cab[0] + Drawer.HANDLE_X - opening, cab[1], TABLE_TOP + Drawer.HANDLE_Z + 0.005])
        above_handle = handle + np.array([0.0, 0.0, 0.08])
        in_hand = float(np.linalg.norm(arm.tcp(obs) - cube)) < HOLD_RADIUS
        lx = cube[0] - cab[0] + opening
        cube_in_drawer = 0.0 < lx < Drawer.TRAY_X[1] and abs(cube[1] - cab[1]) < Drawer.TRAY_Y
        safe_z = TABLE_TOP + 0.15
        s = self.stage
        # Re-plan when the world disagrees with the plan (a perturbation, or a slip).
        if self.TO_CUBE <= s <= self.LOWER and opening < Drawer.OPEN_ENOUGH:
            self._go(s := self.UP)
        if s in (self.LIFT, self.TO_SLOT, self.LOWER) and not in_hand:
            self._go(s := self.TO_CUBE)
        if self.UP2 <= s <= self.PUSH and not cube_in_drawer:
            self._go(s := self.UP2)

        if s == self.TO_HANDLE:
            arm.gripper = OPEN
            if arm.move(above_handle, 0.0, FAST):
                self._go(self.DOWN_HANDLE)
        elif s == self.DOWN_HANDLE:
            if arm.move(handle, 0.0, SLOW) and self._dwell(2):
                self._go(self.GRIP_HANDLE)
        elif s == self.GRIP_HANDLE:
            arm.gripper = CLOSED
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(8):
                self._go(self.PULL)
        elif s == self.PULL:
            target = handle.copy()
            target[0] = cab[0] + Drawer.HANDLE_X - self.PULL_TO
            if arm.move(target, 0.0, SLOW) and self._dwell(3):
                self._go(self.LET_GO)
        elif s == self.LET_GO:
            arm.gripper = OPEN
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(6):
                self._go(self.UP)
        elif s == self.UP:
            arm.gripper = OPEN
            if arm.move((arm.pos[0], arm.pos[1], safe_z), arm.yaw, FAST):
                if opening < Drawer.OPEN_ENOUGH:
                    self._go(self.TO_HANDLE)
                else:
                    self._go(self.TO_CUBE)
        elif s == self.TO_CUBE:
            arm.gripper = OPEN
            grasp_z = max(cube[2], TABLE_TOP + 0.03)
            if arm.move((cube[0], cube[1], max(grasp_z + 0.08, arm.pos[2] - 0.0)), yaw, FAST):
                self._go(self.DOWN_CUBE)
        elif s == self.DOWN_CUBE:
            grasp_z = max(cube[2], TABLE_TOP + 0.03)
            if arm.move((cube[0], cube[1], grasp_z), yaw, SLOW) and self._dwell(2):
                self._go(self.GRIP_CUBE)
        elif s == self.GRIP_CUBE:
            arm.gripper = CLOSED
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(10):
                self._go(self.LIFT)
        elif s == self.LIFT:
            if arm.move((arm.pos[0], arm.pos[1], safe_z), arm.yaw, SLOW):
                self._go(self.TO_SLOT)
        elif s == self.TO_SLOT:
            slot = (cab[0] - opening + self.SLOT_X, cab[1], safe_z)
            if arm.move(slot, 0.0, FAST):
                self._go(self.LOWER)
        elif s == self.LOWER:
            slot = (cab[0] - opening + self.SLOT_X, cab[1], TABLE_TOP + 0.068)
            if arm.move(slot, 0.0, SLOW):
                self._go(self.DROP)
        elif s == self.DROP:
            arm.gripper = OPEN
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(8):
                self._go(self.UP2)
        elif s == self.UP2:
            arm.gripper = OPEN
            if arm.move((arm.pos[0], arm.pos[1], safe_z), arm.yaw, FAST):
                self._go(self.TO_CUBE if not cube_in_drawer else self.TO_HANDLE2)
        elif s == self.TO_HANDLE2:
            if arm.move(above_handle, 0.0, FAST):
                self._go(self.DOWN_HANDLE2)
        elif s == self.DOWN_HANDLE2:
            if arm.move(handle, 0.0, SLOW) and self._dwell(2):
                self._go(self.GRIP_HANDLE2)
        elif s == self.GRIP_HANDLE2:
            arm.gripper = CLOSED
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(8):
                self._go(self.PUSH)
        elif s == self.PUSH:
            target = handle.copy()
            target[0] = cab[0] + Drawer.HANDLE_X + 0.004
            if arm.move(target, 0.0, SLOW) and self._dwell(4):
                self._go(self.LET_GO2)
        elif s == self.LET_GO2:
            arm.gripper = OPEN
            arm.move(arm.pos, arm.yaw, SLOW)
            if self._dwell(6):
                self._go(self.RETREAT)
        else:
            arm.gripper = OPEN
            arm.move((arm.pos[0] - 0.05, arm.pos[1], safe_z), arm.yaw, SLOW)
            if not cube_in_drawer:
                self._go(self.TO_CUBE if opening >= Drawer.OPEN_ENOUGH else self.TO_HANDLE)
            elif opening > Drawer.CLOSED:
                self._go(self.TO_HANDLE2)


class HandoverExpert(Expert):
    (
        L_APPROACH,
        L_DESCEND,
        L_GRASP,
        L_LIFT,
        L_PRESENT,
        R_APPROACH,
        R_DESCEND,
        R_GRASP,
        L_RELEASE,
        L_AWAY,
        R_CARRY,
        R_LOWER,
        R_RELEASE,
        R_RETREAT,
    ) = range(14)
    HANDOVER_AT = (0.26, 0.0, TABLE_TOP + 0.11)  # block centre during the exchange
    SAFE_Z = TABLE_TOP + 0.13

    def _plan(self, obs: Observation, es: F64) -> None:
        left, right = self._arms
        block = es[0:3]
        theta = _wrap(_yaw_of(es[3:7]), math.pi)
        axis = np.array([math.cos(theta), math.sin(theta), 0.0])
        off = Handover.GRASP_OFFSET
        left_pt, right_pt = block - off * axis, block + off * axis
        bin_xy = es[7:9]
        in_left = float(np.linalg.norm(left.tcp(obs) - left_pt)) < HOLD_RADIUS
        in_right = float(np.linalg.norm(right.tcp(obs) - right_pt)) < HOLD_RADIUS
        grasp_z = max(block[2], TABLE_TOP + 0.03)
        s = self.stage
        if self.L_LIFT <= s <= self.R_GRASP and not in_left:
            self._go(s := self.L_APPROACH)  # the left arm lost the block before the exchange
        if self.L_RELEASE <= s <= self.R_LOWER and not in_right:
            self._go(s := self.L_APPROACH)
        hx, hy, hz = self.HANDOVER_AT
        right_idle = s < self.R_APPROACH
        left_idle = s > self.L_AWAY

        if right_idle:
            right.gripper = OPEN
            right.move(right.home_pos, 0.0, FAST)
        if left_idle:
            left.gripper = OPEN
            left.move(left.home_pos, 0.0, FAST)

        if s == self.L_APPROACH:
            left.gripper = OPEN
            if left.move((left_pt[0], left_pt[1], grasp_z + 0.08), theta, FAST):
                self._go(self.L_DESCEND)
        elif s == self.L_DESCEND:
            if left.move((left_pt[0], left_pt[1], grasp_z), theta, SLOW) and self._dwell(2):
                self._go(self.L_GRASP)
        elif s == self.L_GRASP:
            left.gripper = CLOSED
            left.move(left.pos, left.yaw, SLOW)
            if self._dwell(10):
                self._go(self.L_LIFT)
        elif s == self.L_LIFT:
            if left.move((left.pos[0], left.pos[1], self.SAFE_Z), left.yaw, SLOW):
                self._go(self.L_PRESENT)
        elif s == self.L_PRESENT:
            if left.move((hx - off, hy, hz), 0.0, FAST) and self._dwell(3):
                self._go(self.R_APPROACH)
        elif s == self.R_APPROACH:
            left.move(left.pos, left.yaw, SLOW)
            if right.move((right_pt[0], right_pt[1], right_pt[2] + 0.06), theta, FAST):
                self._go(self.R_DESCEND)
        elif s == self.R_DESCEND:
            left.move(left.pos, left.yaw, SLOW)
            if right.move(right_pt, theta, SLOW) and self._dwell(2):
                self._go(self.R_GRASP)
        elif s == self.R_GRASP:
            right.gripper = CLOSED
            left.move(left.pos, left.yaw, SLOW)
            right.move(right.pos, right.yaw, SLOW)
            if self._dwell(10):
                self._go(self.L_RELEASE)
        elif s == self.L_RELEASE:
            left.gripper = OPEN
            left.move(left.pos, left.yaw, SLOW)
            right.move(right.pos, right.yaw, SLOW)
            if self._dwell(8):
                self._go(self.L_AWAY)
        elif s == self.L_AWAY:
            right.move(right.pos, right.yaw, SLOW)
            # Straight up first: the open pads still straddle the block.
            if left.move((hx - off, hy, hz + 0.07), left.yaw, SLOW):
                self._go(self.R_CARRY)
        elif s == self.R_CARRY:
            # Put the block's centre, not the TCP, over the bin.
            tcp_xy = right.pos[:2] + (bin_xy - block[:2])
            if right.move((tcp_xy[0], tcp_xy[1], self.SAFE_Z), right.yaw, FAST) and self._dwell(2):
                self._go(self.R_LOWER)
        elif s == self.R_LOWER:
            if right.move((right.pos[0], right.pos[1], TABLE_TOP + 0.075), right.yaw, SLOW):
                self._go(self.R_RELEASE)
        elif s == self.R_RELEASE:
            right.gripper = OPEN
            right.move(right.pos, right.yaw, SLOW)
            if self._dwell(8):
                self._go(self.R_RETREAT)
        else:
            right.move((right.pos[0], right.pos[1], self.SAFE_Z), right.yaw, SLOW)
            in_bin = bool(np.all(np.abs(block[:2] - bin_xy) < Handover.BIN_INNER / 2))
            if not in_bin and block[2] < TABLE_TOP + 0.03:
                self._go(self.L_APPROACH)


_EXPERTS: dict[str, type[Expert]] = {
    "pick_place": PickPlaceExpert,
    "drawer": DrawerExpert,
    "handover": HandoverExpert,
}


def make_expert(task: str, env: TaskEnv) -> Expert:
    """The scripted expert for ``task``, planning with ``env``'s model."""
    if task not in _EXPERTS:
        raise ValueError(f"no expert for task {task!r}; have {sorted(_EXPERTS)}")
    if env.spec.task != task:
        raise ValueError(f"env runs {env.spec.task!r}, not {task!r}")
    return _EXPERTS[task](env)
