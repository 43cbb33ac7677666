"""The HTTP service against a real uvicorn on 127.0.0.1: geometry endpoints on the real KITTI excerpt,
agreement with ``lidartouch poses build``, pose jobs across restarts, and bad input."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from api.cli.main import main
from api.client.in_process import serve_in_background
from api.client.poses import HttpPoseSource
from api.service.jobs.store import JobState, JobStore
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import decode_depth_png, depth_to_uint16, encode_depth_png
from geoservice.poses.cache import PoseCache
from geoservice.poses.compute import compute_chunk
from geoservice.poses.estimate import PoseBuildParams
from geoservice.synth.writer import drive_path

REAL = "kitti_raw/2011_09_26/2011_09_26_drive_0009_sync"
NAME = "2011_09_26/2011_09_26_drive_0009_sync"
KEY = "test-key-0123456789"


@pytest.fixture(scope="module")
def frames(real_drive_path: Path) -> dict[str, bytes]:
    d, date = real_drive_path, real_drive_path.parent
    return {"image_10": (d / "image_02/data/0000000010.png").read_bytes(),
            "image_11": (d / "image_02/data/0000000011.png").read_bytes(),
            "image_9": (d / "image_02/data/0000000009.png").read_bytes(),
            "scan_10": (d / "velodyne_points/data/0000000010.bin").read_bytes(),
            "calib": (date / "calib_cam_to_cam.txt").read_bytes(),
            "calib_velo": (date / "calib_velo_to_cam.txt").read_bytes()}


def _pair(frames, source: int = 11) -> dict:
    return {"image_target": ("10.png", frames["image_10"], "image/png"),
            "image_source": (f"{source}.png", frames[f"image_{source}"], "image/png"),
            "scan": ("10.bin", frames["scan_10"], "application/octet-stream"),
            "calib": ("calib_cam_to_cam.txt", frames["calib"], "text/plain"),
            "calib_velo": ("calib_velo_to_cam.txt", frames["calib_velo"], "text/plain")}


@pytest.fixture(scope="module")
def client(data_root: Path, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("api")
    settings = Settings(data_root=data_root, pose_cache=tmp / "poses.sqlite", job_workers=2, max_upload_mb=8)
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield c


def _alive(c: httpx.Client) -> None:
    r = c.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "ok"


# --- health, metrics, docs -----------------------------------------------------------------------------

def test_health_readiness_metrics_docs(client) -> None:
    _alive(client)
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] and r.json()["checks"]["jobs"] == "running"
    assert [m["name"] for m in client.get("/v1/models").json()["models"]] == ["classical"]  # no network
    docs = client.get("/docs").text
    assert "swagger" in docs.lower() and "/static-offline-docs/swagger-ui-bundle.js" in docs and "cdn" not in docs
    assert client.get("/static-offline-docs/swagger-ui-bundle.js").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/depth", "/v1/sparse-depth", "/v1/pose", "/v1/poses", "/v1/pose-jobs"} <= set(paths)
    m = client.get("/metrics")
    assert m.headers["content-type"].startswith("text/plain")
    assert 'lidartouch_http_requests_total{method="GET",route="/healthz",status="200"}' in m.text
    assert "process_resident_memory_bytes" in m.text and "lidartouch_pose_jobs" in m.text


# --- geometry on the real excerpt --------------------------------------------------------------------------

def test_sparse_depth_endpoint_is_the_sparsify_of_the_frame(client, frames, real_drive) -> None:
    files = {k: v for k, v in _pair(frames).items() if k in ("scan", "calib", "calib_velo")}
    r = client.post("/v1/sparse-depth", files=files)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    sd, entry = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))
    got = decode_depth_png(r.content)
    assert got.shape == (375, 1242)
    assert np.array_equal(depth_to_uint16(got), depth_to_uint16(sd.depth))
    assert int(r.headers["x-lidartouch-pixels"]) == entry["pixels"]
    assert int(r.headers["x-lidartouch-beams-in-image"]) == entry["beams_in_image"]
    assert "compute;dur=" in r.headers["server-timing"]
    j = client.post("/v1/sparse-depth", files=files, params={"format": "json", "png": "true"}).json()
    assert j["counts"]["pixels"] == entry["pixels"] and j["counts"]["rings"] == 64 and j["png_base64"]


@pytest.fixture(scope="module")
def cli_cache(data_root: Path, tmp_path_factory) -> Path:
    """``lidartouch poses build`` of the pairs of target 10 (10->9, 10->11) with its default settings."""
    tmp = tmp_path_factory.mktemp("cli")
    split = tmp / "split.txt"
    split.write_text(f"{NAME}/image_02/data/0000000010.png\n")
    cache = tmp / "poses.sqlite"
    assert main(["poses", "build", "--kitti-root", str(data_root / "kitti_raw"), "--split", str(split),
                 "--cache", str(cache), "--workers", "1", "-q"]) == 0
    return cache


@pytest.mark.parametrize("source", [11, 9])
def test_pose_endpoint_agrees_with_poses_build(client, frames, cli_cache, source) -> None:
    r = client.post("/v1/pose", files=_pair(frames, source))
    assert r.status_code == 200, r.text
    got = r.json()
    with PoseCache(cli_cache) as cache:
        assert cache.params == PoseBuildParams().to_dict()  # the CLI's defaults are the endpoint's
        ref = cache.get(NAME, 10, source, "pnp")
    assert got["status"] == ref.status == "ok" and got["method"] == "pnp"
    assert np.abs(np.array(got["T"]) - ref.T).max() < 1e-6
    assert (got["inliers"], got["correspondences"]) == (ref.inliers, ref.correspondences)
    assert abs(got["rmse_px"] - ref.rmse_px) < 1e-6
    assert 0.5 < got["translation_m"] < 2.0  # about 1.1 m per frame at this speed


def test_pose_from_a_sparse_depth_png_and_intrinsics(client, frames, real_drive) -> None:
    sd, _ = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))
    K = real_drive.calibration.K
    files = {k: v for k, v in _pair(frames).items() if k.startswith("image")}
    files["sparse_depth"] = ("10.png", encode_depth_png(sd.depth), "image/png")
    data = {"fx": str(K[0, 0]), "fy": str(K[1, 1]), "cx": str(K[0, 2]), "cy": str(K[1, 2])}
    r = client.post("/v1/pose", files=files, data=data)
    assert r.status_code == 200, r.text
    by_scan = np.array(client.post("/v1/pose", files=_pair(frames)).json()["T"])
    assert r.json()["status"] == "ok"
    assert np.linalg.norm(np.array(r.json()["T"])[:3, 3] - by_scan[:3, 3]) < 0.05


def test_poses_are_computed_on_a_cache_miss(client, real_drive_path) -> None:
    r = client.get("/v1/poses", params={"drive": NAME, "target": 20, "source": 21})
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["cached"] is False and got["method"] == "pnp" and got["drive"] == NAME
    ref = compute_chunk(str(real_drive_path), [(20, 21)], PoseBuildParams())[0]
    assert np.array_equal(np.array(got["T"]), ref.T)
    by_path = client.get("/v1/poses", params={"drive": REAL, "target": 20, "source": 21}).json()
    assert by_path["T"] == got["T"] and by_path["drive"] == NAME
    assert client.get("/v1/poses", params={"drive": NAME, "target": 20, "source": 21,
                                           "compute": "false"}).status_code == 404
    itself = client.get("/v1/poses", params={"drive": NAME, "target": 20, "source": 20}).json()
    assert itself["T"] == np.eye(4).tolist() and itself["usable"] and not itself["cached"]   # the identity
    assert client.get("/v1/poses", params={"drive": NAME, "target": 900, "source": 900}).status_code == 404
    missing = client.get("/v1/poses", params={"drive": NAME, "target": 20, "source": 900})
    assert missing.status_code == 404 and "image 900" in missing.json()["detail"]
    assert client.get("/v1/poses", params={"drive": "2011_09_26/nope", "target": 1, "source": 2}).status_code == 404


# --- bad input: never a 5xx, never a dead server ------------------------------------------------------------

def _bad_cases(f: dict) -> list[tuple[str, str, dict, int, str]]:
    """(name, path, request kwargs, status, words of the message)."""
    pair = _pair(f)
    scan_fields = {k: pair[k] for k in ("scan", "calib", "calib_velo")}
    png = f["image_10"]
    bomb = png[:16] + (100_000).to_bytes(4, "big") + (100_000).to_bytes(4, "big") + png[24:]
    small = cv2.imencode(".png", cv2.resize(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR),
                                            (621, 188)))[1].tobytes()
    rot = f["calib_velo"].decode().replace("R: 7.533745e-03", "R: 9.533745e-01").encode()
    return [
        ("truncated scan", "/v1/sparse-depth", {"files": scan_fields | {"scan": ("s.bin", f["scan_10"][:-5])}}, 422,
         "not a multiple of 16"),
        ("empty scan", "/v1/sparse-depth", {"files": scan_fields | {"scan": ("s.bin", b"")}}, 422, "empty"),
        ("random bytes as scan", "/v1/sparse-depth",
         {"files": scan_fields | {"scan": ("s.bin", np.random.default_rng(0).bytes(160_000))}}, 422, "scan"),
        ("random bytes as image", "/v1/pose", {"files": pair | {"image_target": ("a.png", os.urandom(5000))}}, 422,
         "image_target: not a PNG, JPEG or .npy"),
        ("truncated PNG", "/v1/pose", {"files": pair | {"image_source": ("b.png", png[:3000])}}, 422,
         "image_source: not a decodable image"),
        ("decompression bomb", "/v1/pose", {"files": pair | {"image_source": ("b.png", bomb)}}, 422,
         "LIDARTOUCH_MAX_IMAGE_PIXELS"),
        ("image declared as text", "/v1/pose", {"files": pair | {"image_target": ("a.txt", png, "text/plain")}}, 415,
         "image_target: content type text/plain"),
        ("JSON instead of multipart", "/v1/pose", {"json": {"image_target": "x"}}, 415, "multipart/form-data"),
        ("missing image", "/v1/pose", {"files": {k: v for k, v in pair.items() if k != "image_source"}}, 422,
         "image_source"),
        ("scan without calibration", "/v1/pose", {"files": {k: v for k, v in pair.items() if "calib" not in k}}, 422,
         "scan needs calib"),
        ("raw calibration without velodyne file", "/v1/sparse-depth",
         {"files": {k: v for k, v in scan_fields.items() if k != "calib_velo"}}, 422, "calib_velo"),
        ("velodyne file as calibration", "/v1/sparse-depth",
         {"files": {"scan": pair["scan"], "calib": ("c.txt", f["calib_velo"])}}, 422, "calib: missing P2"),
        ("not a rotation", "/v1/sparse-depth", {"files": scan_fields | {"calib_velo": ("v.txt", rot)}}, 422,
         "calib_velo: R is not a rotation"),
        ("binary calibration", "/v1/sparse-depth", {"files": scan_fields | {"calib": ("c.txt", b"\xff\xfe\x00" * 50)}},
         422, "calib: not a text file"),
        ("image of another size than the calibration", "/v1/pose",
         {"files": pair | {"image_target": ("a.png", small), "image_source": ("b.png", small)}}, 422,
         "the calibration is for 1242x375"),
        ("incomplete intrinsics", "/v1/pose", {"files": pair, "data": {"fx": "700"}}, 422, "all four"),
        ("negative focal length", "/v1/pose", {"files": pair, "data": {"fx": "-1", "fy": "1", "cx": "1", "cy": "1"}},
         422, "fx"),
        ("beams that do not divide the rings", "/v1/sparse-depth", {"files": scan_fields, "data": {"beams": "5"}},
         422, "cannot keep 5 beams"),
        ("models of a server without one", "/v1/models", {}, 200, "models"),
        ("job outside the data root", "/v1/pose-jobs", {"json": {"drive": "../../etc"}}, 422, "'..'"),
        ("job at an absolute path", "/v1/pose-jobs", {"json": {"drive": "/etc"}}, 422, "absolute"),
        ("job for no drive", "/v1/pose-jobs", {"json": {"drive": "kitti_raw/nothing_here"}}, 404, "not found"),
        ("job with a zero offset", "/v1/pose-jobs", {"json": {"drive": REAL, "offsets": [0, 1]}}, 422, "non-zero"),
        ("job with an unknown field", "/v1/pose-jobs", {"json": {"drive": REAL, "rm": "-rf"}}, 422, "rm"),
        ("job as a form", "/v1/pose-jobs", {"data": {"drive": REAL}}, 422, "request"),
        ("unknown job", "/v1/pose-jobs/0123abcd", {}, 404, "no pose job"),
        ("malformed job id", "/v1/pose-jobs/..%2F..%2Fetc", {}, 404, ""),
        ("pose of a drive outside the root", "/v1/poses?drive=../../etc&target=1&source=2", {}, 422, "'..'"),
    ]


def test_bad_input_is_refused_with_a_reason_and_the_server_lives(client, frames, data_root) -> None:
    problems = []
    for name, path, kwargs, status, words in _bad_cases(frames):
        method = "POST" if kwargs else "GET"
        r = client.request(method, path, **kwargs)
        body = r.text
        leaks = "Traceback" in body or str(data_root.resolve()) in body
        if r.status_code != status or words not in body or leaks or r.status_code >= 500:
            problems.append(f"{name}: {r.status_code} {body[:200]}")
        if r.status_code >= 400 and r.headers.get("content-type") == "application/json":
            assert isinstance(r.json()["detail"], str) and "\n" not in r.json()["detail"], name
    assert not problems, "\n".join(problems)
    _alive(client)


def test_oversized_uploads_are_413(client) -> None:
    big = b"\x00" * (9 * 2 ** 20)
    r = client.post("/v1/sparse-depth", files={"scan": ("s.bin", big), "calib": ("c.txt", b"x")})
    assert r.status_code == 413 and "LIDARTOUCH_MAX_UPLOAD_MB" in r.json()["detail"]

    def chunks():  # no Content-Length: the limit is found while streaming
        yield b'--x\r\nContent-Disposition: form-data; name="scan"; filename="s.bin"\r\n\r\n'
        for _ in range(10):
            yield b"\x00" * 2 ** 20
        yield b"\r\n--x--\r\n"

    r = client.post("/v1/sparse-depth", content=chunks(), headers={"content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 413
    _alive(client)


def test_an_internal_error_is_a_500_without_a_trace(client, frames, monkeypatch) -> None:
    import api.service.routers.poses as poses_router

    def boom(*args, **kwargs):
        raise RuntimeError("secret internals /srv/model")

    monkeypatch.setattr(poses_router, "estimate_pose", boom)
    r = client.post("/v1/pose", files=_pair(frames))
    assert r.status_code == 500
    assert r.json()["detail"].startswith("internal error (reference ")
    assert "secret" not in r.text and "Traceback" not in r.text
    _alive(client)


# --- API key and symlinks ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def keyed(real_drive_path: Path, tmp_path_factory):
    """A server with an API key whose data root holds a symbolic link to a drive outside it."""
    tmp = tmp_path_factory.mktemp("keyed")
    root = tmp / "root"
    root.mkdir()
    (root / "escape").symlink_to(real_drive_path)
    settings = Settings(data_root=root, pose_cache=tmp / "poses.sqlite", api_keys=(KEY, "other-key-987654321"),
                        job_workers=1)
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        yield c


def test_api_key_is_required_on_v1(keyed, frames) -> None:
    r = keyed.post("/v1/pose", files=_pair(frames))
    assert r.status_code == 401 and "missing API key" in r.json()["detail"]
    assert r.headers["www-authenticate"] == "X-API-Key"
    r = keyed.get("/v1/poses", params={"drive": NAME, "target": 1, "source": 2}, headers={"X-API-Key": "guess"})
    assert r.status_code == 401 and r.json()["detail"] == "invalid API key"
    r = keyed.post("/v1/pose", files=_pair(frames) | {"image_target": ("a.png", b"junk")}, headers={"X-API-Key": KEY})
    assert r.status_code == 422
    for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
        assert keyed.get(path).status_code == 200, path
    assert "APIKeyHeader" in str(keyed.get("/openapi.json").json()["components"]["securitySchemes"])


def test_a_symlink_out_of_the_data_root_is_refused(keyed) -> None:
    r = keyed.post("/v1/pose-jobs", json={"drive": "escape"}, headers={"X-API-Key": KEY})
    assert r.status_code == 422 and "outside the data root" in r.json()["detail"]
    r = keyed.get("/v1/poses", params={"drive": "escape", "target": 1, "source": 2}, headers={"X-API-Key": KEY})
    assert r.status_code == 422 and "outside the data root" in r.json()["detail"]


# --- pose jobs -----------------------------------------------------------------------------------------

def _wait_job(c: httpx.Client, job_id: str, until, timeout_s: float = 180) -> tuple[dict, list[int]]:
    seen = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/v1/pose-jobs/{job_id}").json()
        seen.append(j["progress"]["done"])
        if until(j):
            return j, seen
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} stuck: {j}")


def test_pose_job_survives_a_restart_and_its_poses_are_served(real_excerpt, real_drive_path, tmp_path) -> None:
    # The first 10 frames of the real drive: 16 pairs in 8 chunks of one target, one at a time.
    settings = Settings(data_root=real_excerpt(10), pose_cache=tmp_path / "poses.sqlite", job_workers=1,
                        job_chunk_size=1)
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        r = c.post("/v1/pose-jobs", json={"drive": REAL, "workers": 1})
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/v1/pose-jobs/{job['id']}"
        assert job["state"] == "queued" and job["progress"]["total"] == 16 and job["drive"] == NAME
        first, _ = _wait_job(c, job["id"], lambda j: j["progress"]["done"] > 0)
        assert first["state"] == "running"
        # a second job with other settings cannot share the cache
        other = c.post("/v1/pose-jobs", json={"drive": REAL, "beams": 8})
        assert other.status_code == 409 and "beams: 4 there, 8 asked" in other.json()["detail"]
    # the server stopped mid-build: the job is back in the queue, its finished chunks kept
    store = JobStore(settings.jobs_path)
    stopped = store.get(job["id"])
    store.close()
    assert stopped.state == JobState.QUEUED and "shutdown" in stopped.note and 0 < stopped.done < 16
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        done, seen = _wait_job(c, job["id"], lambda j: j["state"] in ("succeeded", "failed"))
        assert done["state"] == "succeeded", done
        assert done["progress"] == {"done": 16, "total": 16, "fraction": 1.0}
        assert seen == sorted(seen) and seen[0] >= stopped.done  # resumed, not restarted
        assert done["result"]["pairs"] == 16 and done["result"]["ok"] >= 15
        assert done["result"]["computed"] < 16  # the chunks of the first run were not redone
        r = c.get("/v1/poses", params={"drive": NAME, "target": 5, "source": 6})
        served = r.json()
        assert r.status_code == 200 and served["cached"] and served["method"] == "smoothed" and served["usable"]
        listed = c.get("/v1/pose-jobs").json()["jobs"]
        assert [j["id"] for j in listed] == [job["id"]]
        # the trainer's HTTP pose source reads what the cache file holds
        source = HttpPoseSource(url)
        with PoseCache(settings.pose_cache) as cache:
            for t, s, method in [(5, 6, "smoothed"), (7, 6, "filtered"), (5, 4, "pnp")]:
                want, got = cache.get(NAME, t, s, method), source.get(NAME, t, s, method)
                assert got.status == want.status and got.method == method and np.allclose(got.T, want.T, atol=1e-12)
            # what the job computed is what a pose build of the whole drive computes for that pair
            ref = compute_chunk(str(real_drive_path), [(5, 6)], PoseBuildParams())[0]
            assert np.abs(cache.get(NAME, 5, 6, "pnp").T - ref.T).max() < 1e-6
        assert source.get("2011_09_26/nope", 1, 2) is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_with(word: str) -> list[int]:
    """Processes whose command line holds ``word`` (read from /proc)."""
    found = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and word.encode() in (p / "cmdline").read_bytes():
                found.append(int(p.name))
        except OSError:
            continue
    return found


def _gone(word: str, settle_s: float = 2.0, timeout_s: float = 20.0) -> bool:
    """True once no process has ``word`` in its command line for ``settle_s`` (a child being started
    shows its parent's command line until it has exec'd)."""
    deadline = time.monotonic() + timeout_s
    quiet_since = time.monotonic()
    while time.monotonic() < deadline:
        if _processes_with(word):
            quiet_since = time.monotonic()
        elif time.monotonic() - quiet_since >= settle_s:
            return True
        time.sleep(0.1)
    return False


def _serve_process(env: dict, port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "api.cli.main", "serve", "--port", str(port), "--log-level",
                             "warning"], env=env, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.TransportError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("lidartouch serve did not start")


def test_a_job_of_a_killed_server_is_resumed_by_the_next(synth_root, tmp_path) -> None:
    env = {**os.environ, "LIDARTOUCH_DATA_ROOT": str(synth_root), "LIDARTOUCH_POSE_CACHE": str(tmp_path / "p.sqlite"),
           "LIDARTOUCH_JOB_WORKERS": "1", "LIDARTOUCH_JOB_STALE_S": "1"}
    port = _free_port()
    proc = _serve_process(env, port)
    try:
        name = drive_path(synth_root).relative_to(synth_root).as_posix()
        r = httpx.post(f"http://127.0.0.1:{port}/v1/pose-jobs", json={"drive": name}, timeout=30)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        store = JobStore(tmp_path / "p.sqlite.jobs.sqlite")
        deadline = time.monotonic() + 30
        while store.get(job_id).state != "running" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert store.get(job_id).state == "running"
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # no shutdown: the job stays "running" with a silent heartbeat
        proc.wait(10)
    assert _gone(job_id), "the orphaned job worker lives on"  # it notices, and ends itself and its pool
    assert store.get(job_id).state == "running"  # left behind by the dead server
    port = _free_port()
    proc = _serve_process(env, port)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
            done, _ = _wait_job(c, job_id, lambda j: j["state"] in ("succeeded", "failed"), timeout_s=120)
        assert done["state"] == "succeeded", done
        assert done["interruptions"] == 1 and "resumed" in done["note"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        store.close()
