"""Scripted-expert success over many seeds per task -> results/sim_experts.json.

    .venv/bin/python -m benchmarks.sim_experts [--episodes 100] [--perturbed]

Without cameras (the experts read privileged state; images do not change what they do).
With --perturbed it also measures success with each task's perturbation active (the expert is
closed-loop and should recover) under ``"<task>/<perturbation>"`` keys.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from rewind.sim.env import TASKS, make_env
from rewind.sim.perturbations import perturbations_for
from rewind.sim.rollout import record_episode

log = logging.getLogger("benchmarks.sim_experts")


def evaluate(task: str, episodes: int, perturbation: str | None) -> dict[str, object]:
    failures: list[int] = []
    lengths: list[int] = []
    start = time.perf_counter()
    with make_env(task, perturbation=perturbation) as env:
        for seed in range(episodes):
            rollout = record_episode(env, seed)
            lengths.append(rollout.episode.length)
            if not rollout.episode.success:
                failures.append(seed)
    elapsed = time.perf_counter() - start
    result = {
        "episodes": episodes,
        "success_rate": (episodes - len(failures)) / episodes,
        "failed_seeds": failures,
        "mean_length_steps": sum(lengths) / len(lengths),
        "max_steps": make_env(task).spec.max_steps,
        "wall_s": round(elapsed, 2),
    }
    log.info("%s%s: %s", task, f"/{perturbation}" if perturbation else "", result)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--perturbed", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("results/sim_experts.json"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    results: dict[str, dict[str, object]] = {}
    for task in TASKS:
        results[task] = evaluate(task, args.episodes, None)
        if args.perturbed:
            for p in perturbations_for(task):
                results[f"{task}/{p}"] = evaluate(task, args.episodes, p)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
