"""The ``rewind`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
modules are imported only when their subcommand runs, so ``rewind --help`` stays fast and the
client install (no torch) can still use the commands it has the packages for.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, one-line help). Add a line here when a subcommand lands.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("rewind.commands.demo", "run the end-to-end demo (what exists so far)"),
    "demos": ("rewind.commands.demos", "record scripted-expert demonstrations as a LeRobot v3.0 dataset"),
    "render-tasks": ("rewind.commands.render_tasks", "render a picture of each simulated task (docs/images)"),
    "import-lerobot": (
        "rewind.commands.import_lerobot",
        "convert a LeRobot ACT pretrained_model/ into a Rewind policy checkpoint",
    ),
    "train": ("rewind.commands.train", "train ACT (CVAE) or ACT-FM on a LeRobot dataset"),
    "rollout": ("rewind.commands.rollout", "roll a plain policy out in sim and record every step"),
    "calibrate": ("rewind.commands.calibrate", "calibrate TIDE thresholds from successful rollouts"),
    "build-db": ("rewind.commands.build_db", "build a checkpoint DB from demonstrations through a policy"),
    "label": ("rewind.commands.label", "label recorded episodes success or failure (or list their labels)"),
    "push": ("rewind.commands.push", "upload a calibration or a checkpoint DB to the admin service"),
    "eval": (
        "rewind.commands.eval",
        "reproduce the paper's tables in sim (detection, success, ablations, timing, report)",
    ),
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the ``selected`` subcommand's module is imported to add its arguments."""
    parser = argparse.ArgumentParser(prog="rewind", description=(__doc__ or "").splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(sp)
            sp.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(selected if selected in COMMANDS else None).parse_args(argv)
    from rewind.policies.spec import CheckpointError

    try:
        return int(args._module.run(args))
    except CheckpointError as exc:
        # A policy directory that does not load is the user's input: say which and why, in one line.
        raise SystemExit(f"rewind {args.command}: {exc}") from None


if __name__ == "__main__":
    sys.exit(main())
