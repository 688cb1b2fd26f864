"""Recording an expert (or any controller) in a task env as a typed ``Episode``."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from rewind.data.episode import Episode
from rewind.observation import Observation
from rewind.sim.env import TaskEnv
from rewind.sim.experts import make_expert


@dataclass(frozen=True, slots=True)
class Rollout:
    """One recorded episode plus how it came about.

    perturbed_at_step: control step at which the env's perturbation fired, or None.
    """

    episode: Episode
    seed: int
    perturbation: str | None
    perturbed_at_step: int | None


def record_episode(
    env: TaskEnv,
    seed: int,
    *,
    index: int = 0,
    controller: Callable[[Observation], npt.NDArray[np.float32]] | None = None,
) -> Rollout:
    """Run one episode from ``env.reset(seed)`` until it terminates or times out.

    controller: obs -> (D,) action; defaults to the task's scripted expert.
    Frame t holds the observation at step t and the action taken from it (LeRobot convention).
    """
    obs = env.reset(seed)
    if controller is None:
        expert = make_expert(env.spec.task, env)
        expert.reset(obs)
        controller = expert.act
    states: list[npt.NDArray[np.float32]] = []
    env_states: list[npt.NDArray[np.float32]] = []
    actions: list[npt.NDArray[np.float32]] = []
    phases: list[int] = []
    images: dict[str, list[npt.NDArray[np.uint8]]] = {c.name: [] for c in env.spec.cameras}
    phase = env.phase
    success = False
    perturbed: int | None = None
    for _ in range(env.spec.max_steps):
        action = np.asarray(controller(obs), dtype=np.float32)
        states.append(obs.state)
        if obs.environment_state is not None:  # always set by TaskEnv
            env_states.append(obs.environment_state)
        actions.append(action)
        phases.append(phase)
        for name, frame in obs.images.items():
            images[name].append(frame)
        obs, _, terminated, truncated, info = env.step(action)
        phase, success, perturbed = info.phase, info.success, info.perturbed_at_step
        if terminated or truncated:
            break
    episode = Episode(
        index=index,
        task=env.spec.description,
        fps=float(env.spec.control_hz),
        states=np.stack(states),
        actions=np.stack(actions),
        environment_states=np.stack(env_states),
        images=MappingProxyType({k: np.stack(v) for k, v in images.items()}),
        phases=np.asarray(phases, dtype=np.int64),
        success=success,
    )
    return Rollout(
        episode=episode,
        seed=seed,
        perturbation=None if env.perturbation is None else env.perturbation.name,
        perturbed_at_step=perturbed,
    )
