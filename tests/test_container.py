"""The service image, run as documented (container/run.sh): health, readiness, depth of a real frame equal
to the host's, a pose job over the mounted drive served by /v1/poses, /docs and /redoc offline, uid 10001,
a read-only root.

Opt-in (it needs podman or docker and the image built with ``make image``): LIDARTOUCH_CONTAINER_TESTS=1.
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(os.environ.get("LIDARTOUCH_CONTAINER_TESTS") != "1",
                                reason="container tests are opt-in: LIDARTOUCH_CONTAINER_TESTS=1 (after make image)")

REPO = Path(__file__).resolve().parents[1]
IMAGE = os.environ.get("IMAGE", "lidartouch:latest")
NAME = "2011_09_26/2011_09_26_drive_0009_sync"


def _engine() -> str:
    found = shutil.which("podman") or shutil.which("docker")
    if found is None:
        pytest.fail("LIDARTOUCH_CONTAINER_TESTS=1 but neither podman nor docker is installed")
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def container(data_root: Path, trained_checkpoint: Path):
    """The service container started by container/run.sh; yields (engine, name, base URL)."""
    import httpx

    engine, name, port = _engine(), f"lidartouch-test-{uuid.uuid4().hex[:8]}", _free_port()
    env = {**os.environ, "ENGINE": engine, "NAME": name, "PORT": str(port), "IMAGE": IMAGE,
           "DATA": str(data_root / "kitti_raw"), "CHECKPOINT": str(trained_checkpoint), "LIDARTOUCH_API_KEYS": ""}
    subprocess.run(["sh", str(REPO / "container" / "run.sh")], env=env, check=True, capture_output=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.5)
        else:
            logs = subprocess.run([engine, "logs", name], capture_output=True, text=True)
            pytest.fail(f"the container did not answer /healthz: {logs.stdout[-2000:]} {logs.stderr[-2000:]}")
        yield engine, name, url
    finally:
        subprocess.run([engine, "rm", "-f", name], capture_output=True)
        subprocess.run([engine, "volume", "rm", "-f", "lidartouch-state"], capture_output=True)


def test_the_container_runs_as_uid_10001_on_a_read_only_root(container) -> None:
    engine, name, _ = container
    uid = subprocess.run([engine, "exec", name, "id", "-u"], capture_output=True, text=True, check=True)
    assert uid.stdout.strip() == "10001"
    outside = subprocess.run([engine, "exec", name, "sh", "-c", "echo x > /opt/venv/x"], capture_output=True, text=True)
    assert outside.returncode != 0 and "Read-only file system" in outside.stderr
    volume = "/var/lib/lidartouch/x"
    inside = subprocess.run([engine, "exec", name, "sh", "-c", f"echo x > {volume} && rm {volume}"],
                            capture_output=True, text=True)
    assert inside.returncode == 0, inside.stderr
    if os.path.basename(engine) == "podman":
        assert subprocess.run([engine, "healthcheck", "run", name], capture_output=True).returncode == 0


def test_the_container_answers_depth_as_the_host_predicts_it(container, real_drive, trained_checkpoint) -> None:
    import httpx

    from api.client.in_process import image_upload, lidar_uploads
    from learn.deploy.inference import DepthPredictor
    from learn.evaluation.evaluate import predict_frame

    _, _, url = container
    assert httpx.get(f"{url}/readyz", timeout=10).status_code == 200
    r = httpx.post(f"{url}/v1/depth", params={"format": "npy"}, timeout=120,
                   files={"image": image_upload(real_drive, 10), **lidar_uploads(real_drive, 10)})
    assert r.status_code == 200, r.text
    got = np.load(io.BytesIO(r.content))
    # As `lidartouch predict` computes it on the host: its default precision, the same as the service's.
    want = predict_frame(DepthPredictor.load(trained_checkpoint, "cpu", "auto"), real_drive, 10)
    assert got.shape == want.shape
    assert np.max(np.abs(got - want) / want) < 1e-3


def test_the_containers_docs_pages_work_offline(container) -> None:
    """/docs and /redoc of the image, in headless Chromium that can reach nothing but the loopback."""
    from browser import rendered_offline

    _, _, url = container
    assert rendered_offline(url + "/docs").count('class="opblock-summary-path"') >= 10
    assert "/v1/depth" in rendered_offline(url + "/redoc")


def test_a_pose_job_over_the_mounted_drive_is_then_served(container) -> None:
    import httpx

    _, _, url = container
    with httpx.Client(base_url=url, timeout=60) as c:
        r = c.post("/v1/pose-jobs", json={"drive": NAME})
        assert r.status_code == 202, r.text
        job = r.json()
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            job = c.get(f"/v1/pose-jobs/{job['id']}").json()
            if job["state"] in ("succeeded", "failed"):
                break
            time.sleep(1)
        assert job["state"] == "succeeded", job
        pose = c.get("/v1/poses", params={"drive": NAME, "target": 10, "source": 11})
        assert pose.status_code == 200 and pose.json()["cached"] and pose.json()["usable"]
