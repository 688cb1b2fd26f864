"""Simulator cost -> results/sim_bench.json.

    .venv/bin/python -m benchmarks.sim_bench [--episodes 5]

Measures raw physics steps/s, the 30 Hz control step with and without cameras (96x128, shadows
off, llvmpipe via EGL when there is no GPU), and scripted demonstrations per minute per task as
``rewind demos`` records them (expert + cameras + PNG encoding + parquet writing).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

# Before mujoco is first imported: it picks its OpenGL backend at import time.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from rewind.data.lerobot import DatasetFeatures, EpisodeMetadata, LeRobotWriter
from rewind.sim.env import SUBSTEPS, TASKS, make_env
from rewind.sim.experts import make_expert
from rewind.sim.rollout import record_episode

log = logging.getLogger("benchmarks.sim_bench")


def physics_steps_per_s(task: str, seconds: float = 2.0) -> float:
    env = make_env(task)
    env.reset(0)
    m, d = env.model, env.data
    n = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        mujoco.mj_step(m, d, nstep=1000)
        n += 1000
    return n / (time.perf_counter() - start)


def control_step_ms(task: str, cameras: bool, steps: int = 300) -> dict[str, float]:
    """Per env.step() wall time along an expert rollout (the expert's own time excluded)."""
    with make_env(task, cameras=cameras) as env:
        times: list[float] = []
        seed = 0
        while len(times) < steps:
            obs = env.reset(seed)
            expert = make_expert(task, env)
            expert.reset(obs)
            for _ in range(env.spec.max_steps):
                action = expert.act(obs)
                t0 = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                times.append(time.perf_counter() - t0)
                if terminated or truncated or len(times) >= steps:
                    break
            seed += 1
        arr = np.array(times) * 1e3
        return {
            "mean_ms": round(float(arr.mean()), 3),
            "p50_ms": round(float(np.median(arr)), 3),
            "p95_ms": round(float(np.percentile(arr, 95)), 3),
            "cameras": len(env.spec.cameras),
        }


def demos_per_minute(task: str, episodes: int) -> dict[str, float]:
    with make_env(task, cameras=True) as env, tempfile.TemporaryDirectory() as tmp:
        spec = env.spec
        features = DatasetFeatures(
            state_names=spec.state_names,
            action_names=spec.action_names,
            env_state_names=spec.env_state_names,
            cameras={c.name: (c.height, c.width) for c in spec.cameras},
        )
        frames = 0
        start = time.perf_counter()
        with LeRobotWriter(Path(tmp) / "ds", fps=30, robot_type=spec.robot_type, features=features) as w:
            for seed in range(episodes):
                r = record_episode(env, seed, index=seed)
                frames += r.episode.length
                w.add_episode(r.episode, EpisodeMetadata(seed=seed))
        elapsed = time.perf_counter() - start
    return {
        "episodes_per_minute": round(episodes / elapsed * 60, 2),
        "frames_per_s": round(frames / elapsed, 1),
        "mean_episode_frames": frames / episodes,
        "episodes_measured": episodes,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("results/sim_bench.json"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    result: dict[str, object] = {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "mujoco": mujoco.__version__,
            "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
            # The 2 cores are shared: a high load average here means the timings are pessimistic.
            "loadavg_1min_at_start": round(os.getloadavg()[0], 2),
        },
        "substeps_per_control_step": SUBSTEPS,
        "image_size": [96, 128],
    }
    result["physics_steps_per_s"] = {t: round(physics_steps_per_s(t)) for t in TASKS}
    log.info("physics: %s", result["physics_steps_per_s"])
    result["control_step_no_cameras"] = {t: control_step_ms(t, False) for t in TASKS}
    log.info("control, no cameras: %s", result["control_step_no_cameras"])
    result["control_step_cameras"] = {t: control_step_ms(t, True) for t in TASKS}
    log.info("control, cameras: %s", result["control_step_cameras"])
    result["demos"] = {t: demos_per_minute(t, args.episodes) for t in TASKS}
    log.info("demos: %s", result["demos"])
    result["loadavg_1min_at_end"] = round(os.getloadavg()[0], 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
