"""The ``lidartouch`` command line: info, sparsify, synth, demo; exit codes and one-line errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from api.cli.main import COMMANDS, main, parse_args
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import depth_to_uint16, read_depth_png, uint16_to_depth


def run_cli(*args) -> subprocess.CompletedProcess:
    exe = shutil.which("lidartouch") or os.path.join(os.path.dirname(sys.executable), "lidartouch")
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=600)


def test_console_script_help_lists_every_command(capsys):
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in COMMANDS:
        assert cmd in r.stdout
    leaves = [[c] for c in COMMANDS if c != "poses"] + [["poses", a] for a in ("build", "export", "eval")]
    for path in leaves:
        with pytest.raises(SystemExit) as done:
            parse_args([*path, "--help"])
        assert done.value.code == 0
        text = capsys.readouterr().out
        usage, _, rest = text.partition("\n\n")
        assert usage.startswith(f"usage: lidartouch {' '.join(path)}") and rest.strip(), path   # a description
        assert text.count("--") >= 2, path


# What the command runs with once entry() has imported it: the collector back on, and the imports' objects
# (torch's) frozen out of its passes.
ENTRY_PROBE = """
import gc, sys
import api.cli.main as cli
cli.run_command = lambda args: print(gc.isenabled(), "torch" in sys.modules, gc.get_freeze_count()) or 0
sys.argv = ["lidartouch", "predict", "--checkpoint", "m.pt", "--image", "i.png", "--out", "o.png"]
cli.entry()
"""


def test_the_command_runs_with_the_collector_on_and_its_imports_frozen():
    r = subprocess.run([sys.executable, "-c", ENTRY_PROBE], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    enabled, torch_imported, frozen = r.stdout.split()
    assert enabled == "True" and torch_imported == "True"
    assert int(frozen) > 100_000    # torch's objects, not only the interpreter's own


def test_info_json_on_the_real_drive(real_drive_path, capsys):
    assert main(["info", "--drive", str(real_drive_path), "--json", "-q"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 51 and info["oxts_records"] == 51 and info["timestamps"] == 51
    assert set(info["rings_per_scan"].values()) == {64}
    assert info["calibration"]["fx"] == 721.5377 and info["calibration"]["image_size"] == [1242, 375]


def test_info_text(real_drive_path, capsys):
    assert main(["info", "--drive", str(real_drive_path), "-q"]) == 0
    out = capsys.readouterr().out
    assert "64 rings in 51 scans" in out and "1242x375" in out


def test_sparsify_real_drive_and_resume(real_drive_path, real_drive, tmp_path, capsys):
    out = tmp_path / "sparse"
    assert main(["sparsify", "--drive", str(real_drive_path), "--beams", "4", "--out", str(out),
                 "--workers", "2", "-q"]) == 0
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 51 and pngs[0].name == "0000000000.png"
    summary = json.loads((out / "summary.json").read_text())
    assert [e["frame"] for e in summary] == list(range(51))
    assert all(e["rings"] == 64 and e["beams_in_image"] == 3 for e in summary)
    assert all(e["points_in_image"] > 800 for e in summary)
    d = read_depth_png(pngs[10])
    # The PNG is the library's sparse depth of that frame, to the format's 1/256 m.
    sd, counts = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))
    assert d.shape == (375, 1242) and {k: summary[10][k] for k in counts} == counts
    np.testing.assert_array_equal(d, uint16_to_depth(depth_to_uint16(sd.depth)))
    mtime = pngs[5].stat().st_mtime_ns
    capsys.readouterr()
    assert main(["sparsify", "--drive", str(real_drive_path), "--out", str(out), "-q"]) == 0
    table = capsys.readouterr().out.splitlines()[2:]   # below the header and its rule
    rerun = {line.rsplit(None, 1)[0].strip(): line.rsplit(None, 1)[1] for line in table}
    assert (rerun["frames written"], rerun["frames skipped (already done)"], rerun["frames failed"]) == ("0", "51", "0")
    assert pngs[5].stat().st_mtime_ns == mtime
    # other settings into the same folder are refused, not mixed
    assert main(["sparsify", "--drive", str(real_drive_path), "--beams", "8", "--out", str(out), "-q"]) == 2
    assert "other settings" in capsys.readouterr().err


def test_sparsify_motion_compensation(real_drive_path, real_drive, tmp_path):
    out = tmp_path / "mc"
    assert main(["sparsify", "--drive", str(real_drive_path), "--out", str(out), "--motion-compensation",
                 "--workers", "1", "-q"]) == 0
    plain = tmp_path / "plain"
    assert main(["sparsify", "--drive", str(real_drive_path), "--out", str(plain), "--workers", "1", "-q"]) == 0
    a, b = read_depth_png(out / "0000000050.png"), read_depth_png(plain / "0000000050.png")
    assert (a > 0).sum() > 800  # the last frame too (the official recipe saves zeros there)
    # Each is the library's depth of that frame, the one with the sweep's motion undone from the OXTS.
    imu = real_drive.oxts().imu_poses()
    for png, mc in ((a, True), (b, False)):
        sd, _ = frame_sparse_depth(real_drive, 50, SparsifyParams(beams=4, motion_compensation=mc), imu)
        np.testing.assert_array_equal(png, uint16_to_depth(depth_to_uint16(sd.depth)))
    assert not np.array_equal(a, b)


def _drive_with_broken_scan(real_drive, tmp_path, frames=(0, 1, 2, 3), broken=2, how="truncate"):
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0009_sync"
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(real_drive.path.parent / name, date)
    for f in frames:
        dst = drive / "velodyne_points" / "data" / f"{f:010d}.bin"
        data = real_drive.scan_path(f).read_bytes()
        if f == broken:
            data = data[:-5] if how == "truncate" else b""
        dst.write_bytes(data)
    return drive


@pytest.mark.parametrize("how, problem", [("truncate", "not a multiple of 16"), ("empty", "empty scan")])
def test_sparsify_finishes_the_others_and_lists_the_broken_scan(real_drive, tmp_path, how, problem):
    drive = _drive_with_broken_scan(real_drive, tmp_path, how=how)
    out = tmp_path / "out"
    r = run_cli("sparsify", "--drive", drive, "--out", out, "--workers", "2", "-q")
    assert r.returncode == 1
    assert sorted(p.name for p in out.glob("*.png")) == ["0000000000.png", "0000000001.png", "0000000003.png"]
    err = [line for line in r.stderr.splitlines() if "failed" in line]
    assert len(err) == 1 and "0000000002.bin" in err[0] and problem in err[0]
    summary = json.loads((out / "summary.json").read_text())
    assert [e["frame"] for e in summary] == [0, 1, 2, 3] and "error" in summary[2]
    # fixed and run again: only the broken frame is done
    shutil.copy(real_drive.scan_path(2), drive / "velodyne_points" / "data")
    r = run_cli("sparsify", "--drive", drive, "--out", out, "-q")
    assert r.returncode == 0 and len(list(out.glob("*.png"))) == 4
    assert "error" not in json.loads((out / "summary.json").read_text())[2]


def test_missing_calibration_is_a_one_line_error(real_drive, tmp_path):
    drive = _drive_with_broken_scan(real_drive, tmp_path, broken=-1)
    (drive.parent / "calib_velo_to_cam.txt").unlink()
    r = run_cli("sparsify", "--drive", drive, "--out", tmp_path / "o", "-q")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "calib_velo_to_cam.txt" in lines[0] and "not found" in lines[0]


def test_malformed_calibration_is_a_one_line_error(real_drive, tmp_path):
    drive = _drive_with_broken_scan(real_drive, tmp_path, broken=-1)
    cam = drive.parent / "calib_cam_to_cam.txt"
    cam.write_text(cam.read_text().replace("P_rect_02: 7.215377e+02", "P_rect_02: nan"))
    r = run_cli("info", "--drive", drive, "-q")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "calib_cam_to_cam.txt: P_rect_02" in r.stderr


def test_info_check_reports_an_unreadable_image(real_drive, tmp_path):
    drive = _drive_with_broken_scan(real_drive, tmp_path, broken=-1)
    img_dir = drive / "image_02" / "data"
    img_dir.mkdir(parents=True)
    for f in (0, 1):
        shutil.copy(real_drive.image_path(f), img_dir)
    (img_dir / "0000000001.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    r = run_cli("info", "--drive", drive, "--check", "-q")
    assert r.returncode == 1
    assert "0000000001.png: not a decodable image" in r.stdout + r.stderr


def test_non_finite_points_are_reported_and_dropped(real_drive, tmp_path, capsys):
    drive = _drive_with_broken_scan(real_drive, tmp_path, broken=-1)
    p = drive / "velodyne_points" / "data" / "0000000001.bin"
    pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)
    pts[:3, 1] = np.nan
    pts.tofile(p)
    assert main(["sparsify", "--drive", str(drive), "--out", str(tmp_path / "o"), "--workers", "1", "-q"]) == 0
    err = capsys.readouterr().err
    assert "0000000001.bin: 3 non-finite points dropped" in err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary[1]["dropped_nonfinite"] == 3 and summary[0]["dropped_nonfinite"] == 0


def test_synth_cli_writes_both_layouts(tmp_path):
    r = run_cli("synth", tmp_path / "s", "--frames", "2", "--seed", "3", "--width", "256", "--height", "80",
                "--lead-vehicles", "1", "--layout", "odometry", "-q")
    assert r.returncode == 0, r.stderr
    seq = tmp_path / "s" / "sequences" / "01"
    assert r.stdout.strip() == str(seq)
    assert (tmp_path / "s" / "poses" / "01.txt").read_text().count("\n") == 2
    assert len(list((seq / "velodyne").glob("*.bin"))) == 2 and (seq / "calib.txt").exists()
    r = run_cli("synth", tmp_path / "s", "--frames", "2", "--layout", "odometry", "-q")
    assert r.returncode == 2 and "already exists" in r.stderr
    r = run_cli("synth", tmp_path / "s", "--frames", "0")
    assert r.returncode == 2 and "--frames" in r.stderr


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = run_cli("demo", "--out", out, "--frames", "6", "--train-steps", "3", "-q")
    assert r.returncode == 0, r.stderr
    assert "within 1 cm" in r.stdout and "sparsify to 4 beams" in r.stdout
    assert "smoothed  8/8" in r.stdout                       # every requested pair has a pose
    assert "POST /v1/depth?format=json" in r.stdout and "-> 200" in r.stdout
    assert "POST /v1/pose (target 3, source 4) -> 200: status ok" in r.stdout
    assert (out / "cdr.png").exists() and (out / "run" / "checkpoints" / "last.pt").exists()
    assert read_depth_png(next(out.glob("depth_*[0-9].png"))).shape == (375, 1242)


def test_poses_build_band_option(capsys):
    from api.cli.poses import build_params

    def band(*extra: str):
        return build_params(parse_args(["poses", "build", "--drive", "D", "--cache", "c", *extra])).features.band_deg

    assert band() == 7.0 and band("--band-deg", "none") is None and band("--band-deg", "4.5") == 4.5
    for bad in ("abc", "95"):
        with pytest.raises(SystemExit) as exc:
            parse_args(["poses", "build", "--drive", "D", "--cache", "c", "--band-deg", bad])
        assert exc.value.code == 2
        assert "--band-deg" in capsys.readouterr().err
