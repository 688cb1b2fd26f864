"""``python -m services.admin``: serve the admin API with uvicorn (settings: ``REWIND_ADMIN_*``)."""

from __future__ import annotations

import uvicorn

from services.admin.app import create_app
from services.admin.settings import AdminSettings
from services.common.logging import configure_logging


def main() -> None:
    settings = AdminSettings()
    configure_logging(settings.log_level, json_format=settings.log_json)
    # Live views hold server-sent-event streams open: a stop waits for them only briefly.
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        timeout_graceful_shutdown=5,
    )


if __name__ == "__main__":
    main()
