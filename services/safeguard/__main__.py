"""``python -m services.safeguard``: serve until SIGTERM/SIGINT (settings: ``REWIND_SAFEGUARD_*``)."""

from __future__ import annotations

import asyncio

from services.common.logging import configure_logging
from services.safeguard.server import create_server
from services.safeguard.settings import SafeguardSettings


async def _serve(settings: SafeguardSettings) -> None:
    server = create_server(settings)
    await server.start()
    try:
        await server.grpc.serve_until_signal()
    finally:
        await server.manager.aclose()


def main() -> None:
    settings = SafeguardSettings()
    configure_logging(settings.log_level, json_format=settings.log_json)
    asyncio.run(_serve(settings))


if __name__ == "__main__":
    main()
