"""The paper's protocol from a KITTI root: train on a split's frames, validate, evaluate a split against
KITTI's annotated depth tree or the projected 64-beam scan."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from eigen_reference import frame_metrics, mean_metrics, velodyne_depth

from api.cli.main import main
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import read_depth_png, write_depth_png
from geoservice.kitti.drive import open_drive
from geoservice.poses.cache import PoseCache
from learn.checkpoint import Checkpoint, ModelSpec, load_checkpoint, save_checkpoint
from learn.config import load_config
from learn.deploy.inference import DepthPredictor
from learn.training.runlog import read_metrics

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--height", "64", "--width", "192", "--set", "data.batch_size=2", "--set", "run.log_every=1",
         "--set", "run.bn_recalibration_batches=1", "-q"]


def _link_tree(src: Path, dst: Path, skip: set[Path] = frozenset()) -> None:
    """``dst`` mirrors ``src`` file by file as symlinks, leaving out the files in ``skip``."""
    for path in src.rglob("*"):
        if path.is_file() and path not in skip:
            target = dst / path.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.symlink(path, target)


def _split(path: Path, drive: str, frames) -> Path:
    path.write_text("".join(f"{drive}/image_02/data/{f:010d}.png\n" for f in frames))
    return path


@pytest.fixture(scope="module")
def real_root(data_root: Path, tmp_path_factory) -> tuple[Path, str]:
    """A KITTI raw root made of symlinks to the real excerpt, with frame 5's scan left out."""
    date = data_root / "kitti_raw" / "2011_09_26"
    root = tmp_path_factory.mktemp("kitti_root")
    name = "2011_09_26/2011_09_26_drive_0009_sync"
    _link_tree(date, root / "2011_09_26",
               {date / "2011_09_26_drive_0009_sync" / "velodyne_points" / "data" / "0000000005.bin"})
    return root, name


@pytest.fixture(scope="module")
def synth_split_root(synthetic_drive, tmp_path_factory) -> tuple[Path, Path, Path]:
    """A synthetic drive twice: with its exact depth PNGs inside (for --drive), and under a KITTI root
    whose depth PNGs were moved into an annotated tree ``gt/train/<drive>/proj_depth`` (as KITTI ships
    them). Returns (drive with depth, KITTI root, annotated root)."""
    base = tmp_path_factory.mktemp("synth_split")
    drive = synthetic_drive(frames=6, seed=5, width=192, height=64, lead_vehicles=1)
    root = base / "root"
    shutil.copytree(drive.parents[1], root)
    moved = root / drive.relative_to(drive.parents[1])
    gt = base / "annotated"
    (gt / "train" / moved.name).mkdir(parents=True)
    shutil.move(moved / "proj_depth", gt / "train" / moved.name / "proj_depth")
    return drive, root, gt


def _untrained_checkpoint(path: Path, height: int = 64, width: int = 192) -> Path:
    cfg = load_config(REPO / "configs" / "lidartouch_monodepth2l.yaml", [f"data.height={height}",
                                                                          f"data.width={width}"])
    spec = ModelSpec.of(cfg)
    save_checkpoint(path, Checkpoint(spec, cfg.model_dump(), spec.build().state_dict()))
    return path


def test_train_on_a_split_takes_exactly_its_frames_and_reports_the_missing_scan(real_root, tmp_path, capsys):
    root, name = real_root
    split = _split(tmp_path / "train.txt", name, [2, 3, 4, 5, 6, 7])
    out = tmp_path / "run"
    args = ["train", "--config", str(REPO / "configs" / "lidartouch_monodepth2l.yaml"), "--kitti-root", str(root),
            "--split", str(split), "--out", str(out), "--workers", "1", "--max-steps", "2", *SMALL]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "1 frames skipped" in captured.err and f"{name} 5" in captured.err
    assert f"{name} 5" in (out / "skipped.txt").read_text()
    assert any(line.split()[:2] == ["targets", "5"] for line in captured.out.splitlines())
    # The pose cache was built for exactly the split's usable targets (each with its two sources).
    with PoseCache(out / "poses.sqlite") as cache:
        pairs = {(p.target, p.source) for _, p in cache.poses(name, "pnp")}
    assert {t for t, _ in pairs} == {2, 3, 4, 6, 7}
    assert pairs == {(t, t + o) for t in (2, 3, 4, 6, 7) for o in (-1, 1)}
    assert load_checkpoint(out / "checkpoints" / "last.pt").state.step == 2


def test_evaluate_a_split_against_the_annotated_tree_equals_the_drive(synth_split_root, tmp_path, capsys):
    drive, root, gt = synth_split_root
    ckpt = _untrained_checkpoint(tmp_path / "m.pt")
    name = open_drive(drive).name
    assert main(["evaluate", "--checkpoint", str(ckpt), "--drive", str(drive), "--gt", "improved", "--json"]) == 0
    by_drive = json.loads(capsys.readouterr().out)
    split = _split(tmp_path / "test.txt", name, range(6))
    assert main(["evaluate", "--checkpoint", str(ckpt), "--kitti-root", str(root), "--split", str(split),
                 "--gt-root", str(gt), "--gt", "improved", "--json", "--out", str(tmp_path / "ev")]) == 0
    by_split = json.loads(capsys.readouterr().out)
    assert by_split["frames"] == by_drive["frames"] == 6 and by_split["gt_sources"] == {"improved": 6}
    for part in ("metric", "rescaled"):
        for k, v in by_drive[part].items():
            assert by_split[part][k] == pytest.approx(v, rel=1e-6, abs=1e-9), (part, k)
    with open(tmp_path / "ev" / "per_frame.csv") as f:
        assert [int(r["frame"]) for r in csv.DictReader(f)] == list(range(6))
    assert (tmp_path / "ev" / "cdr.csv").exists()   # the synthetic drive has instance masks

    # Exactly the listed frames; a listed frame without its annotated PNG is counted and listed.
    (gt / "train" / drive.name / "proj_depth" / "groundtruth" / "image_02" / "0000000004.png").rename(
        tmp_path / "hidden.png")
    try:
        split = _split(tmp_path / "some.txt", name, [1, 3, 4])
        assert main(["evaluate", "--checkpoint", str(ckpt), "--kitti-root", str(root), "--split", str(split),
                     "--gt-root", str(gt), "--gt", "improved", "--json", "--out", str(tmp_path / "ev2")]) == 0
    finally:
        (tmp_path / "hidden.png").rename(gt / "train" / drive.name / "proj_depth" / "groundtruth" / "image_02"
                                         / "0000000004.png")
    some = json.loads(capsys.readouterr().out)
    assert some["frames"] == 2 and some["metric"]["count"] == 2
    assert some["no_ground_truth"] == [{"drive": name, "frame": 4}]
    with open(tmp_path / "ev2" / "per_frame.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["frame"]), r["gt"]) for r in rows] == [(1, "improved"), (3, "improved"), (4, "none")]


def test_evaluate_velodyne_ground_truth_agrees_with_a_plain_computation(data_root, tmp_path, capsys):
    date = data_root / "kitti_raw" / "2011_09_26"
    name = "2011_09_26/2011_09_26_drive_0009_sync"
    frames = [0, 16, 32, 48]
    ckpt = _untrained_checkpoint(tmp_path / "m.pt")
    split = _split(tmp_path / "eigen.txt", name, frames)
    assert main(["evaluate", "--checkpoint", str(ckpt), "--kitti-root", str(data_root / "kitti_raw"),
                 "--split", str(split), "--gt", "velodyne", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["frames"] == 4 and got["gt_sources"] == {"velodyne": 4}

    predictor = DepthPredictor.load(ckpt, "cpu", "auto")   # what evaluate runs by default
    drive = open_drive(date / "2011_09_26_drive_0009_sync")
    per_frame = []
    for f in frames:
        sparse, _ = frame_sparse_depth(drive, f, SparsifyParams(beams=4))
        pred = predictor.predict(drive.image(f), sparse)
        per_frame.append(frame_metrics(pred, velodyne_depth(date, drive.scan_path(f), pred.shape[::-1])))
    for k, v in mean_metrics(per_frame).items():
        assert got["metric"][k] == pytest.approx(v, rel=1e-6), k


def test_best_checkpoint_follows_the_validation_metric_not_the_loss(tiny_drive, synthetic_drive, tmp_path, capsys):
    """Training on one synthetic drive, validated on another whose annotated depth is a quarter of the
    truth: the network (the smallest one; which does not matter here) fits the true depth more and more
    closely, so its training loss keeps falling while its validation AbsRel against the quarter-scale
    ground truth does not, and the two criteria pick different checkpoints."""
    train = tiny_drive
    val = synthetic_drive(frames=4, seed=4, width=192, height=64, lead_vehicles=1, drive_id=2)
    gt = tmp_path / "annotated" / "val" / val.name / "proj_depth" / "groundtruth" / "image_02"
    gt.mkdir(parents=True)
    for png in sorted((val / "proj_depth" / "groundtruth" / "image_02").glob("*.png")):
        write_depth_png(gt / png.name, read_depth_png(png) / 4)
    root = tmp_path / "root"
    _link_tree(train.parent, root / train.parent.name)   # the date folder: calibration and drive 1
    _link_tree(val, root / val.parent.name / val.name)
    out = tmp_path / "run"
    trains = _split(tmp_path / "t.txt", open_drive(train).name, range(1, 5))
    vals = _split(tmp_path / "v.txt", open_drive(val).name, range(4))
    assert main(["train", "--config", str(REPO / "configs" / "lidartouch_monodepth2l.yaml"), "--kitti-root",
                 str(root), "--split", str(trains), "--val-split", str(vals), "--gt-root", str(tmp_path / "annotated"),
                 "--out", str(out), "--workers", "1", "--max-steps", "12", "--set", "run.checkpoint_every=2",
                 "--set", "optim.lr=1e-3", "--set", "model.arch=monodepth2", *SMALL]) == 0
    assert "by val_abs_rel" in capsys.readouterr().out
    log = read_metrics(out)
    val_at = {r["step"]: r["val/abs_rel"] for r in log if "val/abs_rel" in r}
    assert sorted(val_at) == [2, 4, 6, 8, 10, 12] and all(r["val/frames"] == 4 for r in log if "val/frames" in r)
    loss = {r["step"]: r["train/loss"] for r in log if "train/loss" in r}
    window_loss = {s: np.mean([loss[k] for k in range(s - 1, s + 1)]) for s in val_at}
    best_val = min(val_at, key=val_at.get)
    assert best_val != min(window_loss, key=window_loss.get), "the two criteria agree: the test shows nothing"
    best = load_checkpoint(out / "checkpoints" / "best.pt")
    assert best.state.step == best_val and best.state.best_by == "val_abs_rel"
    assert best.state.best_loss == pytest.approx(val_at[best_val])
