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
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(sp)
            sp.set_defaults(_module=module)
        _accept_debug(sp)
    return parser


def _accept_debug(parser: argparse.ArgumentParser) -> None:
    """``--debug`` after the command (and after a nested one, ``rewind eval detection --debug``);
    SUPPRESS keeps ``rewind --debug train`` from being reset by the subcommand's default."""
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for nested in action.choices.values():
                _accept_debug(nested)


def describe(exc: BaseException) -> str | None:
    """The one-line message of a known error (``<path>: <reason>`` where a file is at fault);
    None for anything else (a bug: its traceback is shown)."""
    if isinstance(exc, SystemExit):
        # Commands raise SystemExit("message") for bad flags and inputs they detect themselves.
        return exc.code if isinstance(exc.code, str) else None
    if isinstance(exc, OSError):
        if exc.filename is not None and exc.strerror:
            return f"{exc.filename}: {exc.strerror}"
        return str(exc) or type(exc).__name__
    if isinstance(exc, (ValueError, ImportError)):
        # Library errors about input name their file first (datasets, checkpoints, calibrations).
        return str(exc) or type(exc).__name__
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(selected if selected in COMMANDS else None).parse_args(argv)
    try:
        return int(args._module.run(args))
    except (SystemExit, OSError, ValueError, ImportError) as exc:
        message = describe(exc)
        if message is None or getattr(args, "debug", False):
            raise
        one_line = " ".join(message.splitlines())
        print(f"rewind {args.command}: error: {one_line}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
