"""The pose engine end to end: accuracy on synthetic and real drives, faults, resume, Ray, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from api.cli.main import main
from geoservice.geometry.se3 import relative, rotation_error_deg, translation_error
from geoservice.kitti.drive import open_drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.finalise import finalize_drive
from geoservice.poses.plan import plan_drive
from geoservice.synth.outliers import turned
from geoservice.synth.writer import synthetic_ground_truth
from geoservice.types import PoseStatus


@pytest.fixture(scope="module")
def synth10(synthetic_drive) -> Path:
    """A 10-frame synthetic drive at KITTI size with one lead vehicle (16 requested pairs)."""
    return synthetic_drive(frames=10, seed=11, lead_vehicles=1)


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _build(capsys, drive: Path, cache: Path, *extra: str) -> tuple[int, str, str]:
    return _cli(capsys, "poses", "build", "--drive", str(drive), "--cache", str(cache), "-q", *extra)


# --- 1. synthetic drive: exact poses ---------------------------------------------------------------

def test_synthetic_drive_poses_are_exact_to_a_centimetre(synth10, tmp_path, capsys) -> None:
    cache_path = tmp_path / "poses.sqlite"
    rc, out, _ = _build(capsys, synth10, cache_path, "--workers", "2")
    assert rc == 0 and "filled by smoothing" in out
    gt = synthetic_ground_truth(synth10)["T_world_cam"]
    with PoseCache(cache_path) as cache:
        for method in ("pnp", "smoothed"):
            poses = [p for _, p in cache.poses(None, method)]
            assert len(poses) == 16
            usable = [p for p in poses if p.usable]
            t_err = [translation_error(p.T, relative(gt[p.target], gt[p.source])) for p in usable]
            r_err = [rotation_error_deg(p.T, relative(gt[p.target], gt[p.source])) for p in usable]
            assert np.median(t_err) < 0.01, method
            assert np.median(r_err) < 0.05, method
        assert all(p.usable for _, p in cache.poses(None, "smoothed"))
        steps = [p.translation_norm for _, p in cache.poses(None, "smoothed")]
        assert 0.5 < np.median(steps) < 2.0  # metric: the synthetic car drives ~1 m per frame
    rc, out, _ = _cli(capsys, "poses", "eval", "--cache", str(cache_path), "--json")
    report = json.loads(out)
    assert report["reference"] == "ground truth"
    assert report["methods"]["smoothed"]["t_median_m"] < 0.01
    assert report["methods"]["smoothed"]["usable"] == 16


def test_a_pose_of_the_wrong_direction_is_rejected_or_dropped_and_said_so_by_eval_and_export(
        synth10, pose_cache_of, tmp_path, capsys) -> None:
    params = PoseBuildParams(offsets=(-1, 1), graph_offsets=(-2, 2))
    path = tmp_path / "poses.sqlite"
    shutil.copy(pose_cache_of(synth10, offsets=(-1, 1), graph_offsets=(-2, 2)), path)
    plan = plan_drive(open_drive(synth10), params)
    with PoseCache(path, params.to_dict()) as cache:
        name = plan.drive.name
        pnp = {(p.target, p.source): p for _, p in cache.poses(name, "pnp", requested_only=False)}
        bad = pnp[(4, 5)]
        T = bad.T.copy()
        T[:3, 3] = turned(T[:3, 3], np.radians(90.0), np.random.default_rng(0))   # its length kept
        cache.add_poses(name, [replace(bad, T=T, inliers=15)], set(plan.requested))
        finalize_drive(cache, plan, params)
        filtered = {(p.target, p.source): p for _, p in cache.poses(name, "filtered")}
        smoothed = {(p.target, p.source): p for _, p in cache.poses(name, "smoothed")}
        assert filtered[(4, 5)].status == PoseStatus.REJECTED_BY_DIRECTION
        assert [pair for pair, p in filtered.items() if p.status != PoseStatus.OK] == [(4, 5)]
        assert smoothed[(4, 5)].status == PoseStatus.SMOOTHED and "rejected_by_direction" in smoothed[(4, 5)].reason
        # with the rules blind to it, the robust pass of the graph drops it instead
        blind = replace(params.rejection, direction_deg=180.0, consistency_m=100.0, consistency_deg=180.0)
        finalize_drive(cache, plan, replace(params, rejection=blind))
        smoothed = {(p.target, p.source): p for _, p in cache.poses(name, "smoothed")}
        assert smoothed[(4, 5)].status == PoseStatus.DROPPED_BY_SMOOTHING and smoothed[(4, 5)].usable
        assert "standard deviations" in smoothed[(4, 5)].reason
        assert [pair for pair, p in smoothed.items() if p.status != PoseStatus.OK] == [(4, 5)]
    gt = synthetic_ground_truth(synth10)["T_world_cam"]
    assert translation_error(smoothed[(4, 5)].T, relative(gt[4], gt[5])) < 0.05
    rc, out, _ = _cli(capsys, "poses", "eval", "--cache", str(path), "--json")
    flagged = json.loads(out)["flagged"]
    assert rc == 0 and [(f["target"], f["source"], f["stage"], f["status"]) for f in flagged] == [
        (4, 5, "smoothed", "dropped_by_smoothing")]
    assert flagged[0]["pnp_translation_m"] > 1.0           # the pose set aside was wrong
    rc, out, _ = _cli(capsys, "poses", "eval", "--cache", str(path))
    assert rc == 0 and "pairs set aside (1)" in out and "dropped_by_smoothing" in out
    rc, out, _ = _cli(capsys, "poses", "export", "--cache", str(path), "--format", "json")
    row = next(r for r in json.loads(out) if (r["target"], r["source"]) == (4, 5))
    assert row["status"] == "dropped_by_smoothing" and "standard deviations" in row["reason"]


# --- 2. the real drive against OXTS ------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_cache(real_pose_cache) -> Path:
    """The session's pose cache of the real drive: README.md's ``lidartouch poses build`` (4 beams, pairs
    t -> t+-1, the +-2 pairs in the graph; tests/conftest.py)."""
    return real_pose_cache


def test_real_drive_every_pair_usable_and_accurate_against_oxts(real_cache, capsys) -> None:
    rc, out, _ = _cli(capsys, "poses", "eval", "--cache", str(real_cache), "--reference", "oxts", "--json")
    assert rc == 0
    m = json.loads(out)["methods"]
    assert m["pnp"]["pairs"] == m["smoothed"]["pairs"] == 98
    s = m["smoothed"]
    assert s["usable"] == 98
    assert s["t_median_m"] <= 0.08 and s["t_p90_m"] <= 0.20 and s["t_above_threshold"] == 0 and s["threshold_m"] == 0.5
    assert s["t_max_m"] < 0.5
    # smoothing may not make it worse than raw PnP, and the official recipe (docs/geometry.md) is far behind
    assert s["t_p90_m"] <= m["pnp"]["t_p90_m"] + 1e-9
    assert m["pnp"]["t_median_m"] < 0.15
    assert 0.95 < s["ratio_median"] < 1.1
    rc, table, _ = _cli(capsys, "poses", "eval", "--cache", str(real_cache), "--reference", "oxts")
    assert [line.split()[0] for line in table.splitlines() if line.split()[:1] in (["pnp"], ["filtered"],
                                                                                   ["smoothed"])] == \
        ["pnp", "filtered", "smoothed"]


def test_real_cache_export_formats(real_cache, tmp_path, capsys) -> None:
    rc, out, _ = _cli(capsys, "poses", "export", "--cache", str(real_cache), "--format", "json")
    rows = json.loads(out)
    assert rc == 0 and len(rows) == 98
    r = rows[0]
    assert set(r) == {"drive", "target", "source", "T", "status", "method", "inliers", "reason"}
    T = np.array(r["T"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1]) and r["method"] == "smoothed"
    # forward motion: the target camera sits ~1 m behind the next frame's camera
    fwd = next(x for x in rows if x["source"] == x["target"] + 1)
    assert 0.8 < -np.array(fwd["T"])[2, 3] < 1.3
    rc, out, _ = _cli(capsys, "poses", "export", "--cache", str(real_cache), "--format", "json", "--method", "pnp")
    assert {x["method"] for x in json.loads(out)} == {"pnp"}
    kitti = tmp_path / "traj.txt"
    assert _cli(capsys, "poses", "export", "--cache", str(real_cache), "--format", "kitti", "--out", str(kitti))[0] == 0
    lines = kitti.read_text().splitlines()
    assert len(lines) == 51 and all(len(x.split()) == 12 for x in lines)
    first = np.array(lines[0].split(), float).reshape(3, 4)
    assert np.allclose(first, np.eye(4)[:3])
    last = np.array(lines[-1].split(), float).reshape(3, 4)
    assert 45 < np.linalg.norm(last[:, 3]) < 60          # ~1.07 m x 50 steps
    rc, out, _ = _cli(capsys, "poses", "export", "--cache", str(real_cache), "--format", "tum")
    tum = [x.split() for x in out.splitlines() if x and not x.startswith("#")]
    assert len(tum) == 51 and all(len(x) == 8 for x in tum)
    stamps = [float(x[0]) for x in tum]
    assert np.all(np.diff(stamps) > 0.09) and np.all(np.diff(stamps) < 0.11)


def test_cache_built_with_other_settings_is_refused(real_cache, real_drive_path, capsys) -> None:
    rc, _, err = _build(capsys, real_drive_path, real_cache, "--beams", "8")
    assert rc == 2 and "other settings" in err and "--rebuild" in err
    with PoseCache(real_cache) as cache:
        assert len(cache.poses(None, "pnp")) == 98


def test_rerun_of_a_finished_build_computes_nothing(synth_root, tmp_path) -> None:
    params = PoseBuildParams()
    drive = open_drive(synth_root)
    with PoseCache(tmp_path / "c.sqlite", params.to_dict()) as cache:
        first = build_poses([plan_drive(drive, params)], cache, params)
        before = cache.dump()
        again = build_poses([plan_drive(drive, params)], cache, params)
        assert first[0].computed == 8 and again[0].computed == 0
        assert cache.dump() == before


# --- 4. faults -------------------------------------------------------------------------------------------

def test_broken_inputs_fail_their_pairs_only_and_are_filled(synth10, tmp_path, capsys) -> None:
    root = tmp_path / "broken"
    shutil.copytree(synth10.parents[1], root)
    drive = open_drive(root)
    drive.image_path(3).unlink()                                  # missing image
    drive.image_path(6).write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))  # corrupt PNG
    drive.scan_path(8).write_bytes(b"")                           # empty scan
    cache_path = tmp_path / "c.sqlite"
    rc, _out, err = _build(capsys, drive.path, cache_path, "--workers", "1")
    assert rc == 0
    with PoseCache(cache_path) as cache:
        pnp = {(p.target, p.source): p for _, p in cache.poses(None, "pnp")}
        smoothed = {(p.target, p.source): p for _, p in cache.poses(None, "smoothed")}
    bad = {k: p for k, p in pnp.items() if p.status == PoseStatus.INPUT_ERROR}
    assert set(bad) == {(2, 3), (3, 2), (3, 4), (4, 3), (5, 6), (6, 5), (6, 7), (7, 6), (8, 7), (8, 9)}
    assert "0000000003.png" in bad[(2, 3)].reason and "not found" in bad[(2, 3)].reason
    assert "0000000006.png" in bad[(5, 6)].reason and "decodable" in bad[(5, 6)].reason
    assert "0000000008.bin" in bad[(8, 9)].reason and "empty" in bad[(8, 9)].reason
    assert all(pnp[k].status == PoseStatus.OK for k in pnp.keys() - bad.keys())
    assert all(smoothed[k].status == PoseStatus.SMOOTHED and smoothed[k].T is not None for k in bad)
    assert "input_error" in err and "0000000006.png" in err


def _pnp_rows(cache: Path) -> int:
    try:
        with sqlite3.connect(f"file:{cache}?mode=ro", uri=True, timeout=1) as db:
            return db.execute("SELECT COUNT(*) FROM poses WHERE method = 'pnp'").fetchone()[0]
    except sqlite3.OperationalError:
        return 0


def test_killed_build_resumes_to_the_same_cache(synth10, tmp_path, capsys) -> None:
    args = ["poses", "build", "--drive", str(synth10), "--workers", "1", "--chunk-size", "1", "-q"]
    whole = tmp_path / "whole.sqlite"
    assert main([*args, "--cache", str(whole)]) == 0
    killed = tmp_path / "killed.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "api.cli.main", *args, "--cache", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while _pnp_rows(killed) < 6 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    partial = _pnp_rows(killed)
    assert 6 <= partial < 16, "the build was not killed half way"
    with PoseCache(killed) as cache:
        assert cache.poses(None, "smoothed") == []
    assert main([*args, "--cache", str(killed)]) == 0
    with PoseCache(whole) as a, PoseCache(killed) as b:
        assert a.dump() == b.dump()
        assert len(a.poses(None, "smoothed")) == 16


def test_ray_executor_gives_the_local_poses(synth_root, tmp_path, capsys) -> None:
    pytest.importorskip("ray") if os.environ.get("CI", "").lower() != "true" else None
    local, ray_cache = tmp_path / "local.sqlite", tmp_path / "ray.sqlite"
    assert _build(capsys, synth_root, local, "--workers", "2", "--chunk-size", "2")[0] == 0
    assert _build(capsys, synth_root, ray_cache, "--workers", "2", "--chunk-size", "2", "--executor", "ray")[0] == 0
    with PoseCache(local) as a, PoseCache(ray_cache) as b:
        assert len(a.poses(None, "pnp")) == 8
        assert a.dump() == b.dump()
