"""Admission control against a real uvicorn: bounded queues per kind of work, 503 with Retry-After,
deadlines that keep a request from compute, clients that retry a bounded number of times.

The model (or the pose lookup) is held busy by a gate the test opens, so which request waits, which
is refused and which never computes is decided by the queue's rules, not by timing.
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import anyio
import httpx
import pytest

from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.client.poses import HttpPoseSource
from api.client.retry import RetryPolicy
from api.client.service import ServiceBusy, ServiceClient
from api.service.settings import Settings
from api.service.traffic.admission import Gate, Overloaded
from geoservice.errors import DataError

FAST = RetryPolicy(retries=2, max_wait_s=0.05, jitter=0.5)


@pytest.fixture(scope="module")
def frame(real_drive) -> dict:
    return {"image": image_upload(real_drive, 10), **lidar_uploads(real_drive, 10)}


class Held:
    """Replaces ``owner.name`` (a method) by one that counts its calls and, while the gate is closed,
    waits for it to open."""

    def __init__(self, monkeypatch, owner, name: str) -> None:
        self.calls = 0
        self.busy, self.open = threading.Event(), threading.Event()
        real = getattr(owner, name)

        def held(*args, **kwargs):
            self.calls += 1
            self.busy.set()
            assert self.open.wait(60), "the test never opened the gate"
            return real(*args, **kwargs)

        monkeypatch.setattr(owner, name, held)


def _metric(client: httpx.Client, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(f"{name}{{{want}}}"):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def _until(predicate, what: str) -> None:
    deadline = time.monotonic() + 60
    while not predicate():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.02)


@contextlib.contextmanager
def _posting(client: httpx.Client, n: int, files: dict, **kwargs):
    """``n`` depth requests in threads; yields their answers (filled as they come)."""
    answers: list[httpx.Response] = []
    threads = [threading.Thread(target=lambda: answers.append(client.post("/v1/depth", files=files, **kwargs)))
               for _ in range(n)]
    for t in threads:
        t.start()
    try:
        yield answers
    finally:
        for t in threads:
            t.join(120)


def test_a_full_depth_queue_answers_503_with_retry_after_and_other_kinds_still_compute(
        trained_checkpoint: Path, frame: dict, monkeypatch) -> None:
    from learn.deploy.inference import DepthPredictor

    model = Held(monkeypatch, DepthPredictor, "predict")
    settings = Settings(checkpoint=trained_checkpoint, depth_concurrency=1, depth_queue=1, compute_threads=1)
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=120) as client:
        with _posting(client, 2, frame) as answers:
            assert model.busy.wait(60)
            _until(lambda: _metric(client, "lidartouch_queue_depth", kind="depth") == 1, "one depth request queued")
            r = client.post("/v1/depth", files=frame)
            assert r.status_code == 503 and int(r.headers["Retry-After"]) >= 1
            assert "queue is full" in r.json()["detail"] and "\n" not in r.json()["detail"]
            ready = client.get("/readyz")
            assert ready.status_code == 503 and "full" in ready.json()["checks"]["depth_queue"]
            assert client.get("/healthz").status_code == 200
            # the geometry kinds have their own queues: they compute while depth is full
            sparse = client.post("/v1/sparse-depth", files={k: frame[k] for k in ("scan", "calib", "calib_velo")})
            assert sparse.status_code == 200, sparse.text
            assert not answers
            model.open.set()
        assert sorted(a.status_code for a in answers) == [200, 200]
        assert model.calls == 2                      # the refused request never reached the model
        assert _metric(client, "lidartouch_rejected_total", kind="depth", reason="queue_full") == 1
        assert client.get("/readyz").status_code == 200
        assert client.post("/v1/depth", files=frame).status_code == 200   # serves normally right after


def test_a_request_past_its_deadline_leaves_the_queue_uncomputed(trained_checkpoint: Path, frame: dict,
                                                                  monkeypatch) -> None:
    from learn.deploy.inference import DepthPredictor

    model = Held(monkeypatch, DepthPredictor, "predict")
    with serve_in_background(Settings(checkpoint=trained_checkpoint, depth_concurrency=1)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        with _posting(client, 1, frame) as answers:
            assert model.busy.wait(60)
            late = client.post("/v1/depth", files=frame, headers={"X-Request-Timeout": "0.3"})
            assert late.status_code == 503 and "deadline" in late.json()["detail"]
            assert int(late.headers["Retry-After"]) >= 1
            bad = client.post("/v1/depth", files=frame, headers={"X-Request-Timeout": "soon"})
            assert bad.status_code == 422 and "request-timeout" in bad.json()["detail"].lower()
            model.open.set()
        assert [a.status_code for a in answers] == [200]
        assert model.calls == 1                      # the late request's compute never started
        assert _metric(client, "lidartouch_rejected_total", kind="depth", reason="deadline") == 1


def test_a_model_that_needs_lidar_refuses_an_image_alone_before_decoding_it(trained_checkpoint: Path) -> None:
    with serve_in_background(Settings(checkpoint=trained_checkpoint)) as url, \
            httpx.Client(base_url=url, timeout=120) as client:
        r = client.post("/v1/depth", files={"image": ("x.png", b"not an image at all", "image/png")})
        assert r.status_code == 422 and "needs LiDAR" in r.json()["detail"]   # not "image: cannot decode"


def test_the_client_retries_503_then_gives_up_in_one_line_and_the_pose_source_too(
        trained_checkpoint: Path, frame: dict, real_pose_cache: Path, data_root: Path, monkeypatch) -> None:
    from api.service.pose_lookup import PoseLookup
    from learn.deploy.inference import DepthPredictor

    model = Held(monkeypatch, DepthPredictor, "predict")
    lookup = Held(monkeypatch, PoseLookup, "lookup")
    settings = Settings(checkpoint=trained_checkpoint, depth_concurrency=1, depth_queue=0, compute_threads=1,
                        pose_queue=0, pose_cache=real_pose_cache, data_root=data_root)
    drive = "2011_09_26/2011_09_26_drive_0009_sync"
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=120) as client:
        with _posting(client, 1, frame) as answers:
            assert model.busy.wait(60)
            with ServiceClient(url, policy=FAST, seed=0) as svc, pytest.raises(ServiceBusy) as busy:
                svc.depth(frame)
            assert svc.retried == 2 and "503 after 2 retries" in str(busy.value) and "\n" not in str(busy.value)
            # the same client gets its depth once the queue has room within its retries
            threading.Timer(0.2, model.open.set).start()
            with ServiceClient(url, policy=RetryPolicy(retries=50, max_wait_s=0.05), seed=0) as svc:
                depth = svc.depth(frame)
            assert depth.shape == (375, 1242) and svc.retried >= 1
        assert [a.status_code for a in answers] == [200]
        pose = threading.Thread(target=lambda: client.get("/v1/poses", params={"drive": drive, "target": 5,
                                                                                "source": 6}))
        pose.start()
        try:
            assert lookup.busy.wait(60)
            source = HttpPoseSource(url, overload=RetryPolicy(retries=1, max_wait_s=0.05))
            with pytest.raises(DataError) as err:
                source.get(drive, 7, 8)
            assert "503 after 1 retries" in str(err.value) and "\n" not in str(err.value)
        finally:
            lookup.open.set()
            pose.join(60)
        assert HttpPoseSource(url).get(drive, 7, 8).usable


def test_a_gate_refuses_past_its_queue_and_times_out_waiters() -> None:
    async def main() -> None:
        gate = Gate("depth", concurrency=1, queue=1)
        entered = anyio.Event()
        leave = anyio.Event()
        outcomes: list[str] = []

        async def holder() -> None:
            async with gate.slot(10.0):
                entered.set()
                await leave.wait()

        async def waiter(deadline: float) -> None:
            try:
                async with gate.slot(deadline):
                    outcomes.append("computed")
            except Overloaded as exc:
                outcomes.append(f"{exc.status_code}: {exc.detail}")

        async with anyio.create_task_group() as tg:
            tg.start_soon(holder)
            await entered.wait()
            tg.start_soon(waiter, 0.05)           # queued, then past its deadline
            await anyio.sleep(0.01)
            assert gate.waiting == 1 and gate.full
            await waiter(10.0)                    # refused at once: one running, one waiting
            await anyio.sleep(0.2)
            assert gate.waiting == 0 and not gate.full
            tg.start_soon(waiter, 10.0)           # queued, computed when the holder leaves
            await anyio.sleep(0.01)
            leave.set()
        assert outcomes[0].startswith("503") and "full" in outcomes[0]
        assert outcomes[1].startswith("503") and "deadline" in outcomes[1]
        assert outcomes[2] == "computed"
        gate.service_s = 0.5
        assert gate.retry_after() == 1 and (gate.running, gate.waiting) == (0, 0)

    anyio.run(main)


def test_the_retry_policy_honours_retry_after_with_bounded_jitter() -> None:
    import random

    policy = RetryPolicy(retries=3, max_wait_s=5.0, jitter=0.5)
    waits = [policy.wait_s("2", random.Random(s)) for s in range(50)]
    assert all(2.0 <= w <= 3.0 for w in waits) and len(set(waits)) > 40   # spread: clients do not return together
    assert all(5.0 <= policy.wait_s("3600", random.Random(s)) <= 7.5 for s in range(10))   # capped
    assert 1.0 <= policy.wait_s(None) <= 1.5 and 1.0 <= policy.wait_s("tomorrow") <= 1.5
