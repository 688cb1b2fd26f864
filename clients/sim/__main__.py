"""``python -m clients.sim``: run sim episodes against a safeguard service.

Real-time pacing at the task's control rate by default (``--as-fast-as-possible`` for
evaluation); a live status line per step; per-episode records and a summary under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from clients.sim.link import LinkError, SafeguardLink, SessionRefs
from clients.sim.runner import EpisodeRecord, RunOptions, run_episode
from rewind.api.v1 import types_pb2
from rewind.sim import TASKS, make_env

_KIND_NAMES = {1: "act", 2: "RESPAWN", 3: "HOLD"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m clients.sim", description=__doc__.splitlines()[0] if __doc__ else ""
    )
    p.add_argument("--safeguard", default=os.environ.get("REWIND_SAFEGUARD_TARGET", "127.0.0.1:50052"))
    p.add_argument(
        "--token-env", default="REWIND_TOKEN", help="environment variable holding the bearer token"
    )
    p.add_argument("--task", default="pick_place", choices=TASKS)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=1000, help="seed of the first episode (then +1 each)")
    p.add_argument("--perturbation", default=None, help="a perturbation of the task (see rewind.sim)")
    p.add_argument("--monitor", action="store_true", help="only watch: the safeguard never respawns")
    p.add_argument("--robot-id", default="sim-0")
    p.add_argument("--policy-id", default="")
    p.add_argument("--checkpoint-db", default="")
    p.add_argument("--calibration", default="")
    p.add_argument("--cameras", action="store_true", help="render and send camera images")
    p.add_argument("--deadline-ms", type=int, default=30)
    p.add_argument("--as-fast-as-possible", action="store_true", help="no real-time pacing")
    p.add_argument(
        "--out", type=Path, default=None, help="directory for per-episode records and summary.json"
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def _status(record: EpisodeRecord, episode: int, total: int) -> Table:
    t = Table(show_header=True, header_style="bold")
    for col in ("episode", "step", "decision", "tide", "threshold", "alarms", "respawns", "phase"):
        t.add_column(col)
    kind = _KIND_NAMES.get(record.kinds[-1], "?") if record.kinds else "-"
    tide = record.tide[-1] if record.tide else float("nan")
    thr = record.threshold[-1] if record.threshold else float("nan")
    t.add_row(
        f"{episode + 1}/{total}",
        str(record.steps),
        kind,
        f"{tide:.4g}",
        f"{thr:.4g}",
        str(record.alarms),
        str(record.respawns),
        str(record.phases[-1] if record.phases else "-"),
    )
    return t


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except (LinkError, ValueError, OSError) as exc:  # the service, the task options, --out
        if args.debug:
            raise
        sys.stderr.write(f"python -m clients.sim: error: {' '.join(str(exc).splitlines())}\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    console = Console(stderr=True, quiet=args.quiet)
    link = SafeguardLink(args.safeguard, token=os.environ.get(args.token_env) or None)
    env = make_env(args.task, cameras=args.cameras, perturbation=args.perturbation)
    refs = SessionRefs(
        robot_id=args.robot_id,
        policy_id=args.policy_id,
        checkpoint_db=args.checkpoint_db,
        calibration=args.calibration,
        guard=not args.monitor,
    )
    options = RunOptions(realtime=not args.as_fast_as_possible, deadline_ms=args.deadline_ms)
    summaries = []
    try:
        with Live(console=console, refresh_per_second=8, transient=True) as live:
            for ep in range(args.episodes):
                seed = args.seed + ep
                link.open(refs)

                def show(rec: EpisodeRecord, _d: types_pb2.Decision | None, ep: int = ep) -> None:
                    if rec.steps % 5 == 0:
                        live.update(_status(rec, ep, args.episodes))

                try:
                    record = run_episode(env, link, seed, guard=refs.guard, options=options, on_step=show)
                finally:
                    link.close()
                summary = record.summary()
                summaries.append(summary)
                if args.out is not None:
                    record.save(args.out, f"episode_{seed:06d}")
                console.print(
                    f"episode {ep + 1}/{args.episodes} seed={seed} success={record.success} "
                    f"steps={record.steps} alarms={record.alarms} respawns={record.respawns} holds={record.holds}"
                )
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130
    finally:
        env.close()
        link.shutdown()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(
            json.dumps({"task": args.task, "episodes": summaries}, indent=2)
        )
    n_ok = sum(1 for s in summaries if s["success"])
    console.print(f"success {n_ok}/{len(summaries)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
