"""What the project writes: JSON that strict parsers read (absent values are null, never NaN), files
with the mode the user's umask gives, and a sparsify journal that never trusts a damaged PNG."""

from __future__ import annotations

import json
import math
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest
from eigen_reference import frame_metrics, mean_metrics, velodyne_depth

from api.cli.main import main
from geoservice import jsonio
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.fileio import atomic_write_bytes, atomic_write_json, write_png
from geoservice.kitti.depth_png import read_depth_png, write_depth_png
from geoservice.types import PoseStatus
from learn.evaluation.cdr import plot_cdr, write_cdr_csv
from learn.training.runlog import RunLogger


def strict_loads(text: str):
    """json.loads that refuses NaN, Infinity and -Infinity (RFC 8259), as jq and browsers do."""
    def refuse(constant: str):
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


def test_strict_loads_refuses_what_python_json_writes() -> None:
    with pytest.raises(ValueError, match="NaN"):
        strict_loads(json.dumps({"x": math.nan}))


def test_jsonio_writes_null_for_absent_numbers() -> None:
    obj = {"nan": math.nan, "inf": [math.inf, -math.inf, 1.5], "np": np.float32("nan"), "arr": np.array([1.0, np.nan]),
           "int": np.int64(3), "bool": np.bool_(True), "tuple": (1, 2), "status": PoseStatus.SMOOTHED, 0.5: "key"}
    back = strict_loads(jsonio.dumps(obj))
    assert back == {"nan": None, "inf": [None, None, 1.5], "np": None, "arr": [1.0, None], "int": 3, "bool": True,
                    "tuple": [1, 2], "status": "smoothed", "0.5": "key"}
    with pytest.raises(TypeError, match="object is not JSON serialisable"):
        jsonio.dumps({"x": object()})


def test_evaluate_json_of_frames_without_masks_is_json(trained_checkpoint, real_drive, data_root, tmp_path,
                                                       capsys) -> None:
    from learn.deploy.inference import DepthPredictor

    frames = (0, 16, 32, 48)   # Eigen test frames of the drive
    split = tmp_path / "test.txt"
    split.write_text("".join(f"2011_09_26/{real_drive.path.name}/image_02/data/{f:010d}.png\n" for f in frames))
    assert main(["evaluate", "--checkpoint", str(trained_checkpoint), "--kitti-root", str(data_root / "kitti_raw"),
                 "--split", str(split), "--json", "-q"]) == 0
    out = strict_loads(capsys.readouterr().out)
    assert out["cdr_masks"] == 0 and set(out["cdr"].values()) == {None}   # no masks: no CDR, said as null
    assert out["metric"]["count"] == 4 and out["gt_sources"] == {"velodyne": 4}
    # The numbers are those of the Eigen protocol written out plainly (tests/eigen_reference.py).
    predictor = DepthPredictor.load(trained_checkpoint, "cpu", "auto")   # what evaluate runs by default
    per_frame = []
    for f in frames:
        pred = predictor.predict(real_drive.image(f), frame_sparse_depth(real_drive, f, SparsifyParams(beams=4))[0])
        per_frame.append(frame_metrics(pred, velodyne_depth(real_drive.path.parent, real_drive.scan_path(f),
                                                            pred.shape[::-1])))
    for k, v in mean_metrics(per_frame).items():
        assert out["metric"][k] == pytest.approx(v, rel=1e-6), k


def test_every_json_of_the_geometry_commands_is_json(synth_root, tmp_path, capsys) -> None:
    drive = str(synth_root)
    assert main(["info", "--drive", drive, "--json", "-q"]) == 0
    assert strict_loads(capsys.readouterr().out)["frames"] == 6
    out = tmp_path / "sparse"
    assert main(["sparsify", "--drive", drive, "--out", str(out), "-q"]) == 0
    assert len(strict_loads((out / "summary.json").read_text())) == 6
    assert strict_loads((out / "params.json").read_text())["beams"] == 4
    assert all(strict_loads(line)["png_bytes"] > 0 for line in (out / ".summary.jsonl").read_text().splitlines())
    cache = str(tmp_path / "poses.sqlite")
    assert main(["poses", "build", "--drive", drive, "--cache", cache, "--smooth", "none", "--workers", "1", "-q"]) == 0
    capsys.readouterr()
    assert main(["poses", "eval", "--cache", cache, "--json"]) == 0
    ev = strict_loads(capsys.readouterr().out)
    assert ev["methods"]["smoothed"]["usable"] == 0 and ev["methods"]["smoothed"]["t_median_m"] is None  # no graph
    assert main(["poses", "export", "--cache", cache, "--format", "json", "--method", "pnp"]) == 0
    rows = strict_loads(capsys.readouterr().out)
    assert len(rows) == 8 and {r["status"] for r in rows} <= {s.value for s in PoseStatus}
    assert strict_loads((synth_root / "2000_01_01" / "2000_01_01_drive_0001_sync" / "synth.json").read_text())


def test_the_training_log_is_json_with_a_nan_loss(tmp_path) -> None:
    log = RunLogger(tmp_path, enabled=True)
    log.scalars(1, {"train/loss": math.nan, "train/lr": 1e-4})
    log.close()
    assert strict_loads((tmp_path / "metrics.jsonl").read_text()) == {"step": 1, "train/loss": None, "train/lr": 1e-4}


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_written_files_carry_the_mode_of_the_umask(tmp_path, umask) -> None:
    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        write_depth_png(tmp_path / "d.png", np.ones((4, 5), np.float32))
        write_png(tmp_path / "p.png", np.zeros((4, 5, 3), np.uint8))
        write_cdr_csv(tmp_path / "cdr.csv", {"m": {0.5: 0.1}})
        plot_cdr(tmp_path / "cdr.png", {"m": {0.5: 0.1}})
        atomic_write_bytes(tmp_path / "a.bin", b"again")  # replacing a file gives the same mode
    finally:
        os.umask(old)
    files = sorted(p for p in tmp_path.iterdir())
    assert [p.name for p in files] == ["a.bin", "a.json", "cdr.csv", "cdr.png", "d.png", "p.png"]  # no temporaries
    assert {p.name: _mode(p) for p in files} == {p.name: 0o666 & ~umask for p in files}


def test_sparsify_redoes_a_journalled_frame_whose_png_is_damaged(synth_root, tmp_path, capsys) -> None:
    """A machine crash can leave a renamed PNG empty or cut short although its frame is journalled:
    the journal's size and CRC-32 find it, and only that frame is written again."""
    out = tmp_path / "s"
    args = ["sparsify", "--drive", str(synth_root), "--out", str(out), "--workers", "1", "-q"]
    assert main(args) == 0
    good = read_depth_png(out / "0000000002.png")
    (out / "0000000002.png").write_bytes(b"")
    data = (out / "0000000004.png").read_bytes()
    (out / "0000000004.png").write_bytes(data[: len(data) // 2])
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.png")}
    capsys.readouterr()
    assert main(args) == 0
    table = capsys.readouterr().out
    assert re.search(r"frames written\s+2\n", table) and re.search(r"frames skipped \(already done\)\s+4\n", table)
    np.testing.assert_array_equal(read_depth_png(out / "0000000002.png"), good)
    assert read_depth_png(out / "0000000004.png").shape == good.shape
    unchanged = [n for n, t in mtimes.items() if (out / n).stat().st_mtime_ns == t]
    assert sorted(unchanged) == ["0000000000.png", "0000000001.png", "0000000003.png", "0000000005.png"]
