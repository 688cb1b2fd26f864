"""LeRobot's ACT timed in its own interpreter, driven by ``benchmarks.policy_bench`` over JSON lines.

Run by the side environment's Python (tools/lerobot_env.sh builds ``.lerobot-venv``; LeRobot needs
Python >= 3.12 and its own torch, so it never shares an interpreter with Rewind):

    .lerobot-venv/bin/python benchmarks/lerobot_peer.py --threads 2

It imports nothing from Rewind. Every request is one JSON object on stdin, every answer one JSON
object on stdout (nothing else is exchanged: no pickle):

    {"op": "hello"}                                   -> {"lerobot": "0.6.1", "torch": "...", "threads": 2}
    {"op": "build", "name": N, "config": {...}}       -> {"params": 123}
    {"op": "time", "name": N, "iters": 3}              -> {"times_ms": [...]}
    {"op": "time", "name": N, "iters": 3, "threads": 1} -> the same on that many threads (then back)
    {"op": "quit"}

``config`` has state_dim, action_dim, environment_state_dim, cameras ([{name, height, width}]),
chunk_size, d_model, n_heads, dim_feedforward, n_encoder_layers, n_decoder_layers,
n_vae_encoder_layers and latent_dim. The policy is LeRobot's ``ACTPolicy`` with random weights
(timing does not depend on their values), a ResNet18 backbone without pretrained weights when
cameras are given, eval mode; one timed call is ``predict_action_chunk`` on a batch of one
observation that is already normalized (LeRobot's pre/post-processors are left out, so the peer
is timed on its network alone), under ``torch.inference_mode``, like Rewind's side.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def build(config: dict[str, Any]) -> tuple[ACTPolicy, dict[str, torch.Tensor]]:
    """LeRobot's ACT at ``config`` and one normalized observation batch (batch 1) for it."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    state_dim, env_dim = int(config["state_dim"]), int(config["environment_state_dim"])
    inputs = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))}
    batch = {"observation.state": torch.from_numpy(rng.normal(size=(1, state_dim)).astype(np.float32))}
    if env_dim:
        inputs["observation.environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(env_dim,))
        batch["observation.environment_state"] = torch.from_numpy(
            rng.normal(size=(1, env_dim)).astype(np.float32)
        )
    for cam in config["cameras"]:
        h, w = int(cam["height"]), int(cam["width"])
        key = f"observation.images.{cam['name']}"
        inputs[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
        batch[key] = torch.from_numpy(rng.normal(size=(1, 3, h, w)).astype(np.float32))
    action_dim, chunk = int(config["action_dim"]), int(config["chunk_size"])
    cfg = ACTConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        device="cpu",
        chunk_size=chunk,
        n_action_steps=chunk,
        vision_backbone="resnet18",
        pretrained_backbone_weights=None,
        dim_model=int(config["d_model"]),
        n_heads=int(config["n_heads"]),
        dim_feedforward=int(config["dim_feedforward"]),
        n_encoder_layers=int(config["n_encoder_layers"]),
        n_decoder_layers=int(config["n_decoder_layers"]),
        n_vae_encoder_layers=int(config["n_vae_encoder_layers"]),
        latent_dim=int(config["latent_dim"]),
    )
    policy = ACTPolicy(cfg)
    policy.eval()
    return policy, batch


def _call(policy: ACTPolicy, batch: dict[str, torch.Tensor]) -> None:
    with torch.inference_mode():
        out = policy.predict_action_chunk(batch)
    out.numpy()


def time_calls(policy: ACTPolicy, batch: dict[str, torch.Tensor], iters: int) -> list[float]:
    """Wall milliseconds of ``iters`` consecutive calls."""
    times: list[float] = []
    for _ in range(iters):
        t0 = time.perf_counter()
        _call(policy, batch)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--threads", type=int, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # Answers go to the original stdout; anything a library prints goes to stderr instead.
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    import lerobot

    models: dict[str, tuple[ACTPolicy, dict[str, torch.Tensor]]] = {}
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            req = json.loads(line)
            op = req["op"]
            if op == "quit":
                break
            if op == "hello":
                ans: dict[str, Any] = {
                    "lerobot": lerobot.__version__,
                    "torch": torch.__version__,
                    "threads": torch.get_num_threads(),
                    "python": sys.version.split()[0],
                    "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                }
            elif op == "build":
                policy, batch = build(req["config"])
                models[str(req["name"])] = (policy, batch)
                for _ in range(3):  # warm-up
                    _call(policy, batch)
                ans = {"params": sum(p.numel() for p in policy.model.parameters())}
            elif op == "time":
                policy, batch = models[str(req["name"])]
                n = int(req.get("threads", args.threads))
                torch.set_num_threads(n)
                try:
                    if n != args.threads:  # a warm-up on this thread count first
                        _call(policy, batch)
                    ans = {"times_ms": time_calls(policy, batch, int(req["iters"]))}
                finally:
                    torch.set_num_threads(args.threads)
            else:
                ans = {"error": f"unknown op {op!r}"}
        except Exception as exc:
            ans = {"error": f"{type(exc).__name__}: {exc}"}
        answers.write(json.dumps(ans) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
