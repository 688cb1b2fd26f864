"""The scene a step passes (``SafeguardConfig.scene_match_m``, the scene detector): object points
from object state.

Used alike by the evaluation and the sim client (the sim's privileged environment state) and by
the robot client (a tracker's estimates, `clients.robot.objects`), so every one of them makes the
same points from the same names.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from rewind.model_settings import SCENE_FRAMES
from rewind.observation import Observation

F32 = npt.NDArray[np.float32]

_QUAT = ("_qw", "_qx", "_qy", "_qz")


def scene_points(names: Sequence[str], frame: str = "world") -> Callable[[Observation], F32]:
    """``environment_scene`` applied to an observation's ``environment_state``."""
    of_state = environment_scene(names, frame)

    def scene(obs: Observation) -> F32:
        e = obs.environment_state
        if e is None:
            raise ValueError("the observation has no environment state")
        return of_state(e)

    return scene


def scenes_of_states(environment_states: npt.ArrayLike, names: Sequence[str], frame: str = "world") -> F32:
    """(T, 3P) the scene of every row of a (T, E) series of environment states (a rollout
    record's), as a step passes it (`environment_scene`)."""
    e = np.asarray(environment_states, dtype=np.float32)
    if e.ndim != 2 or e.shape[1] != len(names):
        raise ValueError(f"environment states must be (T, {len(names)}), got {e.shape}")
    of_state = environment_scene(names, frame)
    rows = [of_state(row) for row in e]
    return (
        np.stack(rows) if rows else np.zeros((0, of_state(np.zeros(len(names), np.float32)).size), np.float32)
    )


def environment_scene(names: Sequence[str], frame: str = "world") -> Callable[[F32], F32]:
    """A function from an environment-state vector to its scene (``SafeguardConfig.scene_match_m``,
    the scene detector): the
    points (in metres) of the task's privileged environment state (``environment_state``, named
    by ``names``, the sim's ``env_state_names``), as a (3P,) float32 vector.

    Each ``<name>_x, _y[, _z]`` group is a point (a fixture without z at height 0); orientations
    (``_qw`` ... ``_qz``) are left out; any other value is a prismatic joint's coordinate in
    metres (``drawer_opening``), a point ``(value, 0, 0)``: how far the part it moves (the
    drawer's handle) has slid. frame: ``world``, the positions as observed; ``fixture``, the
    objects' positions relative to the moving part of an articulated fixture where the task has
    one (the drawer: the cabinet's xy minus the opening along x, the drawer sliding along -x of
    its cabinet), so an object riding in the drawer stays where it was when the drawer moves
    (its own point still records the move). Without such a fixture both frames are the same.
    ``objects``: as ``fixture``, but the objects' points alone (no fixture, no joint): the
    drawer's own opening, which the robot changes as it closes it, is not compared.
    """
    if frame not in SCENE_FRAMES:
        raise ValueError(f"unknown scene frame {frame!r}: {', '.join(SCENE_FRAMES)}")
    index = {n: i for i, n in enumerate(names)}
    used: set[str] = set()
    points: list[tuple[int, int, int | None]] = []  # (x, y, z or None) indices
    objects: list[int] = []  # the points that are objects (with a z)
    for n in names:
        if n.endswith("_x") and n[:-2] + "_y" in index:
            stem = n[:-2]
            z = index.get(stem + "_z")
            if z is not None:
                objects.append(len(points))
            points.append((index[n], index[stem + "_y"], z))
            used |= {n, stem + "_y"} | ({stem + "_z"} if z is not None else set())
    joints = [index[n] for n in names if n not in used and not n.endswith(_QUAT)]
    if frame == "objects":
        points, joints = [points[j] for j in objects], []
        objects = list(range(len(points)))
    drawer = None
    if frame != "world" and {"drawer_opening", "cabinet_x", "cabinet_y"} <= index.keys():
        drawer = (index["drawer_opening"], index["cabinet_x"], index["cabinet_y"])
    n_points = len(points) + len(joints)
    if n_points == 0:
        raise ValueError(f"no positions among the environment state names {tuple(names)}")

    def scene(e: F32) -> F32:
        out = np.zeros((n_points, 3), np.float32)
        for j, (x, y, z) in enumerate(points):
            out[j, 0], out[j, 1] = e[x], e[y]
            if z is not None:
                out[j, 2] = e[z]
        for j, i in enumerate(joints):
            out[len(points) + j, 0] = e[i]
        if drawer is not None:
            opening, cx, cy = (float(e[i]) for i in drawer)
            origin = np.array([cx - opening, cy, 0.0], np.float32)
            out[objects] -= origin
        return out.reshape(-1)

    return scene
