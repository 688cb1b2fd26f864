"""MJCF assembly: table, lights, scene camera, one or two Piper arms, and a task's objects."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rewind.sim.piper import ArmNames, arm_actuator_xml, arm_body_xml, arm_tendon_equality_xml

TIMESTEP = 0.002  # s, physics step
TABLE_TOP = 0.0  # the table surface is the world z = 0 plane
# Arms stand on a riser: with J5 limited to ±70°, a Piper whose base sits on the table can point its
# gripper straight down only below ~0.12 m above the base, too low to carry a cube over a bin wall.
PEDESTAL = 0.12

# Environment geoms: contype 1 / conaffinity 3 (see ROBOT_CONTACT in piper.py).
ENV_CONTACT = 'contype="1" conaffinity="3"'


@dataclass(frozen=True, slots=True)
class ArmMount:
    names: ArmNames
    base_pos: tuple[float, float, float]
    base_yaw: float
    rgba: str


def lookat_xyaxes(eye: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    """MJCF ``xyaxes`` for a camera at ``eye`` looking at ``target`` with world z up."""
    forward = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def build_scene_xml(
    *,
    model_name: str,
    arms: tuple[ArmMount, ...],
    objects_xml: str,
    scene_camera: tuple[tuple[float, float, float], tuple[float, float, float]],
    image_size: tuple[int, int],
    table_extent: tuple[float, float, float, float] = (-0.25, 0.75, -0.6, 0.6),
) -> str:
    """A complete MJCF document.

    objects_xml: task bodies placed inside ``<worldbody>``.
    scene_camera: (eye, target) of the fixed scene camera, metres in world frame.
    image_size: (height, width) of the largest frame rendered offscreen.
    table_extent: (x_min, x_max, y_min, y_max) of the table top.
    """
    h, w = image_size
    x0, x1, y0, y1 = table_extent
    eye, target = scene_camera
    bodies = "\n".join(
        arm_body_xml(a.names, a.base_pos, a.base_yaw, a.rgba, a.base_pos[2] - TABLE_TOP) for a in arms
    )
    actuators = "\n".join(arm_actuator_xml(a.names) for a in arms)
    te = [arm_tendon_equality_xml(a.names) for a in arms]
    tendons = "\n".join(t for t, _ in te)
    equalities = "\n".join(e for _, e in te)
    # Shadows off: with llvmpipe (software GL) the default shadow map cost 60-90 ms a frame where we
    # measured it, against about 2 ms for a 96x128 frame without (benchmarks/sim_bench.py).
    return f"""
<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="{max(w, 640)}" offheight="{max(h, 480)}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.48 0.40" rgb2="0.5 0.44 0.37" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 0 1.5" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.3 0.3 0.32 1" {ENV_CONTACT}/>
    <geom name="table" type="box" size="{(x1 - x0) / 2} {(y1 - y0) / 2} 0.02"
          pos="{(x0 + x1) / 2} {(y0 + y1) / 2} {TABLE_TOP - 0.02}" material="table" {ENV_CONTACT}
          friction="0.8 0.01 0.001"/>
    <camera name="scene" pos="{eye[0]} {eye[1]} {eye[2]}" xyaxes="{lookat_xyaxes(eye, target)}" fovy="55"/>
{bodies}
{objects_xml}
  </worldbody>
  <tendon>
{tendons}
  </tendon>
  <equality>
{equalities}
  </equality>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""


def box_xml(name: str, size: tuple[float, float, float], pos: tuple[float, float, float], rgba: str) -> str:
    """A static environment box geom (half sizes)."""
    return (
        f'<geom name="{name}" type="box" size="{size[0]} {size[1]} {size[2]}" '
        f'pos="{pos[0]} {pos[1]} {pos[2]}" rgba="{rgba}" {ENV_CONTACT}/>'
    )


def bin_xml(name: str, inner: float, wall_height: float, rgba: str) -> str:
    """An open-topped square bin as a mocap body (so reset can move it); origin at its floor centre."""
    t = 0.008
    half = inner / 2 + t / 2
    hz = wall_height / 2
    parts = [
        box_xml(f"{name}_floor", (inner / 2 + t, inner / 2 + t, t / 2), (0, 0, t / 2), rgba),
        box_xml(f"{name}_wall_px", (t / 2, inner / 2 + t, hz), (half, 0, hz), rgba),
        box_xml(f"{name}_wall_nx", (t / 2, inner / 2 + t, hz), (-half, 0, hz), rgba),
        box_xml(f"{name}_wall_py", (inner / 2, t / 2, hz), (0, half, hz), rgba),
        box_xml(f"{name}_wall_ny", (inner / 2, t / 2, hz), (0, -half, hz), rgba),
    ]
    return f'<body name="{name}" mocap="true" pos="0.3 0.2 0">\n' + "\n".join(parts) + "\n</body>"


def cube_xml(name: str, half_sizes: tuple[float, float, float], rgba: str, mass: float) -> str:
    """A free rigid box with grippy, slightly soft contacts."""
    hx, hy, hz = half_sizes
    return (
        f'<body name="{name}" pos="0.3 0 {hz}">\n'
        f'  <freejoint name="{name}_free"/>\n'
        f'  <geom name="{name}" type="box" size="{hx} {hy} {hz}" rgba="{rgba}" mass="{mass}" '
        f'{ENV_CONTACT} friction="1.2 0.02 0.002" condim="4" solref="0.004 1"/>\n'
        f"</body>"
    )


def yaw_quat(yaw: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation about world z."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
