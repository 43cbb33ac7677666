"""The service's parts without a server: settings, path confinement, the job store, upload checks, the pose client."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from api.client.poses import HttpPoseSource, pose_from_json
from api.service.io.inputs import field_problem
from api.service.jobs.store import JobState, JobStore, job_params
from api.service.settings import Settings, SettingsError, load_settings
from api.service.traffic.security import PathError, confine, key_problem
from geoservice.errors import DataError
from geoservice.fileio import image_header_size
from geoservice.poses.estimate import PoseBuildParams


def _png_header(w: int, h: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


# --- settings ----------------------------------------------------------------------------------------

@pytest.fixture
def environ(monkeypatch, tmp_path):
    """A process environment without LIDARTOUCH_* service variables, in a folder without .env; returns a
    function that sets variables."""
    for k in list(os.environ):
        if k.startswith("LIDARTOUCH_") and k != "LIDARTOUCH_TEST_DATA":
            monkeypatch.delenv(k)
    monkeypatch.chdir(tmp_path)

    def set_env(values: dict[str, str]) -> None:
        for k, v in values.items():
            monkeypatch.setenv(k, v)
    return set_env


@pytest.mark.parametrize(("env", "message"), [
    ({"LIDARTOUCH_MAX_UPLOAD_MB": "lots"}, "LIDARTOUCH_MAX_UPLOAD_MB: Input should be a valid number"),
    ({"LIDARTOUCH_MAX_UPLOAD_MB": "0"}, "LIDARTOUCH_MAX_UPLOAD_MB: Input should be greater than 0"),
    ({"LIDARTOUCH_CHECKPOINT": "/no/such/model.pt"}, "LIDARTOUCH_CHECKPOINT: /no/such/model.pt: checkpoint file not"),
    ({"LIDARTOUCH_DATA_ROOT": "/no/such/folder"}, "LIDARTOUCH_DATA_ROOT: /no/such/folder: folder not found"),
    ({"LIDARTOUCH_POSE_CACHE": "/no/such/folder/p.sqlite"}, "LIDARTOUCH_POSE_CACHE: /no/such/folder/p.sqlite: folder"),
    ({"LIDARTOUCH_DEVICE": "gpu"}, "LIDARTOUCH_DEVICE: String should match pattern"),
    ({"LIDARTOUCH_JOB_WORKERS": "0"}, "LIDARTOUCH_JOB_WORKERS: Input should be greater than or equal to 1"),
    ({"LIDARTOUCH_API_KEYS": "a b"}, "LIDARTOUCH_API_KEYS: an API key holds white space"),
])
def test_a_wrong_setting_is_one_line_naming_the_variable(environ, env, message) -> None:
    environ(env)
    with pytest.raises(SettingsError) as err:
        load_settings()
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


def test_settings_from_the_environment(environ, tmp_path, caplog) -> None:
    environ({"LIDARTOUCH_DATA_ROOT": str(tmp_path), "LIDARTOUCH_POSE_CACHE": str(tmp_path / "p.sqlite"),
             "LIDARTOUCH_API_KEYS": "k1, k2,", "LIDARTOUCH_MAX_UPLOAD_MB": "2.5", "LIDARTOUCH_OTHER": "x",
             "LIDARTOUCH_JOBS_DB": ""})
    s = load_settings()
    assert s.api_keys == ("k1", "k2") and s.max_upload_bytes == int(2.5 * 2 ** 20) and s.jobs_enabled
    assert s.jobs_path == tmp_path / "p.sqlite.jobs.sqlite"      # an empty variable is unset
    assert s.public()["api_keys"] == "2 configured"
    assert "LIDARTOUCH_OTHER" in caplog.text                     # a typo is reported, not fatal


def test_settings_from_a_dotenv_file_under_the_environment(environ, tmp_path) -> None:
    (tmp_path / ".env").write_text("LIDARTOUCH_MAX_UPLOAD_MB=3\nLIDARTOUCH_POSE_MEMORY=7\n")
    environ({"LIDARTOUCH_POSE_MEMORY": "9"})
    s = load_settings()
    assert s.max_upload_mb == 3.0 and s.pose_memory == 9
    (tmp_path / ".env").write_text("LIDARTOUCH_MAX_UPLOAD_MB=plenty\n")
    with pytest.raises(SettingsError, match="LIDARTOUCH_MAX_UPLOAD_MB: Input should be a valid number"):
        load_settings()


def test_settings_made_in_code_ignore_the_environment(environ, tmp_path) -> None:
    environ({"LIDARTOUCH_API_KEYS": "secret-key", "LIDARTOUCH_MAX_UPLOAD_MB": "1"})
    s = Settings(data_root=tmp_path)
    assert s.api_keys == () and s.max_upload_mb == 32.0 and s.data_root == tmp_path.resolve()


def test_a_file_that_is_not_a_pose_cache_is_refused(environ, tmp_path) -> None:
    bad = tmp_path / "p.sqlite"
    bad.write_bytes(b"not a database at all" * 100)
    environ({"LIDARTOUCH_POSE_CACHE": str(bad)})
    with pytest.raises(SettingsError, match=r"LIDARTOUCH_POSE_CACHE: .*not a pose cache"):
        load_settings()


# --- security -----------------------------------------------------------------------------------------

def test_paths_are_confined_to_the_root(tmp_path) -> None:
    root = tmp_path / "root"
    (root / "a" / "b").mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    (root / "escape").symlink_to(outside)
    (root / "inside").symlink_to(root / "a")
    assert confine(root, "a/b") == (root / "a" / "b").resolve()
    assert confine(root, "inside/b") == (root / "a" / "b").resolve()
    for bad, why in [("../outside", "'..'"), ("a/../../outside", "'..'"), ("/etc", "absolute"), ("", "non-empty"),
                     ("escape", "outside the data root"), ("escape/x", "outside the data root"),
                     ("a\\..\\..", "separators"), ("a\x00b", "non-empty"), ("~root", "absolute")]:
        with pytest.raises(PathError, match=why):
            confine(root, bad)


def test_api_keys() -> None:
    assert key_problem((), None) is None
    assert key_problem(("k1", "k2"), "k2") is None
    assert "missing" in key_problem(("k1",), None)
    assert key_problem(("k1",), "k") == "invalid API key"


# --- uploads -------------------------------------------------------------------------------------------

def test_image_sizes_come_from_headers_without_decoding() -> None:
    assert image_header_size(_png_header(1242, 375), "image") == (1242, 375)
    jpeg = b"\xff\xd8" + b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00" + b"\x00" * 9 + \
        b"\xff\xc0" + struct.pack(">HBHH", 17, 8, 370, 1226) + b"\x00" * 10
    assert image_header_size(jpeg, "image") == (1226, 370)
    with pytest.raises(DataError, match=r"not a PNG, JPEG or \.npy"):
        image_header_size(b"GIF89a....", "image")
    import io

    npy = io.BytesIO()
    np.save(npy, np.zeros((375, 1242, 3), np.uint8))
    assert image_header_size(npy.getvalue()[:128], "image") == (1242, 375)   # the header alone
    npy = io.BytesIO()
    np.save(npy, np.zeros((4, 5, 3), np.float32))
    with pytest.raises(DataError, match="uint8"):
        image_header_size(npy.getvalue(), "image")
    with pytest.raises(DataError, match="truncated PNG"):
        image_header_size(b"\x89PNG\r\n\x1a\n\x00", "image")


def test_field_combinations() -> None:
    assert field_problem(True, True, True, False, 0) is None
    assert field_problem(False, False, False, True, 4) is None
    assert "not both" in field_problem(True, True, False, True, 0)
    assert "needs calib" in field_problem(True, False, False, False, 0)
    assert "all four" in field_problem(False, False, False, True, 2)
    assert "goes with calib" in field_problem(False, False, True, False, 0)


# --- the job store --------------------------------------------------------------------------------------

def _request() -> dict:
    return {"drive": "d", "offsets": [-1, 1], "graph_offsets": [], "beams": 4, "smooth": "gtsam",
            "oxts_priors": False, "workers": None}


def test_job_params_are_the_build_defaults() -> None:
    assert job_params(_request()) == PoseBuildParams()
    assert job_params(_request() | {"smooth": "none", "beams": 8}).smooth is None


def test_jobs_are_claimed_once_and_kept_across_reopening(tmp_path) -> None:
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db)
    a = store.create(_request(), "date/drive", "raw/date/drive", 10)
    b = store.create(_request(), "date/drive2", "raw/date/drive2", 4)
    assert a.state == JobState.QUEUED and store.counts()[JobState.QUEUED] == 2
    got = store.claim("runner-1")
    assert got.id == a.id and got.state == JobState.RUNNING and got.owner == "runner-1"
    assert store.claim("runner-2").id == b.id and store.claim("runner-3") is None
    assert store.progress(a.id, "runner-1", 5, 10)
    assert not store.progress(a.id, "runner-2", 9, 10)  # not its job
    assert store.finish(a.id, "runner-1", JobState.SUCCEEDED, result={"ok": 10})
    assert not store.finish(a.id, "runner-1", JobState.FAILED)  # finished once
    store.close()
    again = JobStore(db)
    j = again.get(a.id)
    assert (j.state, j.done, j.result) == (JobState.SUCCEEDED, 5, {"ok": 10})
    assert again.get(b.id).state == JobState.RUNNING
    assert [x.id for x in again.list()] == [b.id, a.id]
    again.close()


def test_running_jobs_of_a_dead_server_are_resumed_then_failed(tmp_path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create(_request(), "date/drive", "raw/date/drive", 10)
    for n in (1, 2):
        store.claim(f"dead-{n}")
        assert store.recover(stale_s=10, max_interruptions=2) == ([], [])  # heartbeat still fresh
        resumed, failed = store.recover(stale_s=10, max_interruptions=2, now=store.get(job.id).heartbeat + 11)
        assert resumed == [job.id] and not failed
        j = store.get(job.id)
        assert j.state == JobState.QUEUED and j.interruptions == n and j.owner is None and "resumed" in j.note
    store.claim("dead-3")
    resumed, failed = store.recover(stale_s=10, max_interruptions=2, now=store.get(job.id).heartbeat + 11)
    assert failed == [job.id]
    j = store.get(job.id)
    assert j.state == JobState.FAILED and "stopped 3 times" in j.error
    # a graceful shutdown gives the job back without counting an interruption
    other = store.create(_request(), "date/drive", "raw/date/drive", 10)
    store.claim("live")
    assert store.requeue(other.id, "live", "interrupted by a server shutdown")
    assert store.get(other.id).state == JobState.QUEUED and store.get(other.id).interruptions == 0
    store.close()


# --- the pose client --------------------------------------------------------------------------------------

def test_pose_json_round_trip() -> None:
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 1.1]
    p = pose_from_json({"T": T.tolist(), "status": "ok", "method": "smoothed", "inliers": 30, "inlier_ratio": 0.9,
                        "rmse_px": None, "correspondences": 33, "covariance": None, "reason": "", "target": 3,
                        "source": 4}, 3, 4)
    assert p.usable and np.array_equal(p.T, T) and np.isnan(p.rmse_px) and (p.target, p.source) == (3, 4)
    with pytest.raises(DataError, match="cannot be read"):
        pose_from_json({"T": [[1, 2]], "status": "ok", "method": "pnp"}, 0, 1)
    for bad in ({"status": "fine"}, {"method": "guessed"}):
        with pytest.raises(DataError, match="cannot be read"):
            pose_from_json({"T": None, "status": "ok", "method": "pnp"} | bad, 0, 1)


def test_pose_client_reports_an_unreachable_server() -> None:
    with pytest.raises(ValueError, match="http"):
        HttpPoseSource("localhost:1")
    src = HttpPoseSource("http://127.0.0.1:9", retries=0, timeout_s=2)
    with pytest.raises(DataError, match="cannot be reached"):
        src.get("d", 0, 1)


def test_the_job_worker_module_runs(tmp_path: Path) -> None:
    """A job whose drive is gone fails with the reason, written by the job worker itself."""
    from api.service.jobs.worker import run_job

    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create(_request(), "date/drive", "missing/drive", 2)
    store.claim("me")
    assert run_job(store, job.id, "me", tmp_path / "p.sqlite", tmp_path, 1, 8) == 1
    j = store.get(job.id)
    assert j.state == JobState.FAILED and "drive folder not found" in j.error
    store.close()


# --- lidartouch serve ------------------------------------------------------------------------------------

def test_serve_refuses_a_wrong_setting_in_one_line(monkeypatch, capsys, tmp_path) -> None:
    from api.cli.main import main

    monkeypatch.setenv("LIDARTOUCH_MAX_UPLOAD_MB", "lots")
    assert main(["serve", "--check"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lidartouch serve: error: LIDARTOUCH_MAX_UPLOAD_MB: ") and err.count("\n") == 1
    monkeypatch.delenv("LIDARTOUCH_MAX_UPLOAD_MB")
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"not a checkpoint")
    monkeypatch.setenv("LIDARTOUCH_CHECKPOINT", str(bad))
    assert main(["serve", "--check"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"lidartouch serve: error: LIDARTOUCH_CHECKPOINT: {bad}: ") and err.count("\n") == 1
    monkeypatch.delenv("LIDARTOUCH_CHECKPOINT")
    monkeypatch.setenv("LIDARTOUCH_API_KEYS", "secret-1")
    assert main(["serve", "--check"]) == 0
    out = capsys.readouterr().out
    assert '"api_keys": "1 configured"' in out and "secret-1" not in out


def test_the_depth_model_loads_and_predicts_on_one_thread_of_its_own(tmp_path) -> None:
    """torch's OpenMP pool belongs to the calling thread: the model is loaded and run by one thread,
    whichever request threads ask (api.service.model)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from api.service.model import DepthModel
    from learn.checkpoint import Checkpoint, ModelSpec, save_checkpoint

    spec = ModelSpec("monodepth2", 18, 0.1, 100.0, 64, 192, 4)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", Checkpoint(spec, {}, spec.build().state_dict()))
    before = set(threading.enumerate())
    model = DepthModel.load(tmp_path / "m.pt", precision="fp32")
    model_threads = [t for t in set(threading.enumerate()) - before if t.name.startswith("depth-model")]
    assert len(model_threads) == 1
    image = np.random.default_rng(0).integers(0, 255, (120, 300, 3), dtype=np.uint8)
    with ThreadPoolExecutor(3) as callers:
        answers = list(callers.map(lambda _: model.predict(image, None), range(6)))
    assert {t.name for t in set(threading.enumerate()) - before if t.name.startswith("depth-model")} == {
        model_threads[0].name}
    first = answers[0][0]
    assert all(d.shape == (120, 300) and np.array_equal(d, first) for d, _, _ in answers)
    model.close()
    model_threads[0].join(5)
    assert not model_threads[0].is_alive()
