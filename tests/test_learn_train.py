"""Training end to end: configs, exact resume after a kill, DDP on the CPU, predict and evaluate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from eigen_reference import frame_metrics, mean_metrics

from api.cli.main import main
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.kitti.depth_png import read_depth_png
from geoservice.kitti.drive import open_drive
from learn.checkpoint import ModelSpec, load_checkpoint
from learn.config import ConfigError, load_config
from learn.deploy.inference import DepthPredictor
from learn.networks import NETWORKS
from learn.training.objective import Objective, lidar_term, photometric_term, smoothness_term, supervised_term
from learn.training.runlog import read_metrics
from learn.training.schedule import lr_factor

REPO = Path(__file__).resolve().parents[1]
# Where the network does not matter (resume, DDP): the smallest one, the camera-only Monodepth2 (half the
# parameters of Monodepth2-L, so half the checkpoint to write), with the config's LiDAR supervision.
SMALLEST_NETWORK = ["--set", "model.arch=monodepth2"]
SMALL = ["--height", "64", "--width", "192", "--set", "data.batch_size=2", "--set", "run.log_every=1",
         "--set", "run.bn_recalibration_batches=2", "-q"]


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_config_builds_its_network_and_objective(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.data.height % 32 == 0 and cfg.name
    spec = ModelSpec.of(cfg)
    torch.manual_seed(0)
    net = spec.build()   # in training mode: the batch norms of an untrained network have no statistics yet
    inner = net.inner if spec.needs_prior else net
    assert type(inner) is NETWORKS[cfg.model.arch]
    assert (net.min_depth, net.max_depth) == (cfg.model.min_depth, cfg.model.max_depth)
    image = torch.rand(1, 3, 64, 64)
    sparse = torch.zeros(1, 1, 64, 64)
    sparse[..., 40::8, ::3] = 20.0
    if spec.needs_prior:
        sparse = torch.cat([sparse, torch.full_like(sparse, 20.0)], dim=1)
    K = torch.tensor([[[37.0, 0.0, 32.0], [0.0, 123.0, 32.0], [0.0, 0.0, 1.0]]])
    with torch.no_grad():
        disps = net(image, sparse if spec.needs_lidar else None, K)
    assert disps[0].shape == (1, 1, 64, 64) and all(((d > 0) & (d < 1)).all() for d in disps)
    # The loss terms the config names (paper, Table 5): its data term, smoothness when weighted.
    objective = Objective(cfg.loss)
    want = supervised_term if cfg.loss.supervised_gt else photometric_term if cfg.loss.lidar == "none" else lidar_term
    assert objective.terms[0] is want
    assert (smoothness_term in objective.terms) == (cfg.loss.smoothness > 0)
    assert spec.depth_scale == 1 / cfg.pose.translation_scale


def test_overrides_and_errors_name_the_key(tmp_path) -> None:
    cfg = load_config(REPO / "configs" / "lidartouch_monodepth2l.yaml",
                      ["optim.lr=2e-4", "loss.lidar=hinted", "data.source_offsets=[-2, 2]"])
    assert cfg.optim.lr == 2e-4 and cfg.loss.lidar == "hinted" and cfg.data.source_offsets == [-2, 2]
    with pytest.raises(ConfigError, match=r"data\.height"):
        load_config(None, ["data.height=100"])
    with pytest.raises(ConfigError, match=r"loss\.lidar"):
        load_config(None, ["loss.lidar=sometimes"])
    with pytest.raises(ConfigError, match="nonsense"):
        load_config(None, ["model.nonsense=1"])
    with pytest.raises(ConfigError, match="pose"):
        load_config(None, ["loss.imu=0.05"])  # the IMU loss needs a pose network
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_schedules_halve_halfway_in_steps_or_in_time() -> None:
    paper = load_config(None, ["optim.schedule=paper"])
    assert [lr_factor(paper, s, 100, 10) for s in (0, 49, 50, 99)] == [1.0, 1.0, 0.5, 0.5]
    # With a time budget, half the budget spent is halfway even when few of the steps are done.
    assert lr_factor(paper, 3, 100, 10, time_fraction=0.49) == 1.0
    assert lr_factor(paper, 3, 100, 10, time_fraction=0.5) == 0.5
    official = load_config(None, ["optim.schedule=official", "optim.epochs=30"])
    assert lr_factor(official, 149, 300, 10) == 1.0
    assert lr_factor(official, 150, 300, 10) == pytest.approx(0.1)
    assert lr_factor(official, 2, 300, 10, time_fraction=0.5) == pytest.approx(0.1)
    assert lr_factor(official, 2, 300, 10, time_fraction=0.99) == pytest.approx(0.1)


def _train(drive: Path, out: Path, *extra: str) -> int:
    return main(["train", "--config", str(REPO / "configs" / "lidartouch_monodepth2l.yaml"), "--drive", str(drive),
                 "--out", str(out), "--workers", "1", *SMALL, *extra])


def test_train_writes_run_folder_and_loss_goes_down(tiny_drive, tmp_path) -> None:
    out = tmp_path / "run"
    # lr 3e-4: at 1e-3 Adam's first steps (every weight moves by the learning rate) overshoot to the far
    # end of the depth range, and 8 steps do not bring it back.
    assert _train(tiny_drive, out, "--max-steps", "8", "--set", "optim.lr=3e-4") == 0
    assert (out / "config.yaml").exists() and (out / "checkpoints" / "last.pt").exists()
    assert (out / "checkpoints" / "best.pt").exists() and (out / "poses.sqlite").exists()
    assert list((out / "tensorboard").iterdir())
    log = read_metrics(out)
    assert [r["step"] for r in log] == list(range(1, 9))
    assert np.mean([r["train/lidar"] for r in log[-3:]]) < np.mean([r["train/lidar"] for r in log[:3]])
    assert all(0.5 < r["diag/pose_translation_m"] < 2.0 for r in log)   # metric PnP poses reach the loss
    assert {"diag/median_disp_lidar", "diag/median_disp_no_lidar", "train/photometric"} <= set(log[0])
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt.spec.height == 64 and ckpt.spec.needs_lidar and ckpt.state.step == 8 and ckpt.state.resumable


def test_best_pt_holds_what_inference_needs_and_refuses_to_resume(tiny_drive, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert _train(tiny_drive, out, "--max-steps", "2", *SMALLEST_NETWORK) == 0
    best, last = out / "checkpoints" / "best.pt", out / "checkpoints" / "last.pt"
    b, a = load_checkpoint(best), load_checkpoint(last)
    assert b.state.optimizer is None and b.state.scheduler is None and not b.state.resumable
    assert a.state.resumable and b.state.step <= a.state.step
    # Adam's two moments per weight are what last.pt holds on top of the weights.
    assert best.stat().st_size < 0.45 * last.stat().st_size
    # What predict and serve load.
    predictor = DepthPredictor.load(best, "cpu", "fp32")
    assert predictor.step == b.state.step
    from api.service.model import DepthModel

    model = DepthModel.load(best)
    assert model.info["step"] == b.state.step
    model.close()
    # A run whose last.pt is a best.pt is refused, naming the file to resume from.
    best.replace(last)
    capsys.readouterr()
    assert _train(tiny_drive, out, "--max-steps", "4", *SMALLEST_NETWORK) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds the weights only" in err
    assert f"resume from the run's last.pt ({last})" in err


def test_killed_run_resumes_to_the_same_weights(tiny_drive, pose_cache_of, tmp_path) -> None:
    common = ["--max-steps", "6", "--set", "run.checkpoint_every=2", "--pose-cache", str(pose_cache_of(tiny_drive)),
              *SMALLEST_NETWORK]
    whole = tmp_path / "whole"
    assert _train(tiny_drive, whole, *common) == 0
    killed = tmp_path / "killed"
    args = ["train", "--config", str(REPO / "configs" / "lidartouch_monodepth2l.yaml"), "--drive", str(tiny_drive),
            "--out", str(killed), *SMALL, *common]
    proc = subprocess.Popen([sys.executable, "-m", "api.cli.main", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    last = killed / "checkpoints" / "last.pt"
    try:
        deadline = time.monotonic() + 300
        while not last.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    stopped_at = load_checkpoint(last).state.step
    assert stopped_at < 6, "the run was not killed before its end"
    assert main(args) == 0
    a = load_checkpoint(whole / "checkpoints" / "last.pt")
    b = load_checkpoint(last)
    assert b.state.step == 6
    for k, v in a.model.items():
        assert torch.equal(v, b.model[k]), k
    la = {r["step"]: r["train/loss"] for r in read_metrics(whole)}
    lb = {r["step"]: r["train/loss"] for r in read_metrics(killed)}
    assert all(la[s] == lb[s] for s in range(stopped_at + 1, 7))


def test_ddp_two_processes_match_one_process(tiny_drive, pose_cache_of, tmp_path) -> None:
    one = tmp_path / "one"
    common = ["--max-steps", "3", "--set", "data.batch_size=4", "--set", "data.flip_prob=0",
              "--set", "data.jitter=false", "--pose-cache", str(pose_cache_of(tiny_drive)), *SMALLEST_NETWORK]
    cmd = ["train", "--config", str(REPO / "configs" / "lidartouch_monodepth2l.yaml"), "--drive", str(tiny_drive),
           *SMALL, *common]
    assert main([*cmd, "--out", str(one)]) == 0
    two = tmp_path / "two"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                        str(29500 + os.getpid() % 1000), "-m", "api.cli.main", *cmd, "--out", str(two)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    l1 = [x["train/loss"] for x in read_metrics(one)]
    l2 = [x["train/loss"] for x in read_metrics(two)]
    assert len(l1) == len(l2) == 3
    # The same global batch: the losses differ only by batch-norm statistics over 2 instead of 4
    # samples and by the per-process normalisation of the masked means.
    assert abs(l2[0] - l1[0]) / l1[0] < 0.05
    # Both runs start from the same seeded weights and take the same steps on the same batches.
    assert all(abs(b - a) / a < 0.05 for a, b in zip(l1, l2, strict=True)), (l1, l2)
    ckpt_two = load_checkpoint(two / "checkpoints" / "last.pt")
    assert ckpt_two.state.step == 3
    torch.manual_seed(0)
    init = ckpt_two.spec.build().state_dict()
    assert any(not torch.equal(init[k], v) for k, v in ckpt_two.model.items() if v.dtype.is_floating_point)


def test_predict_and_evaluate_cli(tiny_drive, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert _train(tiny_drive, out, "--max-steps", "2") == 0
    ckpt = out / "checkpoints" / "last.pt"
    image = tiny_drive / "image_02" / "data" / "0000000002.png"
    scan = tiny_drive / "velodyne_points" / "data" / "0000000002.bin"
    calib = tiny_drive.parent
    depth_png = tmp_path / "d.png"
    assert main(["predict", "--checkpoint", str(ckpt), "--image", str(image), "--scan", str(scan), "--calib",
                 str(calib), "--out", str(depth_png), "--preview"]) == 0
    depth = read_depth_png(depth_png)
    drive = open_drive(tiny_drive)
    predictor = DepthPredictor.load(ckpt, "cpu", "auto")   # predict's default precision
    want = predictor.predict(drive.image(2), predictor.drive_lidar(drive, 2), drive.calibration.K)
    # The PNG holds the predictor's depth at the image's size, to its 1/256 m.
    assert depth.shape == want.shape == (64, 192) and np.abs(depth - want).max() <= 0.5 / 256 + 1e-6
    assert (tmp_path / "d.preview.png").exists()
    capsys.readouterr()
    assert main(["predict", "--checkpoint", str(ckpt), "--image", str(image), "--out", str(depth_png)]) == 2
    assert "needs the LiDAR" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(ckpt), "--drive", str(tiny_drive), "--json", "--out",
                 str(tmp_path / "eval")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 6 and res["gt_sources"] == {"improved": 6}
    assert res["metric"]["count"] == 6
    # The numbers are those of the Eigen protocol written out plainly (tests/eigen_reference.py) on the
    # drive's exact depth PNGs.
    predictor, drive = DepthPredictor.load(ckpt, "cpu", "auto"), open_drive(tiny_drive)
    plain = mean_metrics([frame_metrics(predictor.predict(drive.image(f), frame_sparse_depth(
        drive, f, SparsifyParams(beams=4))[0]), read_depth_png(drive.depth_gt_path(f))) for f in range(6)])
    for k, v in plain.items():
        assert res["metric"][k] == pytest.approx(v, rel=1e-6), k
    assert set(res["cdr"]) == {f"{t / 10:.1f}" for t in range(1, 11)}
    assert (tmp_path / "eval" / "cdr.png").exists() and (tmp_path / "eval" / "cdr.csv").exists()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["predict", "--checkpoint", str(bad), "--image", str(image), "--out", str(depth_png)]) == 2
