"""``rewind demo``: the end-to-end demo, running whatever parts of the system exist.

The full demo (issue "Clients, the local stack and make demo") starts the inference, safeguard and
admin services with the shipped model and runs the sim client with and without Rewind-IL. Until
those parts land, this command checks each one and says plainly which are missing; it never
pretends a missing part ran.
"""

from __future__ import annotations

import argparse
import importlib.util

from rich.console import Console
from rich.table import Table

# (component, module that must exist, what it contributes to the demo)
COMPONENTS: tuple[tuple[str, str, str], ...] = (
    ("wire contract", "rewind.api.v1.safeguard_service_pb2", "gRPC messages and services"),
    ("service bootstrap", "services.common.server", "health, reflection, auth, shutdown"),
    ("core library", "rewind.safeguard", "TIDE, conformal threshold, slots, SafeguardSession"),
    ("simulation", "rewind.sim", "MuJoCo Piper-like tasks and scripted experts"),
    ("policies", "rewind.policies", "ACT / ACT-FM and the shipped default model"),
    ("inference service", "services.inference", "PredictChunk over gRPC"),
    ("safeguard service", "services.safeguard", "Step / Evaluate over gRPC"),
    ("admin service", "services.admin", "checkpoint DBs and calibrations over HTTP"),
    ("sim client", "clients.sim", "streams observations, executes decisions"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=int, default=3, help="episodes per arm of the comparison")


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def run(args: argparse.Namespace) -> int:
    console = Console()
    table = Table(title="Rewind demo: components")
    table.add_column("component")
    table.add_column("status")
    table.add_column("role")
    missing = []
    for name, module, role in COMPONENTS:
        ok = _available(module)
        if not ok:
            missing.append(name)
        table.add_row(name, "[green]present[/]" if ok else "[yellow]not yet built[/]", role)
    console.print(table)
    if missing:
        console.print(
            "The end-to-end demo (services + sim client, with and without Rewind-IL) needs every "
            f"component above; not yet built: {', '.join(missing)}. Nothing was simulated."
        )
    return 0
