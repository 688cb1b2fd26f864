"""How the robot's readings become the policy's observation, checked against the policy's inputs.

`observation_layout` is called once, when the session opens, with what the safeguard says the
policy reads (`PolicyInputs`, from the session's ``PolicyInfo``). Every mismatch between
``robot.yaml`` and the policy is found there and reported in one message, so a client that
cannot feed its policy stops before the first tick instead of holding on every tick. The
`ObservationLayout` it returns is the 30 Hz part: one index gather for the state, a crop and a
precomputed bilinear resize per camera.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from clients.robot.config import JOINT_NAMES, CameraConfig, ConfigError, RobotConfig, reading_names
from clients.robot.piper import ARM_ACTION_DIM, ArmFeedback
from rewind.observation import ImageArray

FloatArray = npt.NDArray[np.float32]


class MappingError(ConfigError):
    """robot.yaml cannot produce the observation the policy reads (or take the actions it writes)."""


@dataclass(frozen=True, slots=True)
class PolicyInputs:
    """What the session's policy reads and writes (the client's view of ``PolicyInfo``).

    cameras: (name, height, width) per camera the policy reads.
    position_indices: indices of observation.state that form the position in the action layout.
    """

    policy_id: str
    digest: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    environment_state_size: int
    cameras: tuple[tuple[str, int, int], ...]
    position_indices: tuple[int, ...]
    chunk_size: int
    feature_dim: int
    control_hz: float

    @property
    def action_dim(self) -> int:
        return len(self.action_names)


class FrameTransform:
    """Crop then bilinear resize (half-pixel centres, as OpenCV's INTER_LINEAR) of (H, W, 3) uint8.

    The interpolation tables are built for the first frame size seen and rebuilt only if the
    camera changes size, so a tick does one gather and a weighted sum.
    """

    def __init__(self, config: CameraConfig) -> None:
        self.name = config.name
        self.crop = config.crop
        self.out_size = config.output_size
        self._tables: (
            tuple[tuple[int, int], tuple[npt.NDArray[np.intp], ...], FloatArray, FloatArray] | None
        ) = None

    def __call__(self, frame: ImageArray) -> ImageArray | None:
        """The transformed frame, or None if the frame is too small for the crop."""
        if self.crop is not None:
            top, left, h, w = self.crop
            if frame.shape[0] < top + h or frame.shape[1] < left + w:
                return None
            frame = frame[top : top + h, left : left + w]
        in_size = (frame.shape[0], frame.shape[1])
        if in_size == self.out_size:
            return np.ascontiguousarray(frame)
        if self._tables is None or self._tables[0] != in_size:
            self._tables = (in_size, *_bilinear_tables(in_size, self.out_size))
        _, (y0, y1, x0, x1), wy, wx = self._tables
        f = frame.astype(np.float32)
        top_row = f[y0][:, x0] * (1 - wx) + f[y0][:, x1] * wx
        bottom_row = f[y1][:, x0] * (1 - wx) + f[y1][:, x1] * wx
        out = top_row * (1 - wy) + bottom_row * wy
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _bilinear_tables(
    in_size: tuple[int, int], out_size: tuple[int, int]
) -> tuple[tuple[npt.NDArray[np.intp], ...], FloatArray, FloatArray]:
    def axis(n_in: int, n_out: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray]:
        src = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
        lo = np.floor(src).astype(np.intp)
        hi = np.minimum(lo + 1, n_in - 1)
        return lo, hi, (src - lo).astype(np.float32)

    y0, y1, wy = axis(in_size[0], out_size[0])
    x0, x1, wx = axis(in_size[1], out_size[1])
    return (y0, y1, x0, x1), wy[:, None, None], wx[None, :, None]


@dataclass(frozen=True, slots=True)
class ObservationLayout:
    """The checked mapping. state_index: (S,) indices into the arms' concatenated 21-value
    feedback vectors; cameras: one transform per camera the policy reads; environment_state:
    whether the policy reads the tracker's values (``objects``) as its environment_state."""

    state_index: npt.NDArray[np.intp]
    cameras: dict[str, FrameTransform] = field(default_factory=dict)
    environment_state: bool = False

    def state(self, feedback: Sequence[ArmFeedback]) -> FloatArray:
        full = np.concatenate([fb.state_vector() for fb in feedback])
        return full[self.state_index].astype(np.float32, copy=False)

    def image(self, name: str, frame: ImageArray) -> ImageArray | None:
        transform = self.cameras.get(name)
        return None if transform is None else transform(frame)


def default_layout(n_arms: int) -> ObservationLayout:
    """Every reading of every arm (21 per arm), cameras as they come: the layout without a policy."""
    n = n_arms * 3 * len(JOINT_NAMES)
    return ObservationLayout(np.arange(n, dtype=np.intp))


def _short(names: Sequence[str], n: int = 4) -> str:
    shown = ", ".join(names[:n])
    return f"[{shown}{', ...' if len(names) > n else ''}]"


def observation_layout(config: RobotConfig, policy: PolicyInputs) -> ObservationLayout:
    """Check robot.yaml against the policy; the layout, or `MappingError` naming every mismatch."""
    arms = config.arm_names
    readings = reading_names(arms)
    mapped = config.state_names
    problems: list[str] = []

    if len(policy.state_names) != len(mapped):
        assert config.observation is not None
        problems.append(
            f"the policy reads {len(policy.state_names)} state values {_short(policy.state_names)}, "
            f"robot.yaml maps {len(mapped)} ({config.observation.describe(arms)}); "
            "set observation.state (positions | positions_velocities_efforts, per arm, or the names)"
        )
    elif all(n in readings for n in policy.state_names) and tuple(policy.state_names) != mapped:
        # The policy names its state in the robot's own terms: they must agree, in order.
        first = next(i for i, (a, b) in enumerate(zip(policy.state_names, mapped, strict=True)) if a != b)
        problems.append(
            f"state value {first} is {policy.state_names[first]!r} for the policy but {mapped[first]!r} "
            "in robot.yaml (observation.state)"
        )

    expected_actions = tuple(
        f"{'' if len(arms) == 1 else arm + '_'}{joint}.pos" for arm in arms for joint in JOINT_NAMES
    )
    if policy.action_dim != ARM_ACTION_DIM * len(arms):
        problems.append(
            f"the policy writes {policy.action_dim} action values, {len(arms)} arm(s) take "
            f"{ARM_ACTION_DIM * len(arms)} (6 joints + gripper each)"
        )
    else:
        if all(n.endswith(".pos") and n in readings for n in policy.action_names) and (
            tuple(policy.action_names) != expected_actions
        ):
            problems.append(
                f"the policy's actions are {_short(policy.action_names)}, the arms take {_short(expected_actions)}"
            )
        if len(policy.position_indices) != policy.action_dim:
            problems.append(
                f"the policy has {len(policy.position_indices)} position indices for {policy.action_dim} actions"
            )
        elif len(policy.state_names) == len(mapped):
            # The safeguard plans respawns from state[position_indices]: those must be the positions.
            wrong = [
                f"{mapped[i] if 0 <= i < len(mapped) else i} for {want}"
                for i, want in zip(policy.position_indices, expected_actions, strict=True)
                if not (0 <= i < len(mapped)) or mapped[i] != want
            ]
            if wrong:
                problems.append(
                    "the policy's current position (state[position_indices]) would be "
                    f"{_short(wrong, 3)}: map the joint positions where the policy expects them"
                )

    if policy.environment_state_size:
        if config.objects is None:
            problems.append(
                f"the policy reads environment_state ({policy.environment_state_size} values of object "
                "state): add an objects section, the tracker that sends them (docs/robot.md), or use a "
                "policy trained without environment_state"
            )
        elif len(config.objects.names) != policy.environment_state_size:
            problems.append(
                f"the policy reads {policy.environment_state_size} environment_state values, "
                f"objects.names lists {len(config.objects.names)} {_short(config.objects.names)}"
            )

    configured = {c.name: c for c in config.cameras}
    wanted = {name: (h, w) for name, h, w in policy.cameras}
    transforms: dict[str, FrameTransform] = {}
    for name, (h, w) in wanted.items():
        cam = configured.get(name)
        if cam is None:
            problems.append(
                f"the policy reads camera {name!r} ({h}x{w}), robot.yaml has no camera of that name"
            )
        elif cam.output_size != (h, w):
            oh, ow = cam.output_size
            problems.append(
                f"camera {name!r} gives {oh}x{ow} frames, the policy reads {h}x{w}: set its resize (and crop)"
            )
        else:
            transforms[name] = FrameTransform(cam)
    extra = sorted(set(configured) - set(wanted))
    if extra:
        problems.append(
            f"camera(s) {extra} are not inputs of the policy (it reads {sorted(wanted) or 'no camera'})"
        )

    if abs(policy.control_hz - config.control.rate_hz) > 1e-6 * policy.control_hz:
        problems.append(
            f"the policy runs at {policy.control_hz:g} Hz, control.rate_hz is {config.control.rate_hz:g}"
        )

    if problems:
        raise MappingError(
            f"robot.yaml does not match policy {policy.policy_id or '(default)'} "
            f"({policy.digest[:12]}): " + "; ".join(problems)
        )
    return ObservationLayout(
        np.asarray([readings[n] for n in mapped], dtype=np.intp),
        transforms,
        policy.environment_state_size > 0,
    )
