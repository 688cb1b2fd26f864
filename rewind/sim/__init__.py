"""Simulated Piper-like tasks (plain MuJoCo), scripted experts and perturbations.

``make_env(task)`` builds a ``TaskEnv``; ``rewind.sim.experts.make_expert(task, env)`` its scripted
demonstrator. Headless rendering needs an OpenGL backend: ``MUJOCO_GL`` defaults to ``egl`` here
when unset (set ``osmesa`` where no EGL device exists).
"""

import os

# Must happen before mujoco is first imported; never overrides the user's choice.
os.environ.setdefault("MUJOCO_GL", "egl")

from rewind.sim.env import (
    CONTROL_HZ,
    SUBSTEPS,
    TASKS,
    CameraSpec,
    SimSnapshot,
    StepInfo,
    TaskEnv,
    TaskSpec,
    make_env,
    task_for_description,
)
from rewind.sim.perturbations import perturbations_for

__all__ = [
    "CONTROL_HZ",
    "SUBSTEPS",
    "TASKS",
    "CameraSpec",
    "SimSnapshot",
    "StepInfo",
    "TaskEnv",
    "TaskSpec",
    "make_env",
    "perturbations_for",
    "task_for_description",
]
