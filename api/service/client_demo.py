"""Run a service in a background thread on a free loopback port (for the demo and the tests)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator

import uvicorn

from api.service.app import create_app
from api.service.settings import Settings


@contextlib.contextmanager
def serve_in_background(settings: Settings, log_level: str = "warning", start_timeout_s: float = 60.0
                        ) -> Iterator[str]:
    """Start uvicorn with ``create_app(settings)`` on 127.0.0.1 (a free port) in a thread; yields the
    base URL (``http://127.0.0.1:PORT``) and stops the server gracefully on exit."""
    app = create_app(settings)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level=log_level, lifespan="on", timeout_graceful_shutdown=10))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            thread.join(10)
            sock.close()
            raise RuntimeError(f"the service did not start on 127.0.0.1:{port} (see its log)")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(60)
        sock.close()
