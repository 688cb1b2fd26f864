"""The robot client's configuration: one file (YAML or JSON) mapping arms to CAN channels.

This is the client's settings module: it is the only place that reads the environment (the
bearer token, from the variable the file names). Every section is a frozen dataclass that
validates itself, and unknown keys are errors so that a typo never silently means "default".
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from clients.robot.objects import parse_address
from rewind.model_settings import ModelSettings
from rewind.observation import Observation
from rewind.scene import scene_points as scene_of

FloatArray = npt.NDArray[np.float32]

# python-can interface names this client has been written against; others may work but the
# operator should know they are off the beaten path, so they are refused rather than guessed at.
SUPPORTED_INTERFACES = ("socketcan", "slcan", "gs_usb", "virtual", "udp_multicast", "pcan", "kvaser")
SESSION_MODES = ("guard", "monitor")


class ConfigError(ValueError):
    """The configuration file is missing, malformed or inconsistent."""


@dataclass(frozen=True, slots=True)
class ArmConfig:
    """One Piper on one CAN channel.

    name: label used in logs and the observation order (bimanual: the order of ``arms``).
    interface: python-can interface ("socketcan", "slcan", "gs_usb", "virtual", "udp_multicast", ...).
    channel: interface channel ("can0", "can_left", "/dev/ttyACM0", ...).
    bitrate: CAN bitrate [bit/s]; None leaves it to the interface (socketcan: ``ip link`` sets it).
    speed_percent: MOVE J speed as a percentage of the rated joint speed (0x151 byte 2).
    gripper_effort_nm: squeeze-torque limit sent with every gripper target [N·m], 0..5.
    bus_options: extra keyword arguments for ``can.Bus`` (e.g. ``serial_baudrate`` for slcan).
    """

    name: str
    channel: str
    interface: str = "socketcan"
    bitrate: int | None = 1_000_000
    speed_percent: int = 50
    gripper_effort_nm: float = 1.0
    bus_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ConfigError(f"arm name must be a non-empty identifier, got {self.name!r}")
        if not self.channel:
            raise ConfigError(f"arm {self.name!r}: channel must be set")
        if self.interface not in SUPPORTED_INTERFACES:
            raise ConfigError(
                f"arm {self.name!r}: interface {self.interface!r} is not one of {', '.join(SUPPORTED_INTERFACES)}"
            )
        if self.bitrate is not None and self.bitrate <= 0:
            raise ConfigError(f"arm {self.name!r}: bitrate must be positive, got {self.bitrate}")
        if not 1 <= self.speed_percent <= 100:
            raise ConfigError(f"arm {self.name!r}: speed_percent must be in 1..100, got {self.speed_percent}")
        if not 0.0 <= self.gripper_effort_nm <= 5.0:
            raise ConfigError(
                f"arm {self.name!r}: gripper_effort_nm must be in 0..5, got {self.gripper_effort_nm}"
            )


@dataclass(frozen=True, slots=True)
class ControlConfig:
    """Timing and safety margins of the control loop.

    rate_hz: control rate; the sim and the policies run at 30 Hz.
    decision_deadline_ms: how long a tick waits for a decision before holding; must leave room in
        the period for reading feedback and sending commands.
    feedback_timeout_ms: feedback older than this counts as a lost connection to the arm.
    enable_timeout_s: how long the enable sequence waits for every motor to report enabled.
    respawn_tolerance_rad: a respawn trajectory row farther than this from the measured joints (on
        any joint) is refused: the plan was made for a different pose, or the arm is blocked.
    """

    rate_hz: float = 30.0
    decision_deadline_ms: float = 25.0
    feedback_timeout_ms: float = 100.0
    enable_timeout_s: float = 5.0
    respawn_tolerance_rad: float = 0.35

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 500.0:
            raise ConfigError(f"rate_hz must be in 1..500, got {self.rate_hz}")
        if not 0.0 < self.decision_deadline_ms < self.period_s * 1000.0:
            raise ConfigError(
                f"decision_deadline_ms must be in (0, {self.period_s * 1000:.1f}) (one period), "
                f"got {self.decision_deadline_ms}"
            )
        if self.feedback_timeout_ms <= 0:
            raise ConfigError(f"feedback_timeout_ms must be positive, got {self.feedback_timeout_ms}")
        if self.enable_timeout_s <= 0:
            raise ConfigError(f"enable_timeout_s must be positive, got {self.enable_timeout_s}")
        if not 0.0 < self.respawn_tolerance_rad <= math.pi:
            raise ConfigError(f"respawn_tolerance_rad must be in (0, pi], got {self.respawn_tolerance_rad}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def decision_deadline_s(self) -> float:
        return self.decision_deadline_ms / 1000.0

    @property
    def feedback_timeout_s(self) -> float:
        return self.feedback_timeout_ms / 1000.0


@dataclass(frozen=True, slots=True)
class SafeguardConfig:
    """Where the safeguard service is and which session to open.

    target: gRPC target ("host:port", "dns:///safeguard:50052" for round-robin over a headless service).
    token_env: environment variable holding the bearer token ("" for an unauthenticated local demo).
    checkpoint_db / calibration: artifact references, "name", "name@alias" or "name@<sha256>".
    mode: "guard" (detect and respawn) or "monitor" (detect and report only).
    settings: a model's safeguard settings (its ``safeguard.json``, `rewind.model_settings`; a
        relative path is taken from the configuration file's folder), "" for none. Its overrides
        open every session, and the session's policy must be the one they were measured on
        (checked when the session opens, before the arms are enabled). Settings that need a
        scene (``scene_frame``) need ``objects`` too: the scene is made from the tracker's values.
    overrides: safeguard configuration settings for the session (``OpenSessionRequest.
        config_overrides``: e.g. ``preset: paper`` for the paper's Algorithm 1, or
        ``respawn_target: ladder``), applied after the settings file's; scalars only. The
        safeguard checks the keys and values when the session opens.
    """

    target: str = "localhost:50052"
    token_env: str = "REWIND_TOKEN"
    policy_id: str = ""
    checkpoint_db: str = ""
    calibration: str = ""
    mode: str = "guard"
    max_message_bytes: int = 8 * 1024 * 1024
    settings: str = ""
    overrides: Mapping[str, str | int | float | bool] = field(default_factory=dict)
    model_settings: ModelSettings | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.target:
            raise ConfigError("safeguard.target must be set")
        if self.mode not in SESSION_MODES:
            raise ConfigError(f"safeguard.mode must be one of {SESSION_MODES}, got {self.mode!r}")
        if self.max_message_bytes <= 0:
            raise ConfigError("safeguard.max_message_bytes must be positive")
        if not isinstance(self.overrides, Mapping):
            raise ConfigError(f"safeguard.overrides must be a mapping, got {type(self.overrides).__name__}")
        for key, value in self.overrides.items():
            if not isinstance(key, str) or not key:
                raise ConfigError(f"safeguard.overrides: keys must be non-empty strings, got {key!r}")
            if not isinstance(value, str | int | float | bool):
                raise ConfigError(
                    f"safeguard.overrides.{key}: a value must be a string, number or boolean, "
                    f"got {type(value).__name__}"
                )
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"safeguard.overrides.{key}: must be finite, got {value}")
        object.__setattr__(self, "overrides", dict(self.overrides))
        if self.settings:
            try:
                loaded = ModelSettings.load(self.settings)
            except ValueError as exc:
                raise ConfigError(f"safeguard.settings: {exc}") from None
            object.__setattr__(self, "model_settings", loaded)

    @property
    def config_overrides(self) -> tuple[tuple[str, str | int | float | bool], ...]:
        """What the session opens with: the settings file's overrides, then ``overrides``."""
        merged: dict[str, str | int | float | bool] = {}
        if self.model_settings is not None:
            merged.update(self.model_settings.overrides)
        merged.update(self.overrides)
        return tuple(merged.items())

    def token(self) -> str | None:
        """The bearer token from the environment; None when ``token_env`` is empty or unset."""
        if not self.token_env:
            return None
        return os.environ.get(self.token_env) or None


@dataclass(frozen=True, slots=True)
class ObjectsConfig:
    """Object state from a tracker (`clients.robot.objects`: one UDP datagram per estimate).

    listen: "host:port" the client receives the tracker's datagrams on ("127.0.0.1:5600" when the
        tracker runs on the robot computer).
    names: the values each datagram carries, in its order: for a policy that reads
        ``environment_state``, that vector's names in the policy's order; for a scene
        (``safeguard.settings`` with a ``scene_frame``), ``<object>_x, _y[, _z]`` positions in metres.
    max_age_ms: an estimate older than this is none: a tick that needs one holds the arm.
    """

    listen: str
    names: tuple[str, ...]
    max_age_ms: float = 100.0

    def __post_init__(self) -> None:
        try:
            parse_address(self.listen)
        except ValueError:
            raise ConfigError(f"objects.listen must be host:port, got {self.listen!r}") from None
        names = self.names
        if (
            not isinstance(names, list | tuple)
            or not names
            or not all(isinstance(n, str) and n for n in names)
        ):
            raise ConfigError(f"objects.names must be a non-empty list of names, got {names!r}")
        if len(set(names)) != len(names):
            raise ConfigError("objects.names lists a name twice")
        object.__setattr__(self, "names", tuple(names))
        if not (
            isinstance(self.max_age_ms, int | float)
            and math.isfinite(self.max_age_ms)
            and self.max_age_ms > 0
        ):
            raise ConfigError(f"objects.max_age_ms must be positive, got {self.max_age_ms!r}")

    @property
    def address(self) -> tuple[str, int]:
        return parse_address(self.listen)

    @property
    def max_age_s(self) -> float:
        return float(self.max_age_ms) / 1000.0


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """One OpenCV camera; ``name`` must be the image key the policy was trained with.

    width, height: the capture size asked of the camera [px].
    crop: (top, left, height, width) [px] cut from the captured frame first, or None.
    resize: (height, width) [px] the (cropped) frame is resized to (bilinear), or None. The size
        that comes out must be the policy's camera size; the session open checks it.
    """

    name: str
    device: int | str = 0
    width: int = 640
    height: int = 480
    crop: tuple[int, int, int, int] | None = None
    resize: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("camera name must be set")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"camera {self.name!r}: width and height must be positive")
        if self.crop is not None:
            crop = _ints(self.crop, 4, f"camera {self.name!r}: crop must be [top, left, height, width]")
            top, left, h, w = crop
            if top < 0 or left < 0 or h <= 0 or w <= 0 or top + h > self.height or left + w > self.width:
                raise ConfigError(
                    f"camera {self.name!r}: crop {list(crop)} does not fit the {self.height}x{self.width} capture"
                )
            object.__setattr__(self, "crop", crop)
        if self.resize is not None:
            size = _ints(self.resize, 2, f"camera {self.name!r}: resize must be [height, width]")
            if min(size) <= 0:
                raise ConfigError(f"camera {self.name!r}: resize must be positive, got {list(size)}")
            object.__setattr__(self, "resize", size)

    @property
    def output_size(self) -> tuple[int, int]:
        """(height, width) of the frames the policy gets."""
        if self.resize is not None:
            return self.resize[0], self.resize[1]
        if self.crop is not None:
            return self.crop[2], self.crop[3]
        return self.height, self.width


def _ints(value: Any, n: int, message: str) -> Any:
    if (
        not isinstance(value, list | tuple)
        or len(value) != n
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise ConfigError(f"{message}, got {value!r}")
    return tuple(value)


# Per-arm readings, in the order of ``ArmFeedback.state_vector``: 7 positions (6 joints [rad],
# gripper opening [m]), 7 velocities, 7 efforts. A reading is named "<joint>.<quantity>" on a
# single arm and "<arm>_<joint>.<quantity>" on two, the names the sim's Piper arm uses.
JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
QUANTITIES = ("pos", "vel", "effort")
STATE_PRESETS: dict[str, tuple[str, ...]] = {
    "positions": ("pos",),
    "positions_velocities_efforts": ("pos", "vel", "effort"),
}
DEFAULT_STATE_PRESET = "positions_velocities_efforts"


def reading_names(arm_names: tuple[str, ...]) -> dict[str, int]:
    """Every reading the arms provide -> its index in the concatenated per-arm state vectors."""
    out: dict[str, int] = {}
    for a, arm in enumerate(arm_names):
        prefix = "" if len(arm_names) == 1 else f"{arm}_"
        for q, quantity in enumerate(QUANTITIES):
            for j, joint in enumerate(JOINT_NAMES):
                out[f"{prefix}{joint}.{quantity}"] = (
                    a * len(QUANTITIES) * len(JOINT_NAMES) + q * len(JOINT_NAMES) + j
                )
    return out


@dataclass(frozen=True, slots=True)
class ObservationConfig:
    """How the arms' readings become the policy's ``observation.state``.

    state: the reading names, in the policy's order (see ``reading_names``). In the file it is a
        preset for every arm ("positions": 7 per arm; "positions_velocities_efforts": 21 per arm,
        the default), a mapping arm -> preset, or the list of names itself.
    presets: per arm, the preset the state came from ("" when it was a list of names), for messages.
    Cameras are mapped by name with their own crop/resize (``CameraConfig``). A policy that
    reads ``environment_state`` (object state) gets it from a tracker (``objects``,
    `ObjectsConfig`); without one it is refused when the session opens.
    """

    state: tuple[str, ...]
    presets: tuple[str, ...] = ()

    @classmethod
    def from_file(cls, raw: Any, arm_names: tuple[str, ...]) -> ObservationConfig:
        if raw is None:
            raw = {}
        if not isinstance(raw, Mapping):
            raise ConfigError(f"observation must be a mapping, got {type(raw).__name__}")
        unknown = sorted(set(raw) - {"state"})
        if unknown:
            raise ConfigError(f"observation: unknown key(s) {', '.join(unknown)}; known: state")
        spec = raw.get("state", DEFAULT_STATE_PRESET)
        readings = reading_names(arm_names)
        if isinstance(spec, str):
            spec = dict.fromkeys(arm_names, spec)
        if isinstance(spec, Mapping):
            missing = [a for a in arm_names if a not in spec]
            extra = sorted(set(spec) - set(arm_names))
            if missing or extra:
                raise ConfigError(
                    f"observation.state needs a preset for each arm {list(arm_names)}"
                    + (f"; missing {missing}" if missing else "")
                    + (f"; not an arm: {extra}" if extra else "")
                )
            names: list[str] = []
            presets = []
            for arm in arm_names:
                preset = spec[arm]
                if preset not in STATE_PRESETS:
                    raise ConfigError(
                        f"observation.state for arm {arm!r}: {preset!r} is not one of {', '.join(STATE_PRESETS)}"
                    )
                presets.append(preset)
                prefix = "" if len(arm_names) == 1 else f"{arm}_"
                names += [f"{prefix}{j}.{q}" for q in STATE_PRESETS[preset] for j in JOINT_NAMES]
            return cls(tuple(names), tuple(presets))
        if isinstance(spec, list) and spec and all(isinstance(n, str) for n in spec):
            bad = [n for n in spec if n not in readings]
            if bad:
                example = next(iter(readings))
                raise ConfigError(
                    f"observation.state: {bad} are not readings of these arms (e.g. {example!r}; "
                    f"<joint1..joint6|gripper>.<pos|vel|effort>, prefixed <arm>_ with two arms)"
                )
            if len(set(spec)) != len(spec):
                raise ConfigError("observation.state lists a reading twice")
            return cls(tuple(spec))
        raise ConfigError(
            "observation.state must be a preset (positions, positions_velocities_efforts), "
            "a mapping arm -> preset, or a non-empty list of reading names"
        )

    def describe(self, arm_names: tuple[str, ...]) -> str:
        """e.g. "left: positions (7), right: positions (7)" or "14 named readings"."""
        if self.presets:
            return ", ".join(
                f"{arm}: {preset} ({len(STATE_PRESETS[preset]) * len(JOINT_NAMES)})"
                for arm, preset in zip(arm_names, self.presets, strict=True)
            )
        return f"{len(self.state)} named readings"


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """The whole file. ``arms`` order is the observation/action order (bimanual: left, then right)."""

    robot_id: str
    arms: tuple[ArmConfig, ...]
    control: ControlConfig = field(default_factory=ControlConfig)
    safeguard: SafeguardConfig = field(default_factory=SafeguardConfig)
    cameras: tuple[CameraConfig, ...] = ()
    observation: ObservationConfig | None = None  # None: the default preset for every arm
    objects: ObjectsConfig | None = None  # object state from a tracker; None: no tracker

    def __post_init__(self) -> None:
        if not self.robot_id:
            raise ConfigError("robot_id must be set")
        if not 1 <= len(self.arms) <= 2:
            raise ConfigError(f"one or two arms are supported, got {len(self.arms)}")
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ConfigError(f"arm names must be unique, got {names}")
        buses = [(a.interface, a.channel) for a in self.arms]
        if len(set(buses)) != len(buses):
            # Every Piper uses the same CAN IDs: two arms on one bus cannot be told apart.
            raise ConfigError("each arm needs its own CAN channel (Pipers share their CAN ids)")
        cams = [c.name for c in self.cameras]
        if len(set(cams)) != len(cams):
            raise ConfigError(f"camera names must be unique, got {cams}")
        if self.observation is None:
            object.__setattr__(self, "observation", ObservationConfig.from_file(None, self.arm_names))
        settings = self.safeguard.model_settings
        if settings is not None and settings.scene_frame is not None:
            if self.objects is None:
                raise ConfigError(
                    f"safeguard.settings: {self.safeguard.settings} needs a scene each step (scene frame "
                    f"{settings.scene_frame!r}: object points from a tracker); add an objects section "
                    "(docs/robot.md), or put its overrides without scene_match_m under safeguard.overrides"
                )
            try:
                scene_of(self.objects.names, settings.scene_frame)
            except ValueError as exc:
                raise ConfigError(f"objects.names cannot make the scene settings need: {exc}") from None

    def scene(self, detector_frame: str = "") -> Callable[[Observation], FloatArray] | None:
        """The scene each step sends (from the tracker's values), None when nothing reads one.

        detector_frame: the frame the session's scene detector reads (OpenSessionResponse.
        scene_frame; "" when it reads none). The settings' frame (the ladder's scene match) and it
        must agree: a session has one scene. Without an ``objects`` section the detector gets no
        scene (None; the caller warns); names that make no scene are a ConfigError."""
        settings = self.safeguard.model_settings
        frame = settings.scene_frame if settings is not None else None
        if detector_frame and frame is not None and frame != detector_frame:
            raise ConfigError(
                f"safeguard.settings {self.safeguard.settings}: scene frame {frame!r}, but the session's "
                f"calibration scores scenes in {detector_frame!r}"
            )
        frame = frame or detector_frame or None
        if frame is None or self.objects is None:
            return None
        try:
            return scene_of(self.objects.names, frame)
        except ValueError as exc:
            raise ConfigError(
                f"objects.names cannot make the {frame!r} scene the session reads: {exc}"
            ) from None

    @property
    def arm_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.arms)

    @property
    def state_names(self) -> tuple[str, ...]:
        """The names of the observation.state values the client sends, in order."""
        assert self.observation is not None
        return self.observation.state


_T = TypeVar("_T")


def _build(cls: type[_T], data: Any, where: str) -> _T:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {type(data).__name__}")
    known = {f.name for f in fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    try:
        return cls(**data)
    except TypeError as exc:  # a missing required key
        raise ConfigError(f"{where}: {exc}") from None


def config_from_mapping(data: Any, base_dir: Path | None = None) -> RobotConfig:
    """Build and validate a RobotConfig from parsed YAML/JSON; ``base_dir``: the folder relative
    paths in it (``safeguard.settings``) are taken from (None: the working directory)."""
    if not isinstance(data, Mapping):
        raise ConfigError("the configuration must be a mapping at the top level")
    data = dict(data)
    arms_raw = data.pop("arms", None)
    if not isinstance(arms_raw, list) or not arms_raw:
        raise ConfigError("arms must be a non-empty list")
    arms = tuple(_build(ArmConfig, a, f"arms[{i}]") for i, a in enumerate(arms_raw))
    cameras_raw = data.pop("cameras", []) or []
    if not isinstance(cameras_raw, list):
        raise ConfigError("cameras must be a list")
    cameras = tuple(_build(CameraConfig, c, f"cameras[{i}]") for i, c in enumerate(cameras_raw))
    observation = ObservationConfig.from_file(data.pop("observation", None), tuple(a.name for a in arms))
    control = _build(ControlConfig, data.pop("control", {}) or {}, "control")
    safeguard_raw = data.pop("safeguard", {}) or {}
    if isinstance(safeguard_raw, Mapping) and base_dir is not None and safeguard_raw.get("settings"):
        settings = safeguard_raw["settings"]
        if isinstance(settings, str) and not Path(settings).is_absolute():
            safeguard_raw = {**safeguard_raw, "settings": str(base_dir / settings)}
    safeguard = _build(SafeguardConfig, safeguard_raw, "safeguard")
    objects_raw = data.pop("objects", None)
    objects = None if objects_raw is None else _build(ObjectsConfig, objects_raw, "objects")
    return _build(
        RobotConfig,
        {
            **data,
            "objects": objects,
            "arms": arms,
            "cameras": cameras,
            "control": control,
            "safeguard": safeguard,
            "observation": observation,
        },
        "top level",
    )


def load_config(path: str | Path) -> RobotConfig:
    """Read a ``.yaml``/``.yml`` or ``.json`` file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc}") from None
    suffix = p.suffix.lower()
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{p}: invalid JSON: {exc}") from None
    elif suffix in (".yaml", ".yml"):
        try:
            import yaml  # lazily: JSON configs need no YAML parser on the robot computer
        except ImportError:
            raise ConfigError(
                f"{p}: reading YAML needs PyYAML (pip install pyyaml), or use a .json file"
            ) from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: invalid YAML: {exc}") from None
    else:
        raise ConfigError(f"{p}: config must end in .yaml, .yml or .json")
    return config_from_mapping(data, p.parent)
