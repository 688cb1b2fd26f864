"""Automated adversarial disturbances: each undoes a subtask the robot has just achieved.

A perturbation arms when the task reaches a given phase, waits a seeded number of control steps,
then fires once. Its random draws (delay, where an object lands) are made at reset from the
episode seed, so a seed reproduces the same disturbance.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from rewind.sim.piper import GRIPPER_MAX_OPENING
from rewind.sim.scene import TABLE_TOP
from rewind.sim.tasks import Drawer, Handover, PickPlace, Task


@dataclass(frozen=True, slots=True)
class PerturbationState:
    """Everything a perturbation carries between steps (part of an env snapshot).

    delay: control steps between arming and firing.
    target: (x, y, yaw) where a teleported object lands, world frame.
    armed_at / fired_at: control step indices, or None.
    """

    delay: int
    target: tuple[float, float, float]
    armed_at: int | None
    fired_at: int | None

    def __post_init__(self) -> None:
        if self.delay < 0:
            raise ValueError(f"delay must be >= 0, got {self.delay}")


class Perturbation(abc.ABC):
    """One disturbance for one task; ``after_step`` returns True on the step it fires."""

    name: str
    task: str
    max_delay: int = 10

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
        """Adjust ``data.ctrl`` for the coming control step (default: nothing)."""
        return None

    def after_step(self, task: Task, data: mujoco.MjData, step: int, phase: int) -> bool:
        s = self._state
        if s.fired_at is not None:
            return False
        if s.armed_at is None:
            if not self._armed(task, data, phase):
                return False
            s = PerturbationState(s.delay, s.target, step, None)
        if step - (s.armed_at or 0) < s.delay:
            self._state = s
            return False
        self._fire(task, data)
        self._state = PerturbationState(s.delay, s.target, s.armed_at, step)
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


PERTURBATIONS: dict[str, type[Perturbation]] = {p.name: p for p in (KnockCube, CubeOutOfDrawer, DropBlock)}


def perturbations_for(task: str) -> tuple[str, ...]:
    """Names of the perturbations defined for a task."""
    return tuple(name for name, p in PERTURBATIONS.items() if p.task == task)
