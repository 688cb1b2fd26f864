"""Headless MuJoCo rendering for the sim tests (EGL on Mesa; set MUJOCO_GL=osmesa to override)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
