"""Policy inference latency: batch 1, 8 and 32, forward only, 2 threads -> results/policy_bench.json.

Run: ``.venv/bin/python -m benchmarks.policy_bench [--quick]``.

Measured through ``ChunkPolicy.predict_chunks`` (what the inference service calls: validation,
normalization, forward, denormalization, copy-out). Each shipped model under rewind/artifacts
is timed, plus same-configuration cases for the LeRobot ACT reference timings on this machine
(2 threads, batch 1): 3.9 ms state-only d_model 128 / chunk 50 / 4 encoder layers / FFN 3200;
30.7 ms at d_model 512 / chunk 100; 64.7 ms with ResNet18 on one 96x128 camera at d_model 512 /
chunk 100. Target: at most 0.8x of the reference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from rewind.observation import Observation
from rewind.policies import load_policy
from rewind.policies.act_policy import ACTPolicy
from rewind.policies.base import CameraSpec, ChunkPolicy, PolicyKind
from rewind.policies.checkpoint import PolicyMetadata
from rewind.policies.configuration_act import ACTConfig, Backbone
from rewind.policies.modeling_act import ACTModel
from rewind.policies.normalization import Normalization, Stats

ARTIFACTS = Path(__file__).resolve().parents[1] / "rewind" / "artifacts"
OUT = Path(__file__).resolve().parents[1] / "results" / "policy_bench.json"

# name -> (config, LeRobot reference batch-1 ms on this machine)
_BASE = ACTConfig(kind=PolicyKind.ACT_CVAE, state_dim=21, action_dim=7, dim_feedforward=3200, chunk_size=50)
REFERENCE_CASES: dict[str, tuple[ACTConfig, float]] = {
    "ref_state_d128_c50": (_BASE, 3.9),
    "ref_state_d512_c100": (replace(_BASE, d_model=512, chunk_size=100), 30.7),
    "ref_resnet18_d512_c100_96x128": (
        replace(
            _BASE,
            d_model=512,
            chunk_size=100,
            backbone=Backbone.RESNET18,
            cameras=(CameraSpec("top", 96, 128),),
        ),
        64.7,
    ),
}


def _random_policy(cfg: ACTConfig) -> ACTPolicy:
    torch.manual_seed(0)
    ones = np.ones
    norm = Normalization(
        state=Stats(np.zeros(cfg.state_dim, np.float32), ones(cfg.state_dim, np.float32)),
        action=Stats(np.zeros(cfg.action_dim, np.float32), ones(cfg.action_dim, np.float32)),
        environment_state=(
            Stats(
                np.zeros(cfg.environment_state_dim, np.float32), ones(cfg.environment_state_dim, np.float32)
            )
            if cfg.environment_state_dim
            else None
        ),
    )
    meta = PolicyMetadata(
        tuple(f"s{i}" for i in range(cfg.state_dim)),
        tuple(f"a{i}" for i in range(cfg.action_dim)),
        tuple(range(cfg.action_dim)),
        30.0,
    )
    return ACTPolicy(ACTModel(cfg), norm, meta, policy_id="bench", digest="0" * 64)


def _observations(policy: ChunkPolicy, n: int) -> list[Observation]:
    spec = policy.spec
    rng = np.random.default_rng(0)
    return [
        Observation(
            state=rng.normal(size=spec.state_size).astype(np.float32),
            environment_state=(
                rng.normal(size=spec.environment_state_size).astype(np.float32)
                if spec.environment_state_size
                else None
            ),
            images={
                c.name: rng.integers(0, 256, (c.height, c.width, 3), dtype=np.uint8) for c in spec.cameras
            },
        )
        for _ in range(n)
    ]


def _p50_ms(policy: ChunkPolicy, batch: int, budget_s: float, max_iters: int) -> float:
    obs = _observations(policy, batch)
    for _ in range(3):
        policy.predict_chunks(obs)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_iters and (time.perf_counter() - start < budget_s or len(times) < 5):
        t0 = time.perf_counter()
        policy.predict_chunks(obs)
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e3, 3)


def bench(policy: ChunkPolicy, budget_s: float) -> dict[str, float]:
    params = sum(p.numel() for p in policy.model.parameters()) if isinstance(policy, ACTPolicy) else 0
    out: dict[str, float] = {"params": params}
    for b in (1, 8, 32):
        out[f"batch{b}_p50_ms"] = _p50_ms(policy, b, budget_s, 200)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="shorter timing budget per case")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    budget = 1.0 if args.quick else 3.0
    console = Console()
    results: dict[str, dict[str, float]] = {}
    for manifest in sorted(ARTIFACTS.glob("*/*/manifest.json")):
        name = f"{manifest.parent.parent.name}/{manifest.parent.name}"
        results[name] = bench(load_policy(manifest.parent), budget)
        console.print(name, results[name])
    for name, (cfg, ref_ms) in REFERENCE_CASES.items():
        r = bench(_random_policy(cfg), budget)
        r["lerobot_batch1_ms"] = ref_ms
        r["ratio_to_lerobot"] = round(r["batch1_p50_ms"] / ref_ms, 3)
        results[name] = r
        console.print(name, r)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
