"""``python -m services.safeguard``: serve until SIGTERM/SIGINT (settings: ``REWIND_SAFEGUARD_*``).

With ``REWIND_SAFEGUARD_WORKERS`` > 1 this process supervises that many workers on one port
(`services.safeguard.workers`). Settings that cannot work are refused before anything starts,
with one line on stderr and exit status 2.
"""

from __future__ import annotations

import asyncio
import sys

from pydantic import ValidationError

from services.common.logging import configure_logging
from services.common.server import freeze_startup_objects
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings
from services.safeguard.workers import exit_with_supervisor, run_workers


async def _serve(settings: SafeguardSettings) -> None:
    server = create_server(settings)
    await server.start()
    freeze_startup_objects()
    try:
        await server.grpc.serve_until_signal()
    finally:
        await server.manager.aclose()


def _settings() -> SafeguardSettings:
    try:
        return SafeguardSettings()
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg'].removeprefix('Value error, ')}"
            for e in exc.errors()
        )
        print(f"safeguard: refusing to start: {problems}", file=sys.stderr)  # noqa: T201
        raise SystemExit(2) from None


def main() -> None:
    settings = _settings()
    configure_logging(settings.log_level, json_format=settings.log_json)
    exit_with_supervisor()  # a worker of a supervisor: dies with it (a no-op otherwise)
    if settings.workers > 1:
        raise SystemExit(run_workers(settings))
    asyncio.run(_serve(settings))


if __name__ == "__main__":
    main()
