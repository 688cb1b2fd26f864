"""Automated adversarial disturbances: each undoes a subtask the robot has just achieved.

A perturbation arms when the task reaches a given phase, waits a seeded number of control steps,
then fires once. Its random draws (delay, where an object lands) are made at reset from the
episode seed, so a seed reproduces the same disturbance.

There are two suites (``SUITES``):

- ``"hard"``: the original disturbances (knock the cube out of the gripper anywhere onto the
  table, pull the cube out of the drawer, force the left gripper open mid-carry). Each task's hard
  perturbation comes first in ``PERTURBATIONS``, so ``perturbations_for(task)[0]`` is the default.
- ``"paper"``: the paper's evaluation protocol, in which a human operator steps in and undoes what
  the robot is doing until one sub-task has clearly failed: the cube taken out of the gripper and
  put back where it started, the cube nudged away just before it is grasped, the drawer pulled
  open again while it is being closed, the bar taken from the receiving arm and put back on the
  table. ``suite_perturbation`` picks one of a suite's perturbations per episode seed.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from rewind.sim.piper import GRIPPER_MAX_OPENING
from rewind.sim.scene import TABLE_TOP
from rewind.sim.tasks import Drawer, Handover, ObjectBody, PickPlace, Region, Task, any_pad_touching

PAD_HALF_LENGTH = 0.025  # m, finger pads reach this far below the TCP (rewind.sim.piper)


@dataclass(frozen=True, slots=True)
class PerturbationState:
    """Everything a perturbation carries between steps (part of an env snapshot).

    delay: control steps between arming and firing.
    target: three seeded numbers; for the hard suite (x, y, yaw) where a teleported object lands,
        world frame; each paper-suite class documents its own meaning.
    armed_at / fired_at: control step indices, or None.
    origin: (x, y, yaw) of the manipulated object when the episode started (recorded before the
        first control step), for perturbations that put it back near its start; else None.
    """

    delay: int
    target: tuple[float, float, float]
    armed_at: int | None
    fired_at: int | None
    origin: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.delay < 0:
            raise ValueError(f"delay must be >= 0, got {self.delay}")


class Perturbation(abc.ABC):
    """One disturbance for one task; ``after_step`` returns True on the step it fires."""

    name: str
    task: str
    max_delay: int = 10
    records_origin: bool = False  # keep the manipulated object's start pose in ``state.origin``

    def __init__(self) -> None:
        self._state = PerturbationState(0, (0.0, 0.0, 0.0), None, None)

    @property
    def state(self) -> PerturbationState:
        return self._state

    def restore(self, state: PerturbationState) -> None:
        self._state = state

    @property
    def fired_at(self) -> int | None:
        return self._state.fired_at

    def reset(self, task: Task, rng: np.random.Generator) -> None:
        delay = int(rng.integers(0, self.max_delay + 1))
        self._state = PerturbationState(delay, self._draw_target(task, rng), None, None)

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def before_physics(self, task: Task, data: mujoco.MjData, step: int) -> None:
        """Adjust ``data.ctrl`` for the coming control step (default: nothing).

        Perturbations with ``records_origin`` note the object's pose here on the episode's first
        step (the data still holds the pose of the reset).
        """
        if self.records_origin and self._state.origin is None:
            self._state = replace(self._state, origin=_pose(self._object(task), data))

    def after_step(self, task: Task, data: mujoco.MjData, step: int, phase: int) -> bool:
        s = self._state
        if s.fired_at is not None:
            return False
        if self.records_origin and s.origin is None:
            s = replace(s, origin=_pose(self._object(task), data))
        if s.armed_at is None:
            if not self._armed(task, data, phase):
                self._state = s
                return False
            s = replace(s, armed_at=step)
        self._state = s
        if step - (s.armed_at or 0) < s.delay or not self._ready(task, data):
            return False
        self._fire(task, data)
        self._state = replace(self._state, fired_at=step)
        return True

    def _object(self, task: Task) -> ObjectBody:
        """The object whose start pose ``records_origin`` keeps."""
        raise NotImplementedError(f"{type(self).__name__} records no origin")

    def _ready(self, task: Task, data: mujoco.MjData) -> bool:
        """Once armed and the delay is over: whether it can fire now (default: yes)."""
        return True

    @abc.abstractmethod
    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool: ...

    @abc.abstractmethod
    def _fire(self, task: Task, data: mujoco.MjData) -> None: ...


class KnockCube(Perturbation):
    """pick_place: once the cube is lifted 4 cm, knock it out of the gripper onto the table."""

    name = "knock_cube"
    task = "pick_place"
    max_delay = 15

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        assert isinstance(task, PickPlace)
        x, y = task.CUBE_REGION.sample(rng)
        return (x, y, float(rng.uniform(-math.pi / 4, math.pi / 4)))

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, PickPlace)
        return phase == 1 and task.lifted(data, 0.04)

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, PickPlace)
        x, y, yaw = self._state.target
        task.cube.place(data, (x, y, TABLE_TOP + task.CUBE_HALF), yaw)


class CubeOutOfDrawer(Perturbation):
    """drawer: once the cube rests in the open drawer, pull it out and drop it back on the table."""

    name = "cube_out"
    task = "drawer"

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        assert isinstance(task, Drawer)
        x, y = task.CUBE_REGION.sample(rng)
        return (x, y, float(rng.uniform(-math.pi / 4, math.pi / 4)))

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        return phase == 2

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, Drawer)
        x, y, yaw = self._state.target
        task.cube.place(data, (x, y, TABLE_TOP + task.CUBE_HALF), yaw)


class DropBlock(Perturbation):
    """handover: while the left arm carries the block, force its gripper open so the block falls."""

    name = "drop_block"
    task = "handover"
    HOLD_OPEN_STEPS = 15

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, Handover)
        return phase == 1 and task.lifted(data, 0.05)

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        pass  # the effect is the forced-open gripper in before_physics

    def before_physics(self, task: Task, data: mujoco.MjData, step: int) -> None:
        fired = self._state.fired_at
        if fired is not None and step - fired < self.HOLD_OPEN_STEPS:
            left = task.arm_handles[0]
            data.ctrl[left.actuators[6]] = GRIPPER_MAX_OPENING


# ---------------------------------------------------------------------------------------------
# The paper-protocol suite: an operator undoes the sub-task under way until it visibly fails.


def _yaw(quat: np.ndarray) -> float:
    w, x, y, z = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _pose(obj: ObjectBody, data: mujoco.MjData) -> tuple[float, float, float]:
    p = obj.pos(data)
    return (float(p[0]), float(p[1]), _yaw(obj.quat(data)))


def _xy_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def _draw_offset(rng: np.random.Generator, low: float, high: float) -> tuple[float, float]:
    """A horizontal displacement of seeded length in [low, high] and seeded direction."""
    r = float(rng.uniform(low, high))
    a = float(rng.uniform(-math.pi, math.pi))
    return r * math.cos(a), r * math.sin(a)


def _expand(region: Region, margin: float) -> Region:
    return Region((region.x[0] - margin, region.x[1] + margin), (region.y[0] - margin, region.y[1] + margin))


def _inside(region: Region, x: float, y: float) -> bool:
    return region.x[0] <= x <= region.x[1] and region.y[0] <= y <= region.y[1]


def _displaced(
    x: float, y: float, dx: float, dy: float, allowed: Region, forbidden: Region | None = None
) -> tuple[float, float]:
    """(x, y) moved by (dx, dy), mirrored along an axis where that would leave ``allowed`` or enter
    ``forbidden`` (so the distance moved stays |(dx, dy)|); clipped into ``allowed`` as a last resort.
    """
    for sx, sy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        nx, ny = x + sx * dx, y + sy * dy
        if _inside(allowed, nx, ny) and (forbidden is None or not _inside(forbidden, nx, ny)):
            return nx, ny
    return float(np.clip(x + dx, *allowed.x)), float(np.clip(y + dy, *allowed.y))


def _pads_clear_above(task: Task, data: mujoco.MjData, z: float) -> bool:
    """The finger pads of every arm end above height z (world frame)."""
    return all(float(arm.tcp_pos(data)[2]) - PAD_HALF_LENGTH > z for arm in task.arm_handles)


class ResetCube(Perturbation):
    """pick_place, paper suite: undoes the pick. Once the cube is grasped and lifted 4 cm, the
    operator takes it out of the gripper and puts it back, at rest, near where it started.

    target: (dx, dy, yaw): a seeded 0-2 cm offset from the start xy and a yaw in [-pi/4, pi/4].
    The hand-back waits until the finger pads are clear of the landing spot.
    """

    name = "reset_cube"
    task = "pick_place"
    records_origin = True

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        dx, dy = _draw_offset(rng, 0.0, 0.02)
        return (dx, dy, float(rng.uniform(-math.pi / 4, math.pi / 4)))

    def _object(self, task: Task) -> ObjectBody:
        assert isinstance(task, PickPlace)
        return task.cube

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, PickPlace)
        return phase == 1 and task.lifted(data, 0.04)

    def _ready(self, task: Task, data: mujoco.MjData) -> bool:
        assert isinstance(task, PickPlace)
        return _pads_clear_above(task, data, TABLE_TOP + 2 * task.CUBE_HALF + 0.005)

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, PickPlace)
        origin = self._state.origin
        assert origin is not None  # recorded before the first step
        dx, dy, yaw = self._state.target
        task.cube.place(data, (origin[0] + dx, origin[1] + dy, TABLE_TOP + task.CUBE_HALF), yaw)


class _Nudge(Perturbation):
    """A cube slid a seeded 4-7 cm across the table while the gripper closes in on it."""

    max_delay = 5
    ARM_RADIUS = 0.06
    MARGIN = 0.03

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        dx, dy = _draw_offset(rng, 0.04, 0.07)
        return (dx, dy, float(rng.uniform(-0.4, 0.4)))


class NudgeCube(_Nudge):
    """pick_place, paper suite: spoils the approach. While the gripper closes in on the cube
    (within 6 cm in xy and 8 cm above it, nothing grasped yet), the operator slides the cube
    4-7 cm across the table, so the grasp under way misses and the pick has to start over.

    target: (dx, dy, dyaw): the seeded displacement (mirrored where it would leave the reachable
    table area, the cube region expanded by 3 cm) and a yaw change of up to 0.4 rad.
    """

    name = "nudge_cube"
    task = "pick_place"
    ARM_HEIGHT = 0.08  # TCP at most this far above the cube centre: the descent to the grasp

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, PickPlace)
        arm = task.arm_handles[0]
        return (
            phase == 0
            and not any_pad_touching(data, arm, task.cube)
            and not task.lifted(data)
            and _xy_distance(arm.tcp_pos(data), task.cube.pos(data)) < self.ARM_RADIUS
            and arm.tcp_pos(data)[2] - task.cube.pos(data)[2] < self.ARM_HEIGHT
        )

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, PickPlace)
        x, y, yaw = _pose(task.cube, data)
        dx, dy, dyaw = self._state.target
        nx, ny = _displaced(x, y, dx, dy, _expand(task.CUBE_REGION, self.MARGIN))
        task.cube.place(data, (nx, ny, float(task.cube.pos(data)[2])), yaw + dyaw)


class ReopenDrawer(Perturbation):
    """drawer, paper suite: undoes the closing. With the cube released in the drawer and the drawer
    pushed below 5 cm of opening, the operator pulls it back open to a seeded 10-13 cm; the cube
    rides along in the tray, so the task is back to "close" (success needs the drawer shut).

    target: (opening, 0, 0). The robot's gripper is on the handle when this fires, so the pull
    leaves its pads inside the tray, in front of or against the cube.
    """

    name = "reopen_drawer"
    task = "drawer"
    max_delay = 5
    ARM_BELOW = 0.05

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        return (float(rng.uniform(0.10, 0.13)), 0.0, 0.0)

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, Drawer)
        return phase == 2 and task.opening(data) < self.ARM_BELOW

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, Drawer)
        delta = self._state.target[0] - task.opening(data)
        task.set_opening(data, self._state.target[0])
        # The drawer slides along -x: the cube keeps its place in the tray.
        cube = task.cube
        data.qpos[cube.qadr] -= delta
        data.qvel[cube.dadr : cube.dadr + 6] = 0.0


class NudgeDrawerCube(_Nudge):
    """drawer, paper suite: spoils the approach to the cube. With the drawer open and the gripper
    closing in on the cube on the table (within 6 cm in xy, not grasped), the operator slides the
    cube 4-7 cm across the table, so the grasp misses and the placing has to start over.

    target: (dx, dy, dyaw) as in ``nudge_cube``; the cube stays in the cube region expanded by
    3 cm and out of the cabinet's footprint (drawer pulled out included).
    """

    name = "nudge_drawer_cube"
    task = "drawer"
    CABINET_DEPTH = 0.19  # m of housing behind the cabinet origin (Drawer.objects_xml)
    CABINET_HALF_WIDTH = 0.11
    DRAWER_FRONT = 0.012  # m the tray front sticks out toward the robot past the opening

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        assert isinstance(task, Drawer)
        arm = task.arm_handles[0]
        on_table = float(task.cube.pos(data)[2]) < TABLE_TOP + task.CUBE_HALF + 0.01
        return (
            phase == 1
            and on_table
            and not any_pad_touching(data, arm, task.cube)
            and _xy_distance(arm.tcp_pos(data), task.cube.pos(data)) < self.ARM_RADIUS
        )

    def footprint(self, task: Drawer, data: mujoco.MjData) -> Region:
        """Where the cube's centre must not land: the cabinet and open drawer, grown by the cube."""
        cx, cy = (float(v) for v in task.cabinet_xy(data))
        m = task.CUBE_HALF * math.sqrt(2) + 0.01
        front = cx - task.opening(data) - self.DRAWER_FRONT
        return Region(
            (front - m, cx + self.CABINET_DEPTH + m),
            (cy - self.CABINET_HALF_WIDTH - m, cy + self.CABINET_HALF_WIDTH + m),
        )

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, Drawer)
        x, y, yaw = _pose(task.cube, data)
        dx, dy, dyaw = self._state.target
        allowed = _expand(task.CUBE_REGION, self.MARGIN)
        nx, ny = _displaced(x, y, dx, dy, allowed, self.footprint(task, data))
        task.cube.place(data, (nx, ny, float(task.cube.pos(data)[2])), yaw + dyaw)


class BarBack(Perturbation):
    """handover, paper suite: undoes the hand-over. Once the right (receiving) arm has grasped and
    lifted the bar, the operator takes it out of the grippers and puts it back, at rest, near where
    it started, so the left arm has to pick it up again.

    target: (dx, dy, yaw): a seeded 0-2 cm offset from the start xy and a yaw within
    ``Handover.BLOCK_YAW``. The put-back waits until the finger pads are clear of the table spot.
    """

    name = "bar_back"
    task = "handover"
    records_origin = True

    def _draw_target(self, task: Task, rng: np.random.Generator) -> tuple[float, float, float]:
        assert isinstance(task, Handover)
        dx, dy = _draw_offset(rng, 0.0, 0.02)
        return (dx, dy, float(rng.uniform(-task.BLOCK_YAW, task.BLOCK_YAW)))

    def _object(self, task: Task) -> ObjectBody:
        assert isinstance(task, Handover)
        return task.block

    def _armed(self, task: Task, data: mujoco.MjData, phase: int) -> bool:
        return phase == 2

    def _ready(self, task: Task, data: mujoco.MjData) -> bool:
        assert isinstance(task, Handover)
        return _pads_clear_above(task, data, TABLE_TOP + 2 * task.BLOCK_HALF[2] + 0.005)

    def _fire(self, task: Task, data: mujoco.MjData) -> None:
        assert isinstance(task, Handover)
        origin = self._state.origin
        assert origin is not None  # recorded before the first step
        dx, dy, yaw = self._state.target
        task.block.place(data, (origin[0] + dx, origin[1] + dy, TABLE_TOP + task.BLOCK_HALF[2]), yaw)


# The hard suite first: ``perturbations_for(task)[0]`` is each task's default.
PERTURBATIONS: dict[str, type[Perturbation]] = {
    p.name: p
    for p in (
        KnockCube,
        CubeOutOfDrawer,
        DropBlock,
        ResetCube,
        NudgeCube,
        ReopenDrawer,
        NudgeDrawerCube,
        BarBack,
    )
}

SUITES: dict[str, dict[str, tuple[str, ...]]] = {
    "hard": {"pick_place": ("knock_cube",), "drawer": ("cube_out",), "handover": ("drop_block",)},
    "paper": {
        "pick_place": ("reset_cube", "nudge_cube"),
        "drawer": ("reopen_drawer", "nudge_drawer_cube"),
        "handover": ("bar_back",),
    },
}


def perturbations_for(task: str) -> tuple[str, ...]:
    """Names of the perturbations defined for a task (both suites; the hard one first)."""
    return tuple(name for name, p in PERTURBATIONS.items() if p.task == task)


def condition_perturbations(
    task: str, condition: str, seeds: Sequence[int], hard: str | None = None
) -> list[str | None]:
    """The perturbation of each seed's episode under an evaluation condition: ``none`` (None),
    ``perturb`` (the hard suite's ``hard``, default the task's first perturbation) or ``paper``
    (`suite_perturbation` of the paper-protocol suite)."""
    if condition == "none":
        return [None] * len(seeds)
    if condition == "perturb":
        return [hard or perturbations_for(task)[0]] * len(seeds)
    if condition == "paper":
        return [suite_perturbation(task, "paper", s) for s in seeds]
    raise ValueError(f"unknown condition {condition!r}: none, perturb or paper")


def suite_perturbation(task: str, suite: str, seed: int) -> str:
    """The perturbation of ``suite`` that an episode of ``task`` with ``seed`` runs under.

    Alternates over the suite's perturbations for the task by seed (``names[seed % len(names)]``).
    """
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; have {tuple(SUITES)}")
    names = SUITES[suite].get(task)
    if not names:
        raise ValueError(f"suite {suite!r} has no perturbation for task {task!r}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return names[int(seed) % len(names)]
