"""The admin app served by a real uvicorn on port 0, in a thread, for the admin tests."""

from __future__ import annotations

import threading

import uvicorn

from services.admin.app import create_app
from services.admin.settings import AdminSettings
from services.safeguard.store import SessionStore


class AdminServer:
    def __init__(self, settings: AdminSettings, *, session_store: SessionStore | None = None) -> None:
        config = uvicorn.Config(
            create_app(settings, session_store=session_store),
            host="127.0.0.1",
            port=0,
            log_config=None,
            lifespan="on",
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        while not self.server.started:  # wait on the condition, bounded by pytest-timeout
            if not self.thread.is_alive():
                raise RuntimeError("admin server failed to start")
            self.thread.join(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
