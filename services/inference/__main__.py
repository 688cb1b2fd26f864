"""``python -m services.inference``: serve until SIGTERM/SIGINT (settings: ``REWIND_INFERENCE_*``)."""

from __future__ import annotations

import asyncio
import sys

from rewind.policies.spec import CheckpointError
from services.common.logging import configure_logging
from services.common.server import freeze_startup_objects
from services.inference.server import create_server
from services.inference.settings import InferenceSettings


async def _serve(settings: InferenceSettings) -> None:
    server = create_server(settings)
    await server.start()
    freeze_startup_objects()
    try:
        await server.grpc.serve_until_signal()
    finally:
        for b in server.batchers.values():
            await b.stop()
        server.executor.shutdown(wait=False, cancel_futures=True)


def main() -> None:
    settings = InferenceSettings()
    configure_logging(settings.log_level, json_format=settings.log_json)
    try:
        asyncio.run(_serve(settings))
    except CheckpointError as exc:
        # A policy path that is not a loadable checkpoint is an operator's input error: one line.
        sys.exit(f"inference: cannot load policy: {exc}")


if __name__ == "__main__":
    main()
