"""Argument types shared by the subcommands: values checked while parsing, with the flag's name
in the error (argparse prints ``rewind <cmd>: error: argument --task: ...`` and exits 2)."""

from __future__ import annotations

import argparse


def sim_task(value: str) -> str:
    """``--task``: one of the simulated tasks (imports the sim only when the flag is given)."""
    from rewind.sim.env import TASKS

    if value not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {value!r}; choose from {', '.join(TASKS)}")
    return value
