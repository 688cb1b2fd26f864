"""``rewind demo``: the end-to-end demo on this machine, no Docker and no Redis needed.

Starts the inference, safeguard and admin services as local processes with the shipped default
model, checkpoint DB and calibration (embedded in-memory session store), then runs the MuJoCo
sim client on ``pick_place`` with perturbations twice: once with the safeguard deciding
(Rewind-IL) and once with it only watching (plain ACT). Prints the comparison, writes a report
(markdown + PNG traces) and shuts every process down, also on Ctrl-C.
"""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from rich.console import Console
from rich.table import Table

from rewind.commands.localstack import (
    ARTIFACTS,
    ServiceProcess,
    free_port,
    stage_artifacts,
    wait_grpc_serving,
    wait_http_ok,
)
from rewind.commands.options import sim_task


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", type=sim_task, default="pick_place")
    parser.add_argument("--policy", default="act", help="shipped policy under rewind/artifacts/<task>/")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per arm of the comparison")
    parser.add_argument("--seed", type=int, default=7004, help="seed of the first episode (then +1 each)")
    parser.add_argument("--perturbation", default="knock_cube", help="'none' for undisturbed episodes")
    parser.add_argument(
        "--calibration",
        default="calibration/detectors.json",
        help="calibration file relative to the shipped policy directory",
    )
    parser.add_argument(
        "--checkpoint-db",
        default="recovery_db",
        help="checkpoint DB directory relative to the shipped policy directory (or absolute)",
    )
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/demo-<time>)")
    parser.add_argument("--as-fast-as-possible", action="store_true", help="no 30 Hz real-time pacing")


def run(args: argparse.Namespace) -> int:
    console = Console()
    policy_dir = ARTIFACTS / args.task / args.policy
    if not (policy_dir / "model.safetensors").is_file():
        raise SystemExit(f"{policy_dir}: no shipped model (make artifacts builds them)")
    for label, rel in (("calibration", args.calibration), ("checkpoint DB", args.checkpoint_db)):
        if not (policy_dir / rel).exists():
            raise SystemExit(
                f"{policy_dir}: ships no {label} {rel!r} (the product default's artifacts: "
                f"`rewind build-db --keyframes recovery` and `rewind eval suite`; or pass "
                f"--calibration calibration/smoothed/pooled.json --checkpoint-db checkpoint_db)"
            )
    out: Path = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    name = f"{args.task}-{args.policy}"
    stage_artifacts(policy_dir, out / "artifacts", name, args.calibration, args.checkpoint_db)
    token = secrets.token_urlsafe(24)  # the demo exercises auth end to end
    ports = {k: free_port() for k in ("inference", "safeguard", "admin")}
    inference_addr = f"127.0.0.1:{ports['inference']}"
    safeguard_addr = f"127.0.0.1:{ports['safeguard']}"
    perturbation = None if args.perturbation == "none" else args.perturbation

    with ExitStack() as stack:
        procs: list[ServiceProcess] = []

        def start(name_: str, module: str, env: dict[str, str]) -> ServiceProcess:
            p = ServiceProcess(name_, module, env, logs)
            procs.append(p)
            stack.callback(p.stop)
            return p

        try:
            with console.status("starting inference, safeguard and admin ..."):
                inf = start("inference", "services.inference", {
                    "REWIND_INFERENCE_PORT": str(ports["inference"]),
                    "REWIND_INFERENCE_POLICIES": str(policy_dir),
                    "REWIND_INFERENCE_AUTH_TOKEN": token,
                    # One intra-op thread: on a small machine shared with the safeguard and the sim,
                    # more threads oversubscribe the cores and a 5 ms forward pass takes 200+ ms.
                    "REWIND_INFERENCE_TORCH_THREADS": "1",
                })  # fmt: skip
                sg = start("safeguard", "services.safeguard", {
                    "REWIND_SAFEGUARD_PORT": str(ports["safeguard"]),
                    "REWIND_SAFEGUARD_INFERENCE_TARGET": inference_addr,
                    "REWIND_SAFEGUARD_INFERENCE_TOKEN": token,
                    "REWIND_SAFEGUARD_ARTIFACTS_DIR": str(out / "artifacts"),
                    "REWIND_SAFEGUARD_AUTH_TOKEN": token,
                })  # fmt: skip
                adm = start("admin", "services.admin", {
                    "REWIND_ADMIN_PORT": str(ports["admin"]),
                    "REWIND_ADMIN_DATA_DIR": str(out / "admin"),
                    "REWIND_ADMIN_AUTH_TOKEN": token,
                })  # fmt: skip
                wait_grpc_serving(inf, inference_addr, 120)
                wait_grpc_serving(sg, safeguard_addr, 60)
                wait_http_ok(adm, f"http://127.0.0.1:{ports['admin']}/healthz", 60)
            console.print(
                f"services up: inference {inference_addr}, safeguard {safeguard_addr}, "
                f"admin http://127.0.0.1:{ports['admin']} (logs in {logs})"
            )
            runs = []
            for label, monitor in (("Rewind-IL", False), ("plain ACT (monitor only)", True)):
                run_dir = out / ("guard" if not monitor else "monitor")
                cmd = [
                    sys.executable, "-m", "clients.sim", "--safeguard", safeguard_addr,
                    "--task", args.task, "--episodes", str(args.episodes), "--seed", str(args.seed),
                    "--checkpoint-db", name, "--calibration", name, "--out", str(run_dir),
                    "--robot-id", f"demo-{'monitor' if monitor else 'guard'}",
                ]  # fmt: skip
                if perturbation:
                    cmd += ["--perturbation", perturbation]
                if monitor:
                    cmd.append("--monitor")
                if args.as_fast_as_possible:
                    cmd.append("--as-fast-as-possible")
                console.rule(label)
                rc = subprocess.run(cmd, env={**os.environ, "REWIND_TOKEN": token}, check=False).returncode
                if rc != 0:
                    console.print(f"[red]sim client failed ({rc})[/]")
                    return rc
                runs.append((label, run_dir))
        except KeyboardInterrupt:
            console.print("interrupted: stopping the services")
            return 130

    from rewind.eval.report import write_demo_report
    from rewind.templates import CheckpointDB

    slots = CheckpointDB.load(policy_dir / args.checkpoint_db).slot_names
    summaries, report = write_demo_report(runs, out / "report", slot_names=tuple(slots))
    table = Table(title=f"{args.task}, perturbation: {perturbation or 'none'}")
    for col in ("run", "success", "alarms", "respawns", "holds", "tick p50 ms", "tick p99 ms"):
        table.add_column(col)
    for s in summaries:
        table.add_row(
            s.label, f"{s.successes}/{s.episodes}", str(s.alarms), str(s.respawns), str(s.holds),
            f"{s.tick_p50_ms:.2f}", f"{s.tick_p99_ms:.2f}",
        )  # fmt: skip
    console.print(table)
    console.print(f"report: {report}")
    return 0
