"""The task environment: reset(seed) -> Observation, step(action) -> (Observation, reward, ...)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

import mujoco
import numpy as np
import numpy.typing as npt

from rewind.observation import CameraSpec, Observation
from rewind.sim.ik import ArmIK, top_down_rotation
from rewind.sim.perturbations import PERTURBATIONS, Perturbation, PerturbationState, perturbations_for
from rewind.sim.piper import GRIPPER_MAX_OPENING, JOINT_LOWER, JOINT_UPPER
from rewind.sim.scene import TIMESTEP, build_scene_xml
from rewind.sim.tasks import TASK_TYPES, Task

CONTROL_HZ = 30
# 15 x 2 ms = 30 ms of physics per nominal 33.3 ms control period (the integrator's fixed budget: a
# whole number of physics steps, and cheap). Sim time therefore runs at 0.9x the frame clock;
# dataset timestamps follow the frame clock (frame_index / fps), as LeRobot's do.
SUBSTEPS = 15
TASKS: tuple[str, ...] = tuple(TASK_TYPES)

FloatArray = npt.NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class TaskSpec:
    """What a policy needs to know about a task's observations and actions.

    state_names: (S,) names of ``observation.state`` (per arm: 7 positions, 7 velocities, 7 efforts).
    action_names: (D,) names of the action (per arm: 6 joint targets [rad], gripper opening [m]).
    action_low / action_high: (D,) float32 joint limits and gripper stroke.
    position_indices: (D,) indices into ``observation.state`` holding the measured counterpart of
        each action entry.
    """

    task: str
    description: str
    robot_type: str
    num_arms: int
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    env_state_names: tuple[str, ...]
    cameras: tuple[CameraSpec, ...]
    phase_names: tuple[str, ...]
    control_hz: int
    max_steps: int
    action_low: FloatArray = field(compare=False)
    action_high: FloatArray = field(compare=False)
    position_indices: tuple[int, ...]

    def __post_init__(self) -> None:
        d = len(self.action_names)
        if self.action_low.shape != (d,) or self.action_high.shape != (d,):
            raise ValueError("action bounds must be (D,)")
        if np.any(self.action_low > self.action_high):
            raise ValueError("action_low must not exceed action_high")
        if len(self.position_indices) != d or max(self.position_indices) >= len(self.state_names):
            raise ValueError("position_indices must map each action entry into the state")
        if len(self.state_names) != 21 * self.num_arms or d != 7 * self.num_arms:
            raise ValueError("state is 21 and action 7 values per arm")

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def env_state_dim(self) -> int:
        return len(self.env_state_names)


@dataclass(frozen=True, slots=True)
class StepInfo:
    """Per-step facts beyond the observation.

    phase: index into ``TaskSpec.phase_names`` of the subtask under way.
    perturbed_at_step: control step at which the perturbation fired this episode, or None.
    """

    phase: int
    phase_name: str
    success: bool
    perturbation: str | None
    perturbed_at_step: int | None
    step_index: int

    def __post_init__(self) -> None:
        if self.phase < 0 or self.step_index < 0:
            raise ValueError(f"phase and step_index must be >= 0, got {self.phase}, {self.step_index}")
        if self.perturbed_at_step is not None and self.perturbation is None:
            raise ValueError("perturbed_at_step set without a perturbation")


@dataclass(frozen=True, slots=True)
class SimSnapshot:
    """The full simulator and episode state; ``restore`` of it reproduces the future exactly.

    physics: (N,) float64 ``mj_getState(mjSTATE_INTEGRATION)`` (qpos, qvel, act, ctrl, mocap, warmstart...).
    """

    task: str
    physics: npt.NDArray[np.float64] = field(compare=False)
    step_index: int
    phase: int
    perturbation: PerturbationState | None


_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _arm_prefixes(num_arms: int) -> tuple[str, ...]:
    return ("",) if num_arms == 1 else ("left_", "right_")


class TaskEnv:
    """One task's MuJoCo simulation with Piper arms under 30 Hz joint-position control."""

    def __init__(
        self,
        task: Task,
        *,
        cameras: bool,
        image_size: tuple[int, int],
        perturbation: Perturbation | None,
    ) -> None:
        self._task = task
        self._xml = build_scene_xml(
            model_name=task.name,
            arms=task.arms,
            objects_xml=task.objects_xml(),
            scene_camera=task.scene_camera,
            image_size=image_size,
        )
        self.model = mujoco.MjModel.from_xml_string(self._xml)
        self.data = mujoco.MjData(self.model)
        task.bind(self.model)
        self._perturbation = perturbation
        self._arms = task.arm_handles
        self._spec = self._make_spec(cameras, image_size)
        self._renderer: mujoco.Renderer | None = None
        if cameras:
            self._renderer = mujoco.Renderer(self.model, image_size[0], image_size[1])
            self._scene_option = mujoco.MjvOption()
        self._env_state = np.zeros(len(task.env_state_names), dtype=np.float32)
        self._home = self._home_joints()
        self._step = 0
        self._phase = 0
        self._needs_reset = True
        nstate = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._state_buf = np.zeros(nstate, dtype=np.float64)

    # -- spec ------------------------------------------------------------------------------

    def _make_spec(self, cameras: bool, image_size: tuple[int, int]) -> TaskSpec:
        n = len(self._task.arms)
        prefixes = _arm_prefixes(n)
        pos_names = [f"joint{i}" for i in range(1, 7)] + ["gripper"]
        state_names: list[str] = []
        action_names: list[str] = []
        position_indices: list[int] = []
        for a, p in enumerate(prefixes):
            state_names += [f"{p}{x}.pos" for x in pos_names]
            state_names += [f"{p}{x}.vel" for x in pos_names]
            state_names += [f"{p}{x}.effort" for x in pos_names]
            action_names += [f"{p}{x}.pos" for x in pos_names]
            position_indices += [21 * a + i for i in range(7)]
        low = np.array([*JOINT_LOWER, 0.0] * n, dtype=np.float32)
        high = np.array([*JOINT_UPPER, GRIPPER_MAX_OPENING] * n, dtype=np.float32)
        # The spec is shared by everyone holding the env: its arrays must not be writable.
        low.setflags(write=False)
        high.setflags(write=False)
        cams: tuple[CameraSpec, ...] = ()
        if cameras:
            names = ["scene", *(a.names.wrist_camera for a in self._task.arms)]
            cams = tuple(CameraSpec(c, image_size[0], image_size[1]) for c in names)
        return TaskSpec(
            task=self._task.name,
            description=self._task.description,
            robot_type="piper" if n == 1 else "bimanual_piper",
            num_arms=n,
            state_names=tuple(state_names),
            action_names=tuple(action_names),
            env_state_names=self._task.env_state_names,
            cameras=cams,
            phase_names=self._task.phase_names,
            control_hz=CONTROL_HZ,
            max_steps=self._task.max_steps,
            action_low=low,
            action_high=high,
            position_indices=tuple(position_indices),
        )

    @property
    def spec(self) -> TaskSpec:
        return self._spec

    @property
    def task(self) -> Task:
        """The task object (privileged access for experts, perturbations and tests)."""
        return self._task

    @property
    def perturbation(self) -> Perturbation | None:
        return self._perturbation

    @property
    def step_index(self) -> int:
        return self._step

    @property
    def phase(self) -> int:
        return self._phase

    def _home_joints(self) -> npt.NDArray[np.float64]:
        """(n_arms, 6) joint angles putting each TCP at the task's home point, pointing down."""
        homes = []
        for arm, mount, tcp in zip(self._arms, self._task.arms, self._task.home_tcp, strict=True):
            ik = ArmIK(self.model, arm.names.joints, arm.names.tcp_site)
            q0 = np.array([0.0, 1.2, -1.2, 0.0, 0.8, 0.0])
            homes.append(ik.solve(q0, np.array(tcp), top_down_rotation(mount.base_yaw), iterations=200))
        return np.array(homes)

    # -- episode ---------------------------------------------------------------------------

    def reset(self, seed: int) -> Observation:
        """Start an episode; the same seed gives the same initial state and the same disturbance."""
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for arm, q in zip(self._arms, self._home, strict=True):
            d.qpos[arm.qadr] = q
            d.qpos[arm.finger_qadr] = GRIPPER_MAX_OPENING / 2
            d.ctrl[arm.actuators[:6]] = q
            d.ctrl[arm.actuators[6]] = GRIPPER_MAX_OPENING
        # Separate streams so enabling a perturbation does not change the initial object poses.
        self._task.randomize(d, np.random.default_rng([int(seed), 0]))
        if self._perturbation is not None:
            self._perturbation.reset(self._task, np.random.default_rng([int(seed), 1]))
        mujoco.mj_forward(m, d)
        self._step = 0
        self._phase = self._task.phase(d, 0)
        self._needs_reset = False
        return self._observe()

    def step(self, action: npt.ArrayLike) -> tuple[Observation, float, bool, bool, StepInfo]:
        """Apply (D,) joint-position targets for one 1/30 s control step.

        Returns (observation, reward, terminated, truncated, info); reward is 1.0 on success.
        """
        if self._needs_reset:
            raise RuntimeError("call reset(seed) before step(), and again after an episode ends")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self._spec.action_dim,):
            raise ValueError(f"action must be ({self._spec.action_dim},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf")
        d = self.data
        a = np.clip(a, self._spec.action_low, self._spec.action_high)
        for i, arm in enumerate(self._arms):
            d.ctrl[arm.actuators] = a[7 * i : 7 * i + 7]
        if self._perturbation is not None:
            self._perturbation.before_physics(self._task, d, self._step)
        mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
        self._step += 1
        self._phase = self._task.phase(d, self._phase)
        if self._perturbation is not None and self._perturbation.after_step(
            self._task, d, self._step, self._phase
        ):
            mujoco.mj_forward(self.model, d)
            self._phase = self._task.phase(d, self._phase)
        success = self._task.success(d)
        terminated = success
        truncated = not terminated and self._step >= self._spec.max_steps
        if terminated or truncated:
            self._needs_reset = True
        info = StepInfo(
            phase=self._phase,
            phase_name=self._spec.phase_names[self._phase],
            success=success,
            perturbation=None if self._perturbation is None else self._perturbation.name,
            perturbed_at_step=None if self._perturbation is None else self._perturbation.fired_at,
            step_index=self._step,
        )
        return self._observe(), 1.0 if success else 0.0, terminated, truncated, info

    def _observe(self) -> Observation:
        d = self.data
        parts = []
        for arm in self._arms:
            parts.append(
                np.concatenate(
                    [
                        d.qpos[arm.qadr],
                        d.ten_length[arm.tendon : arm.tendon + 1],
                        d.qvel[arm.dadr],
                        d.ten_velocity[arm.tendon : arm.tendon + 1],
                        # Joint efforts as a motor would measure them: servo torque plus the
                        # gravity-compensation torque the motor supplies (actuatorgravcomp).
                        d.qfrc_actuator[arm.dadr],
                        d.actuator_force[arm.actuators[6] : arm.actuators[6] + 1],
                    ]
                )
            )
        state = np.concatenate(parts).astype(np.float32)
        self._task.environment_state(d, self._env_state)
        images = {}
        if self._renderer is not None:
            for cam in self._spec.cameras:
                self._renderer.update_scene(d, camera=cam.name, scene_option=self._scene_option)
                images[cam.name] = self._renderer.render()
        return Observation(
            state=state,
            environment_state=self._env_state.copy(),
            images=MappingProxyType(images),
            timestamp_ns=round(d.time * 1e9),
            step_index=self._step,
        )

    # -- state -----------------------------------------------------------------------------

    def snapshot(self) -> SimSnapshot:
        """The full state; ``restore`` of it makes the next steps identical to these."""
        mujoco.mj_getState(self.model, self.data, self._state_buf, _STATE_SPEC)
        return SimSnapshot(
            task=self._task.name,
            physics=self._state_buf.copy(),
            step_index=self._step,
            phase=self._phase,
            perturbation=None if self._perturbation is None else self._perturbation.state,
        )

    def restore(self, snapshot: SimSnapshot) -> Observation:
        """Return to a snapshot of this env's task and give the observation there."""
        if snapshot.task != self._task.name or snapshot.physics.shape != self._state_buf.shape:
            raise ValueError(f"snapshot of {snapshot.task!r} does not fit a {self._task.name!r} env")
        if (snapshot.perturbation is None) != (self._perturbation is None):
            raise ValueError("snapshot and env disagree on whether a perturbation is active")
        mujoco.mj_setState(self.model, self.data, snapshot.physics, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        if self._perturbation is not None and snapshot.perturbation is not None:
            self._perturbation.restore(snapshot.perturbation)
        self._step = snapshot.step_index
        self._phase = snapshot.phase
        self._needs_reset = False
        return self._observe()

    def render(self, camera: str = "scene", size: tuple[int, int] = (480, 640)) -> npt.NDArray[np.uint8]:
        """(H, W, 3) uint8 frame from any camera at any size (for pictures, not the control loop)."""
        names = {mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)}
        if camera not in names:
            raise ValueError(f"no camera {camera!r}; have {sorted(n for n in names if n)}")
        with mujoco.Renderer(self.model, size[0], size[1]) as r:
            r.update_scene(self.data, camera=camera)
            return r.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> TaskEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def task_for_description(description: str) -> str:
    """The task name whose language instruction (the dataset's task string) is ``description``."""
    for name, t in TASK_TYPES.items():
        if t.description == description:
            return name
    raise ValueError(f"no simulated task is described as {description!r}")


def make_env(
    task: str,
    *,
    cameras: bool = False,
    image_size: tuple[int, int] = (96, 128),
    perturbation: str | None = None,
) -> TaskEnv:
    """Build a task env.

    image_size: (height, width) of every camera frame.
    perturbation: a name from ``perturbations_for(task)``, or None for an undisturbed episode.
    """
    if task not in TASK_TYPES:
        raise ValueError(f"unknown task {task!r}; choose from {TASKS}")
    h, w = image_size
    if h <= 0 or w <= 0 or h > 2048 or w > 2048:
        raise ValueError(f"image_size must be positive (height, width) up to 2048, got {image_size}")
    pert: Perturbation | None = None
    if perturbation is not None:
        allowed = perturbations_for(task)
        if perturbation not in allowed:
            raise ValueError(f"perturbation {perturbation!r} is not defined for {task!r}; have {allowed}")
        pert = PERTURBATIONS[perturbation]()
    return TaskEnv(TASK_TYPES[task](), cameras=cameras, image_size=(int(h), int(w)), perturbation=pert)


__all__ = [
    "CONTROL_HZ",
    "SUBSTEPS",
    "TASKS",
    "TIMESTEP",
    "CameraSpec",
    "SimSnapshot",
    "StepInfo",
    "TaskEnv",
    "TaskSpec",
    "make_env",
    "task_for_description",
]
