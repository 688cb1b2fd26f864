"""The three tasks: their objects, seeded initial poses, phase labels and success predicates.

Phases are derived from the simulator state (not from the expert), so a policy rollout gets the
same labels as a demonstration, and a perturbation that undoes a subtask sends the label back.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from rewind.sim.piper import ArmNames
from rewind.sim.scene import PEDESTAL, TABLE_TOP, ArmMount, bin_xml, box_xml, cube_xml, yaw_quat

F64 = npt.NDArray[np.float64]

ARM_RGBA = "0.86 0.86 0.88 1"
SINGLE_ARM = (ArmMount(ArmNames(""), (0.0, 0.0, TABLE_TOP + PEDESTAL), 0.0, ARM_RGBA),)
BIMANUAL_ARMS = (
    ArmMount(ArmNames("left_"), (0.0, 0.28, TABLE_TOP + PEDESTAL), 0.0, ARM_RGBA),
    ArmMount(ArmNames("right_"), (0.0, -0.28, TABLE_TOP + PEDESTAL), 0.0, ARM_RGBA),
)


@dataclass(frozen=True, slots=True)
class Region:
    """An axis-aligned rectangle on the table, metres in world frame."""

    x: tuple[float, float]
    y: tuple[float, float]

    def __post_init__(self) -> None:
        if self.x[0] > self.x[1] or self.y[0] > self.y[1]:
            raise ValueError(f"empty region {self}")

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(*self.x)), float(rng.uniform(*self.y))


class ObjectBody:
    """Handles to one free-floating rigid object."""

    def __init__(self, model: mujoco.MjModel, name: str) -> None:
        self.body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        self.geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        joint = model.body_jntadr[self.body]
        self.qadr = int(model.jnt_qposadr[joint])
        self.dadr = int(model.jnt_dofadr[joint])
        if self.body < 0 or self.geom < 0:
            raise ValueError(f"no object {name!r}")

    def pos(self, data: mujoco.MjData) -> F64:
        return data.qpos[self.qadr : self.qadr + 3]

    def quat(self, data: mujoco.MjData) -> F64:
        return data.qpos[self.qadr + 3 : self.qadr + 7]

    def linear_speed(self, data: mujoco.MjData) -> float:
        return float(np.linalg.norm(data.qvel[self.dadr : self.dadr + 3]))

    def place(self, data: mujoco.MjData, pos: tuple[float, float, float], yaw: float) -> None:
        """Teleport to pos with the given yaw, at rest."""
        data.qpos[self.qadr : self.qadr + 3] = pos
        data.qpos[self.qadr + 3 : self.qadr + 7] = yaw_quat(yaw)
        data.qvel[self.dadr : self.dadr + 6] = 0.0


class ArmHandles:
    """Index arrays of one arm in the compiled model."""

    def __init__(self, model: mujoco.MjModel, names: ArmNames) -> None:
        def jid(n: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)
            if i < 0:
                raise ValueError(f"no joint {n!r}")
            return int(i)

        joints = [jid(n) for n in names.joints]
        self.names = names
        self.qadr = np.array([model.jnt_qposadr[j] for j in joints])
        self.dadr = np.array([model.jnt_dofadr[j] for j in joints])
        self.finger_qadr = np.array([model.jnt_qposadr[jid(n)] for n in names.fingers])
        self.actuators = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names.actuators]
        )
        self.tendon = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, names.tendon)
        self.tcp = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, names.tcp_site)
        self.pads = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names.finger_geoms)

    def tcp_pos(self, data: mujoco.MjData) -> F64:
        return data.site_xpos[self.tcp]


def touching(data: mujoco.MjData, geom_a: int, geom_b: int) -> bool:
    """Whether the two geoms are in contact now."""
    if data.ncon == 0:
        return False
    pairs = data.contact.geom[: data.ncon]
    return bool(
        np.any(
            ((pairs[:, 0] == geom_a) & (pairs[:, 1] == geom_b))
            | ((pairs[:, 0] == geom_b) & (pairs[:, 1] == geom_a))
        )
    )


def grasped(data: mujoco.MjData, arm: ArmHandles, obj: ObjectBody) -> bool:
    """Both finger pads of the arm touch the object."""
    return touching(data, arm.pads[0], obj.geom) and touching(data, arm.pads[1], obj.geom)


def any_pad_touching(data: mujoco.MjData, arm: ArmHandles, obj: ObjectBody) -> bool:
    return touching(data, arm.pads[0], obj.geom) or touching(data, arm.pads[1], obj.geom)


class Task(abc.ABC):
    """One task's scene content and its state predicates. Bound to a compiled model by ``bind``."""

    name: str
    description: str
    arms: tuple[ArmMount, ...]
    phase_names: tuple[str, ...]
    max_steps: int
    env_state_names: tuple[str, ...]
    scene_camera: tuple[tuple[float, float, float], tuple[float, float, float]]
    # Where the TCP of each arm starts, pointing down (world frame).
    home_tcp: tuple[tuple[float, float, float], ...]

    arm_handles: tuple[ArmHandles, ...]

    @abc.abstractmethod
    def objects_xml(self) -> str: ...

    def bind(self, model: mujoco.MjModel) -> None:
        self.arm_handles = tuple(ArmHandles(model, a.names) for a in self.arms)
        self._bind_objects(model)

    @abc.abstractmethod
    def _bind_objects(self, model: mujoco.MjModel) -> None: ...

    @abc.abstractmethod
    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (after ``mj_resetData``)."""

    @abc.abstractmethod
    def environment_state(self, data: mujoco.MjData, out: npt.NDArray[np.float32]) -> None:
        """Write the (E,) privileged object state into ``out``."""

    @abc.abstractmethod
    def phase(self, data: mujoco.MjData, previous: int) -> int:
        """The current subtask index into ``phase_names``, given the previous step's."""

    @abc.abstractmethod
    def success(self, data: mujoco.MjData) -> bool: ...


# ---------------------------------------------------------------------------------------------
# pick_place


class PickPlace(Task):
    """Pick a cube and place it in a bin."""

    name = "pick_place"
    description = "Pick up the red cube and place it in the blue bin."
    arms = SINGLE_ARM
    phase_names = ("pick", "place", "done")
    max_steps = 300
    env_state_names = (
        "cube_x",
        "cube_y",
        "cube_z",
        "cube_qw",
        "cube_qx",
        "cube_qy",
        "cube_qz",
        "bin_x",
        "bin_y",
    )
    scene_camera = ((0.8, 0.0, 0.7), (0.24, 0.0, 0.06))
    home_tcp = ((0.22, 0.0, 0.2),)

    CUBE_HALF = 0.02
    BIN_INNER = 0.12
    BIN_WALL = 0.05
    CUBE_REGION = Region((0.20, 0.34), (-0.20, -0.04))
    BIN_REGION = Region((0.24, 0.34), (0.14, 0.22))

    def objects_xml(self) -> str:
        h = self.CUBE_HALF
        return (
            cube_xml("cube", (h, h, h), "0.85 0.15 0.12 1", 0.05)
            + "\n"
            + bin_xml("bin", self.BIN_INNER, self.BIN_WALL, "0.2 0.4 0.85 1")
        )

    def _bind_objects(self, model: mujoco.MjModel) -> None:
        self.cube = ObjectBody(model, "cube")
        self._bin_mocap = int(model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "bin")])

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y = self.CUBE_REGION.sample(rng)
        self.cube.place(
            data, (x, y, TABLE_TOP + self.CUBE_HALF), float(rng.uniform(-math.pi / 4, math.pi / 4))
        )
        bx, by = self.BIN_REGION.sample(rng)
        data.mocap_pos[self._bin_mocap] = (bx, by, TABLE_TOP)

    def bin_xy(self, data: mujoco.MjData) -> F64:
        return data.mocap_pos[self._bin_mocap, :2]

    def environment_state(self, data: mujoco.MjData, out: npt.NDArray[np.float32]) -> None:
        out[0:3] = self.cube.pos(data)
        out[3:7] = self.cube.quat(data)
        out[7:9] = self.bin_xy(data)

    def cube_in_bin(self, data: mujoco.MjData) -> bool:
        p = self.cube.pos(data)
        dxy = np.abs(p[:2] - self.bin_xy(data))
        inside = bool(np.all(dxy < self.BIN_INNER / 2 - 0.5 * self.CUBE_HALF))
        return inside and p[2] < TABLE_TOP + self.BIN_WALL and self.cube.linear_speed(data) < 0.05

    def lifted(self, data: mujoco.MjData, margin: float = 0.01) -> bool:
        return bool(self.cube.pos(data)[2] > TABLE_TOP + self.CUBE_HALF + margin)

    def phase(self, data: mujoco.MjData, previous: int) -> int:
        if self.cube_in_bin(data):
            return 2
        arm = self.arm_handles[0]
        if grasped(data, arm, self.cube) and self.lifted(data):
            return 1
        # Released over the bin and still falling: the placing is still under way.
        if previous == 1 and self.lifted(data, 0.003):
            return 1
        return 0

    def success(self, data: mujoco.MjData) -> bool:
        return self.cube_in_bin(data) and not any_pad_touching(data, self.arm_handles[0], self.cube)


# ---------------------------------------------------------------------------------------------
# drawer

_PLINTH = 0.02
_TRAY_FLOOR = _PLINTH + 0.017  # top of the tray's floor (cabinet frame z)
_TRAY_WALL_TOP = _PLINTH + 0.065


class Drawer(Task):
    """Open a drawer by its handle, put a cube inside, close it."""

    name = "drawer"
    description = "Open the drawer, put the red cube inside, and close the drawer."
    arms = SINGLE_ARM
    phase_names = ("open", "place", "close", "done")
    max_steps = 750
    env_state_names = (
        "cube_x",
        "cube_y",
        "cube_z",
        "cube_qw",
        "cube_qx",
        "cube_qy",
        "cube_qz",
        "drawer_opening",
        "cabinet_x",
        "cabinet_y",
    )
    scene_camera = ((0.8, 0.1, 0.7), (0.24, 0.0, 0.06))
    home_tcp = ((0.22, 0.0, 0.2),)

    CUBE_HALF = 0.02
    SLIDE_RANGE = 0.15
    OPEN_ENOUGH = 0.09  # m of slide that exposes room for the cube
    CLOSED = 0.012
    HANDLE_X = -0.032  # handle centre in the cabinet frame (x toward the robot is negative)
    HANDLE_Z = _PLINTH + 0.045
    TRAY_X = (0.0, 0.165)  # interior, drawer frame
    TRAY_Y = 0.085
    CUBE_REGION = Region((0.18, 0.30), (0.10, 0.22))
    CABINET_REGION = Region((0.36, 0.42), (-0.16, -0.08))

    def objects_xml(self) -> str:
        p = _PLINTH
        wood = "0.55 0.38 0.22 1"
        tray = "0.72 0.55 0.35 1"
        housing = [
            box_xml("cab_plinth", (0.095, 0.11, p / 2), (0.095, 0, p / 2), wood),
            box_xml("cab_bottom", (0.095, 0.11, 0.005), (0.095, 0, p + 0.005), wood),
            box_xml("cab_top", (0.095, 0.11, 0.005), (0.095, 0, p + 0.08), wood),
            box_xml("cab_side_l", (0.095, 0.005, 0.0425), (0.095, 0.105, p + 0.0425), wood),
            box_xml("cab_side_r", (0.095, 0.005, 0.0425), (0.095, -0.105, p + 0.0425), wood),
            box_xml("cab_back", (0.005, 0.1, 0.0425), (0.185, 0, p + 0.0425), wood),
        ]
        fz = (_TRAY_FLOOR - 0.006 + _TRAY_WALL_TOP) / 2
        fh = (_TRAY_WALL_TOP - _TRAY_FLOOR + 0.006) / 2
        drawer = [
            box_xml("tray_floor", (0.0825, 0.095, 0.003), (0.0825, 0, _TRAY_FLOOR - 0.003), tray),
            box_xml("tray_side_l", (0.0825, 0.005, fh), (0.0825, 0.09, fz), tray),
            box_xml("tray_side_r", (0.0825, 0.005, fh), (0.0825, -0.09, fz), tray),
            box_xml("tray_back", (0.004, 0.085, fh), (0.161, 0, fz), tray),
            box_xml("tray_front", (0.006, 0.1, fh + 0.002), (-0.006, 0, fz + 0.002), tray),
            box_xml("handle", (0.02, 0.01, 0.015), (self.HANDLE_X, 0, self.HANDLE_Z), "0.15 0.15 0.15 1"),
        ]
        return (
            '<body name="cabinet" mocap="true" pos="0.4 -0.1 0">\n'
            + "\n".join(housing)
            + '\n<body name="drawer" pos="0 0 0">\n'
            + f'<joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {self.SLIDE_RANGE}" '
            + 'damping="6" frictionloss="0.8" armature="0.05"/>\n'
            + '<inertial pos="0.08 0 0.05" mass="0.4" diaginertia="0.002 0.002 0.002"/>\n'
            + "\n".join(drawer)
            + "\n</body>\n</body>\n"
            + cube_xml("cube", (self.CUBE_HALF,) * 3, "0.85 0.15 0.12 1", 0.05)
        )

    def _bind_objects(self, model: mujoco.MjModel) -> None:
        self.cube = ObjectBody(model, "cube")
        self._cab_mocap = int(
            model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "cabinet")]
        )
        slide = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "drawer_slide")
        self._slide_q = int(model.jnt_qposadr[slide])
        self._slide_d = int(model.jnt_dofadr[slide])

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y = self.CUBE_REGION.sample(rng)
        self.cube.place(
            data, (x, y, TABLE_TOP + self.CUBE_HALF), float(rng.uniform(-math.pi / 4, math.pi / 4))
        )
        cx, cy = self.CABINET_REGION.sample(rng)
        data.mocap_pos[self._cab_mocap] = (cx, cy, TABLE_TOP)
        data.qpos[self._slide_q] = 0.0

    def cabinet_xy(self, data: mujoco.MjData) -> F64:
        return data.mocap_pos[self._cab_mocap, :2]

    def opening(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self._slide_q])

    def set_opening(self, data: mujoco.MjData, value: float) -> None:
        data.qpos[self._slide_q] = value
        data.qvel[self._slide_d] = 0.0

    def environment_state(self, data: mujoco.MjData, out: npt.NDArray[np.float32]) -> None:
        out[0:3] = self.cube.pos(data)
        out[3:7] = self.cube.quat(data)
        out[7] = self.opening(data)
        out[8:10] = self.cabinet_xy(data)

    def cube_in_drawer(self, data: mujoco.MjData) -> bool:
        p = self.cube.pos(data)
        cab = self.cabinet_xy(data)
        # Cube centre in the drawer frame (the drawer slides along -x of the unrotated cabinet).
        lx = p[0] - cab[0] + self.opening(data)
        ly = p[1] - cab[1]
        lz = p[2] - TABLE_TOP
        return (
            self.TRAY_X[0] + 0.5 * self.CUBE_HALF < lx < self.TRAY_X[1] - 0.5 * self.CUBE_HALF
            and abs(ly) < self.TRAY_Y - 0.5 * self.CUBE_HALF
            and lz < _TRAY_WALL_TOP
        )

    def phase(self, data: mujoco.MjData, previous: int) -> int:
        released = not any_pad_touching(data, self.arm_handles[0], self.cube)
        if self.cube_in_drawer(data) and released:
            return 3 if self.opening(data) < self.CLOSED else 2
        return 1 if self.opening(data) > self.OPEN_ENOUGH else 0

    def success(self, data: mujoco.MjData) -> bool:
        return self.cube_in_drawer(data) and self.opening(data) < self.CLOSED


# ---------------------------------------------------------------------------------------------
# handover


class Handover(Task):
    """Bimanual transfer: the left arm picks a block and hands it to the right arm, which bins it."""

    name = "handover"
    description = (
        "Pick up the red block with the left arm, hand it to the right arm, and place it in the bin."
    )
    arms = BIMANUAL_ARMS
    phase_names = ("pick", "handover", "place", "done")
    max_steps = 600
    env_state_names = (
        "block_x",
        "block_y",
        "block_z",
        "block_qw",
        "block_qx",
        "block_qy",
        "block_qz",
        "bin_x",
        "bin_y",
    )
    scene_camera = ((0.85, 0.0, 0.75), (0.22, 0.0, 0.06))
    home_tcp = ((0.22, 0.2, 0.2), (0.22, -0.2, 0.2))

    # A bar rather than a cube: two top-down grippers need room side by side on it (each palm is
    # 6 cm across), which a cube small enough for a 7 cm stroke cannot give.
    BLOCK_HALF = (0.07, 0.015, 0.015)
    GRASP_OFFSET = 0.045  # m along the bar from its centre to each arm's grasp point
    BIN_INNER = 0.18
    BIN_WALL = 0.05
    BLOCK_REGION = Region((0.24, 0.32), (0.08, 0.16))
    BLOCK_YAW = 0.25  # rad, ± range around the bar pointing along world x
    BIN_REGION = Region((0.26, 0.34), (-0.22, -0.14))

    def objects_xml(self) -> str:
        return (
            cube_xml("block", self.BLOCK_HALF, "0.85 0.15 0.12 1", 0.06)
            + "\n"
            + bin_xml("bin", self.BIN_INNER, self.BIN_WALL, "0.2 0.4 0.85 1")
        )

    def _bind_objects(self, model: mujoco.MjModel) -> None:
        self.block = ObjectBody(model, "block")
        self._bin_mocap = int(model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "bin")])

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y = self.BLOCK_REGION.sample(rng)
        yaw = float(rng.uniform(-self.BLOCK_YAW, self.BLOCK_YAW))
        self.block.place(data, (x, y, TABLE_TOP + self.BLOCK_HALF[2]), yaw)
        bx, by = self.BIN_REGION.sample(rng)
        data.mocap_pos[self._bin_mocap] = (bx, by, TABLE_TOP)

    def bin_xy(self, data: mujoco.MjData) -> F64:
        return data.mocap_pos[self._bin_mocap, :2]

    def environment_state(self, data: mujoco.MjData, out: npt.NDArray[np.float32]) -> None:
        out[0:3] = self.block.pos(data)
        out[3:7] = self.block.quat(data)
        out[7:9] = self.bin_xy(data)

    def block_in_bin(self, data: mujoco.MjData) -> bool:
        p = self.block.pos(data)
        dxy = np.abs(p[:2] - self.bin_xy(data))
        inside = bool(np.all(dxy < self.BIN_INNER / 2 - 0.01))
        return inside and p[2] < TABLE_TOP + self.BIN_WALL and self.block.linear_speed(data) < 0.05

    def lifted(self, data: mujoco.MjData, margin: float = 0.01) -> bool:
        return bool(self.block.pos(data)[2] > TABLE_TOP + self.BLOCK_HALF[2] + margin)

    def phase(self, data: mujoco.MjData, previous: int) -> int:
        if self.block_in_bin(data):
            return 3
        left, right = self.arm_handles
        if grasped(data, right, self.block) and self.lifted(data):
            return 2
        if grasped(data, left, self.block) and self.lifted(data):
            return 1
        if previous in (1, 2) and self.lifted(data, 0.003):
            return previous
        return 0

    def success(self, data: mujoco.MjData) -> bool:
        return self.block_in_bin(data) and not any(
            any_pad_touching(data, arm, self.block) for arm in self.arm_handles
        )


TASK_TYPES: dict[str, type[Task]] = {t.name: t for t in (PickPlace, Drawer, Handover)}
