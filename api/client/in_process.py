"""The client side of the demo, the load bench and the tests: a service in a background thread on a
free loopback port, and the multipart fields of a frame of a drive on disk."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator

import uvicorn

from api.client.service import Upload, calibration_uploads
from api.service.app import create_app
from api.service.settings import Settings
from geoservice.kitti.drive import Drive


def image_upload(drive: Drive, frame: int) -> Upload:
    """The PNG of ``frame`` as a file field (``image``, ``image_target`` or ``image_source``)."""
    return (f"{frame:010d}.png", drive.image_path(frame).read_bytes(), "image/png")


def lidar_uploads(drive: Drive, frame: int) -> dict[str, Upload]:
    """The ``scan`` of ``frame`` with the drive's calibration (:func:`calibration_uploads`)."""
    return {"scan": (f"{frame:010d}.bin", drive.scan_path(frame).read_bytes(), "application/octet-stream"),
            **calibration_uploads(drive)}


class BackgroundServer:
    """uvicorn with ``create_app(settings)`` on 127.0.0.1 (a free port) in a thread: :meth:`start`
    returns once it answers; :meth:`stop` shuts it down gracefully (from any thread)."""

    def __init__(self, settings: Settings, log_level: str = "warning", start_timeout_s: float = 60.0) -> None:
        self.settings, self.log_level, self.start_timeout_s = settings, log_level, start_timeout_s
        self.url = ""
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    def start(self) -> str:
        app = create_app(self.settings)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        server = uvicorn.Server(uvicorn.Config(app, log_level=self.log_level, lifespan="on",
                                               timeout_graceful_shutdown=10))
        thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name=f"uvicorn-{port}", daemon=True)
        self._server, self._thread, self._sock = server, thread, sock
        thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the service did not start on 127.0.0.1:{port} (see its log)")
            time.sleep(0.02)
        self.url = f"http://127.0.0.1:{port}"
        return self.url

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(60)
        if self._sock is not None:
            self._sock.close()
        self._server = self._thread = self._sock = None


@contextlib.contextmanager
def serve_in_background(settings: Settings, log_level: str = "warning", start_timeout_s: float = 60.0
                        ) -> Iterator[str]:
    """A :class:`BackgroundServer` for the block: yields its base URL (``http://127.0.0.1:PORT``)."""
    server = BackgroundServer(settings, log_level, start_timeout_s)
    try:
        yield server.start()
    finally:
        server.stop()
