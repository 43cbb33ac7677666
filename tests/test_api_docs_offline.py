"""The service's /docs (Swagger UI) and /redoc pages in a real headless Chromium with no network: every
host but the loopback is unresolvable, so a page that loads its script from a CDN renders nothing
(FastAPI's default, shown by the control below) and the service's must render its endpoints."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest
import uvicorn
from browser import rendered_offline
from fastapi import FastAPI

from api.client.in_process import serve_in_background
from api.service.settings import Settings


@pytest.fixture(scope="module")
def service(data_root: Path, tmp_path_factory):
    settings = Settings(data_root=data_root, pose_cache=tmp_path_factory.mktemp("docs") / "poses.sqlite")
    with serve_in_background(settings) as url:
        yield url


def test_swagger_ui_lists_the_endpoints_offline(service: str) -> None:
    dom = rendered_offline(service + "/docs")
    paths = dom.count('class="opblock-summary-path"')
    assert "/v1/depth" in dom and paths >= 10, f"{paths} operations rendered"


def test_redoc_lists_the_endpoints_offline(service: str) -> None:
    dom = rendered_offline(service + "/redoc")
    assert "/v1/depth" in dom and "/v1/poses" in dom


@pytest.fixture(scope="module")
def cdn_app():
    """FastAPI's default docs (scripts from a CDN) for one endpoint, on a free loopback port."""
    app = FastAPI()

    @app.get("/v1/depth")
    def depth() -> dict:
        return {}

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    server.should_exit = True
    thread.join(10)


def test_the_check_sees_a_cdn_page_fail_offline(cdn_app: str) -> None:
    """The control: the same browser and network rules leave FastAPI's CDN-loaded pages blank."""
    assert "/v1/depth" not in rendered_offline(cdn_app + "/docs")
    assert "/v1/depth" not in rendered_offline(cdn_app + "/redoc")
