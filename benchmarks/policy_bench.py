"""Policy inference latency against LeRobot's ACT measured in the same run -> results/policy_bench.json.

Run: ``.venv/bin/python -m benchmarks.policy_bench [--quick] [--no-peer] [--only NAME ...]``.

Rewind is timed through ``ChunkPolicy.predict_chunks`` (what the inference service calls:
validation, normalization, forward, denormalization, copy-out) at batch 1 (``rewind_ms``, the
median call), plus batch 8 and 32. LeRobot 0.6.1's ``ACTPolicy`` is timed at the identical
configuration (dims, layers, chunk, cameras and image size, batch 1, thread count) in its own
interpreter (``benchmarks/lerobot_peer.py`` run by the ``.lerobot-venv`` that tools/lerobot_env.sh
builds; JSON lines only) on its network call alone (``predict_action_chunk`` on an already
normalized batch), so the peer is not charged for anything Rewind's figure leaves out. The two
sides alternate every two calls (Rewind first in even rounds, LeRobot first in odd ones), so
both see the same load on a shared machine; the load average is recorded before and after, and
both run with ``OMP_WAIT_POLICY=PASSIVE`` unless the environment says otherwise.
``ratio`` = ``rewind_ms / lerobot_ms``; the target is at most 0.8 everywhere.

Rewind's batch-1 calls run on one thread or on the configured count, whichever its own timing at
load finds faster (``rewind.policies.threads``, what the inference service does;
``rewind_batch1_threads``). LeRobot does not make that choice, so with more than one thread the
peer is also timed on one thread, as many calls again, after all of Rewind's timings
(``lerobot_1thread_ms``), and
``ratio_vs_lerobot_best`` divides by the faster of its two settings: the like-for-like figure.

LeRobot's ACT refuses an input with neither images nor ``environment_state``, so the state
configurations read a 9-value environment state on both sides (the sim's object pose). Without
the side interpreter, or for a model LeRobot has no equivalent of (the flow-matching head, the
small CNN backbone), an entry says ``peer_measured: false`` and why; no constant stands in.
"""

from __future__ import annotations

import os

# Both sides' OpenMP threads sleep instead of spinning while they wait for work (read by libgomp
# when torch loads, so set before the import; the LeRobot side inherits it). On a shared machine a
# spinning thread burns the time slice the thread it waits for needs; the setting is recorded.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import contextlib
import json
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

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
from rewind.policies.threads import probe_observation

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "rewind" / "artifacts"
OUT = ROOT / "results" / "policy_bench.json"
PEER_SCRIPT = ROOT / "benchmarks" / "lerobot_peer.py"
PEER_PYTHON = ROOT / ".lerobot-venv" / "bin" / "python"
TARGET_RATIO = 0.8

# State 21 (the sim arm's positions, velocities, efforts), 9 environment values, 7 actions.
_BASE = ACTConfig(
    kind=PolicyKind.ACT_CVAE,
    state_dim=21,
    action_dim=7,
    environment_state_dim=9,
    dim_feedforward=3200,
    chunk_size=50,
)
REFERENCE_CASES: dict[str, ACTConfig] = {
    "ref_state_d128_c50": _BASE,
    "ref_state_d512_c100": replace(_BASE, d_model=512, chunk_size=100),
    "ref_resnet18_d512_c100_96x128": replace(
        _BASE,
        environment_state_dim=0,
        d_model=512,
        chunk_size=100,
        backbone=Backbone.RESNET18,
        cameras=(CameraSpec("top", 96, 128),),
    ),
}


def peer_config(cfg: ACTConfig) -> dict[str, Any]:
    """The JSON configuration benchmarks/lerobot_peer.py builds LeRobot's ACT from."""
    return {
        "state_dim": cfg.state_dim,
        "action_dim": cfg.action_dim,
        "environment_state_dim": cfg.environment_state_dim,
        "cameras": [{"name": c.name, "height": c.height, "width": c.width} for c in cfg.cameras],
        "chunk_size": cfg.chunk_size,
        "d_model": cfg.d_model,
        "n_heads": cfg.n_heads,
        "dim_feedforward": cfg.dim_feedforward,
        "n_encoder_layers": cfg.n_encoder_layers,
        "n_decoder_layers": cfg.n_decoder_layers,
        "n_vae_encoder_layers": cfg.n_vae_encoder_layers,
        "latent_dim": cfg.latent_dim,
    }


def peer_gap(cfg: ACTConfig) -> str | None:
    """Why LeRobot's ACT has no equivalent of ``cfg``, or None when it has one."""
    if cfg.kind is not PolicyKind.ACT_CVAE:
        return "LeRobot's ACT has no flow-matching head"
    if cfg.backbone is Backbone.SMALL_CNN:
        return "LeRobot's ACT has no small-CNN backbone (torchvision ResNets only)"
    if not cfg.cameras and not cfg.environment_state_dim:
        return "LeRobot's ACT refuses state-only input without an image or environment_state"
    return None


class PeerError(RuntimeError):
    """The LeRobot side interpreter could not be started or answered with an error."""


class LeRobotPeer:
    """The side interpreter running benchmarks/lerobot_peer.py; one JSON object per line each way."""

    def __init__(self, python: Path, threads: int) -> None:
        if not python.exists():
            raise PeerError(f"no LeRobot interpreter at {python} (build it with tools/lerobot_env.sh)")
        self._proc = subprocess.Popen(
            [str(python), str(PEER_SCRIPT), "--threads", str(threads)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            cwd=ROOT,
        )
        self.info = self.ask({"op": "hello"})

    def ask(self, request: dict[str, Any]) -> dict[str, Any]:
        assert self._proc.stdin is not None
        assert self._proc.stdout is not None
        try:
            self._proc.stdin.write(json.dumps(request) + "\n")
            self._proc.stdin.flush()
            line = self._proc.stdout.readline()
        except OSError as exc:
            raise PeerError(f"LeRobot peer died: {exc}") from exc
        if not line:
            raise PeerError(f"LeRobot peer exited (status {self._proc.poll()})")
        answer: dict[str, Any] = json.loads(line)
        if "error" in answer:
            raise PeerError(f"LeRobot peer: {answer['error']}")
        return answer

    def close(self) -> None:
        if self._proc.poll() is None:
            with contextlib.suppress(PeerError):
                self.ask({"op": "quit"})
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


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


def _time_ms(policy: ChunkPolicy, obs: list[Observation], iters: int) -> list[float]:
    """Wall milliseconds of ``iters`` consecutive calls."""
    times: list[float] = []
    for _ in range(iters):
        t0 = time.perf_counter()
        policy.predict_chunks(obs)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _time_budget_ms(policy: ChunkPolicy, obs: list[Observation], budget_s: float) -> list[float]:
    """At least 3 calls, then more until ``budget_s`` has passed (at most 200)."""
    start = time.perf_counter()
    times = _time_ms(policy, obs, 3)
    while len(times) < 200 and time.perf_counter() - start < budget_s:
        times += _time_ms(policy, obs, 1)
    return times


@dataclass(frozen=True, slots=True)
class Timing:
    """Batch 1: rounds of ``calls`` Rewind calls and ``calls`` LeRobot calls, the side going first
    alternating, for at least ``min_rounds`` and until ``case_s`` seconds have passed (at most
    ``max_rounds``); batch 8 and 32: Rewind alone for ``batched_s`` each."""

    case_s: float
    min_rounds: int
    max_rounds: int
    batched_s: float
    calls: int = 2


def _stats(times: list[float]) -> dict[str, float]:
    q = np.percentile(times, [50, 90])
    return {"p50": round(float(q[0]), 3), "p90": round(float(q[1]), 3), "n": len(times)}


def bench_case(
    name: str, policy: ChunkPolicy, cfg: ACTConfig | None, peer: LeRobotPeer | None, peer_why: str | None,
    timing: Timing,
) -> dict[str, Any]:  # fmt: skip
    """One configuration: batch 1 interleaved with the peer, then Rewind alone at batch 8 and 32."""
    out: dict[str, Any] = {}
    if cfg is not None:
        out["config"] = cfg.to_json()
    if isinstance(policy, ACTPolicy):
        out["params"] = sum(p.numel() for p in policy.model.parameters())
    gap = peer_gap(cfg) if cfg is not None else "not an ACT configuration"
    why = gap or peer_why
    if why is None and peer is not None and cfg is not None:
        try:
            out["lerobot_params"] = peer.ask({"op": "build", "name": name, "config": peer_config(cfg)})[
                "params"
            ]
        except PeerError as exc:
            why = str(exc)
    obs1 = _observations(policy, 1)
    # As the inference service does at load: batch-1 calls on one thread or on the process's
    # count, whichever its own timing finds faster (rewind.policies.threads).
    chosen = policy.tune_threads(probe_observation(policy.spec))
    out["rewind_batch1_threads"] = chosen or torch.get_num_threads()
    _time_ms(policy, obs1, 3)  # warm-up
    ours: list[float] = []
    theirs: list[float] = []
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    r = 0
    while r < timing.max_rounds and (r < timing.min_rounds or time.perf_counter() - start < timing.case_s):
        sides = ("rewind", "lerobot") if r % 2 == 0 else ("lerobot", "rewind")
        for side in sides:
            if side == "rewind":
                ours += _time_ms(policy, obs1, timing.calls)
            elif why is None and peer is not None:
                try:
                    theirs += peer.ask({"op": "time", "name": name, "iters": timing.calls})["times_ms"]
                except PeerError as exc:
                    why, theirs = str(exc), []
        r += 1
    out["loadavg_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    mine = _stats(ours)
    out["rewind_ms"] = mine["p50"]
    out["rewind_p90_ms"] = mine["p90"]
    out["rewind_calls"] = mine["n"]
    if why is None and theirs:
        peer_stats = _stats(theirs)
        out["lerobot_ms"] = peer_stats["p50"]
        out["lerobot_p90_ms"] = peer_stats["p90"]
        out["lerobot_calls"] = peer_stats["n"]
        out["ratio"] = round(mine["p50"] / peer_stats["p50"], 3)
        out["peer_measured"] = True
    else:
        out["peer_measured"] = False
        out["peer_not_measured_because"] = why or "the peer returned no timings"
    for b in (8, 32):
        obs = _observations(policy, b)
        out[f"batch{b}_p50_ms"] = _stats(_time_budget_ms(policy, obs, timing.batched_s))["p50"]
    if "lerobot_ms" in out and peer is not None and torch.get_num_threads() > 1:
        # Last, after every Rewind timing: interleaved with Rewind's calls, the peer's switches to
        # one thread and back slowed the Rewind calls that followed (d512: 21 against 15 ms), a
        # load the peer's own figure would not share.
        try:
            theirs_1 = peer.ask({"op": "time", "name": name, "iters": out["lerobot_calls"], "threads": 1})[
                "times_ms"
            ]
        except PeerError:
            theirs_1 = []
        if theirs_1:
            one = _stats(theirs_1)
            out["lerobot_1thread_ms"] = one["p50"]
            # against the peer's faster thread setting (the peer does not choose one itself)
            out["ratio_vs_lerobot_best"] = round(out["rewind_ms"] / min(out["lerobot_ms"], one["p50"]), 3)
    return out


def _shipped() -> list[tuple[str, Path]]:
    return [
        (f"{m.parent.parent.name}/{m.parent.name}", m.parent)
        for m in sorted(ARTIFACTS.glob("*/*/manifest.json"))
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "--quick", action="store_true", help="about a second per configuration (for a smoke test)"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--no-peer", action="store_true", help="do not start LeRobot (entries say so)")
    parser.add_argument("--lerobot-python", type=Path, default=PEER_PYTHON, help="the side venv's python")
    parser.add_argument("--only", nargs="+", default=None, metavar="NAME", help="these configurations only")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    timing = (
        Timing(case_s=1.0, min_rounds=3, max_rounds=50, batched_s=0.2)
        if args.quick
        else Timing(case_s=10.0, min_rounds=15, max_rounds=400, batched_s=1.0)
    )
    console = Console(stderr=True)

    peer: LeRobotPeer | None = None
    peer_why: str | None = None
    if args.no_peer:
        peer_why = "run with --no-peer"
    else:
        try:
            peer = LeRobotPeer(args.lerobot_python, args.threads)
        except PeerError as exc:
            peer_why = str(exc)
    meta: dict[str, Any] = {
        "command": " ".join(["python -m benchmarks.policy_bench", *(sys.argv[1:] if argv is None else argv)]),
        "threads": {"rewind": torch.get_num_threads(), "lerobot": peer.info["threads"] if peer else None},
        "omp_wait_policy": {
            "rewind": os.environ.get("OMP_WAIT_POLICY"),
            "lerobot": peer.info.get("omp_wait_policy") if peer else None,
        },
        "batch": 1,
        "torch": torch.__version__,
        "lerobot": peer.info["lerobot"] if peer else None,
        "lerobot_torch": peer.info["torch"] if peer else None,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": [round(x, 2) for x in os.getloadavg()],
        "target_ratio": TARGET_RATIO,
        "timing": {
            "case_s": timing.case_s,
            "min_rounds": timing.min_rounds,
            "calls_per_side_per_round": timing.calls,
        },
        "peer_available": peer is not None,
    }
    if peer is None:
        meta["peer_not_measured_because"] = peer_why
    cases: list[tuple[str, ChunkPolicy, ACTConfig | None]] = []
    for name, path in _shipped():
        if args.only is None or name in args.only:
            policy = load_policy(path)
            cases.append((name, policy, policy.model.cfg if isinstance(policy, ACTPolicy) else None))
    for name, cfg in REFERENCE_CASES.items():
        if args.only is None or name in args.only:
            cases.append((name, _random_policy(cfg), cfg))
    if args.only is not None:
        unknown = set(args.only) - {c[0] for c in cases}
        if unknown:
            console.print(f"policy_bench: unknown configuration(s) {sorted(unknown)}")
            return 2
    results: dict[str, dict[str, Any]] = {}
    try:
        for name, policy, cfg in cases:
            results[name] = bench_case(name, policy, cfg, peer, peer_why, timing)
            r = results[name]
            console.print(
                f"{name}: rewind {r['rewind_ms']} ms"
                + (f", lerobot {r['lerobot_ms']} ms, ratio {r['ratio']}" if r["peer_measured"] else "")
                + (
                    f" (lerobot on 1 thread {r['lerobot_1thread_ms']} ms)"
                    if "lerobot_1thread_ms" in r
                    else ""
                )
            )
    finally:
        if peer is not None:
            peer.close()
    meta["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    measured = [r["ratio"] for r in results.values() if r["peer_measured"]]
    meta["max_ratio"] = max(measured) if measured else None
    meta["all_within_target"] = bool(measured) and max(measured) <= TARGET_RATIO
    best = [r["ratio_vs_lerobot_best"] for r in results.values() if "ratio_vs_lerobot_best" in r]
    meta["max_ratio_vs_lerobot_best"] = max(best) if best else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "configurations": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
