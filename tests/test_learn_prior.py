"""Networks that start from the classical completion of their LiDAR (learn.networks.prior), the rings
held out of the input, and what a prior checkpoint predicts (docs/training.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from geoservice.depth.completion import complete, complete_points
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.geometry.projection import resize_pixels
from geoservice.kitti.drive import open_drive
from learn.checkpoint import Checkpoint, ModelSpec
from learn.config import ConfigError, LossConfig, load_config
from learn.data import DatasetConfig, DepthDataset, collate
from learn.data.augment import holdout_mask
from learn.data.resize import prior_map
from learn.deploy.inference import DepthPredictor
from learn.evaluation.metrics import MetricsAccumulator
from learn.networks.depth_net import PRIOR_ARCHS, build_depth_net
from learn.networks.prior import prior_at
from learn.training.objective import Objective, PoseInputs

REPO = Path(__file__).resolve().parents[1]


def _inputs(seed: int = 0, h: int = 64, w: int = 192) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(2, 3, h, w, generator=g)
    sparse = torch.zeros(2, 1, h, w)
    sparse[:, :, 40, ::3] = 5 + 20 * torch.rand(2, 1, len(range(0, w, 3)), generator=g)
    prior = 2 + 40 * torch.rand(2, 1, h, w, generator=g)
    return image, torch.cat([sparse, prior], dim=1)


@pytest.mark.parametrize("arch", PRIOR_ARCHS)
def test_a_bounded_prior_network_starts_near_its_prior_and_never_leaves_its_bound(arch: str) -> None:
    net = build_depth_net(arch, 18, 0.1, 100.0, "ground", 0.5).eval()
    image, lidar = _inputs()
    with torch.no_grad():
        disps = net(image, lidar)
        for d in disps:
            # Within a few per cent of the prior at every pixel of every output (its heads start small).
            expected = prior_at(lidar[:, 1:], d.shape[-2:])
            assert float((net.depth(d) / expected).log().abs().max()) < 0.05
        # Heads that push as hard as they can: the depth stays within e^+-0.5 of the prior.
        for head in net.disparity_heads():
            conv = [m for m in head.modules() if isinstance(m, torch.nn.Conv2d)][-1]
            conv.bias.fill_(50.0)
        far = net.depth(net(image, lidar)[0])
    ratio = far / lidar[:, 1:]
    assert torch.allclose(ratio, torch.full_like(ratio, float(np.exp(0.5))), rtol=1e-3)


def test_an_unbounded_prior_network_predicts_the_depth_itself() -> None:
    net = build_depth_net("s2d", 18, 0.1, 100.0, "ground", 0.0).eval()
    image, lidar = _inputs()
    with torch.no_grad():
        depth = net.depth(net(image, lidar)[0])
    # It starts where every network starts, the middle of its range, not at the prior.
    assert abs(np.log(float(depth.median()) / net.start_depth())) < np.log(1.5)
    assert float((depth - lidar[:, 1:]).abs().median()) > 5.0


def test_a_prior_is_refused_where_the_network_takes_none_and_its_input_is_checked() -> None:
    with pytest.raises(ValueError, match=r"model\.prior"):
        build_depth_net("acmnet", None, 0.1, 100.0, "ground", 0.5)
    with pytest.raises(ConfigError, match=r"model\.prior is built for monodepth2l, s2d, not nlspn"):
        load_config(None, ["model.arch=nlspn", "model.prior=ground"])
    net = build_depth_net("monodepth2l", 18, 0.1, 100.0, "ground", 0.5)
    image, lidar = _inputs()
    with pytest.raises(ValueError, match=r"\(2, 2, 64, 192\)"):
        net(image, lidar[:, :1])


def test_prior_at_averages_inverse_depth() -> None:
    prior = torch.tensor([[[[2.0, 10.0], [2.0, 10.0]]]])
    out = prior_at(prior, (1, 1))
    assert torch.allclose(out, torch.tensor(1.0 / ((0.5 + 0.1) / 2)).view(1, 1, 1, 1))


def test_holdout_picks_one_of_the_full_rings_and_needs_three() -> None:
    rings = np.array([3] * 40 + [7] * 50 + [9] * 5 + [12] * 45)
    kept = [holdout_mask(rings, p) for p in (0.0, 0.4, 0.99)]
    held = [sorted(set(rings[~k])) for k in kept]
    assert held == [[3], [7], [12]]           # ring 9 has too few points to be held out
    for k, h in zip(kept, held, strict=True):
        assert set(rings[k]) == set(rings) - set(h)
    assert holdout_mask(np.array([1, 1, 2, 2]), 0.5) is None


@pytest.fixture(scope="module")
def drive(synthetic_drive):
    return open_drive(synthetic_drive(frames=4, seed=11, width=320, height=96, lead_vehicles=1))


def test_a_sample_holds_a_ring_out_of_its_input_and_its_prior_but_is_supervised_by_it(drive) -> None:
    cfg = DatasetConfig(height=96, width=320, flip_prob=0.0, jitter=None, prior="ground", holdout_ring_prob=1.0)
    ds = DepthDataset([drive], cfg, train=True)
    sample = ds[0]
    sparse, target, prior = sample.sparse_depth[0].numpy(), sample.lidar_target[0].numpy(), sample.prior[0].numpy()
    assert (target > 0).sum() > (sparse > 0).sum() > 0
    assert np.array_equal(target[sparse > 0], sparse[sparse > 0])   # the input is the target less one ring
    # The prior is the completion of the input alone, not of the held-out ring.
    assert not cfg.sparsify.motion_compensation
    sd, _ = frame_sparse_depth(drive, int(sample.frame), cfg.sparsify)
    uv, z, rings = sd.uv, sd.z, sd.rings
    size = drive.calibration.image_size
    keep = holdout_mask(rings, ds.augmentation(0).holdout)
    assert np.allclose(prior, prior_map(uv[keep], z[keep], rings[keep], size, (320, 96), "ground"))
    assert not np.allclose(prior, prior_map(uv, z, rings, size, (320, 96), "ground"))
    # The prior holds the input's returns where they are, and completes them elsewhere.
    assert np.array_equal(prior[sparse > 0], sparse[sparse > 0])
    uv_small = resize_pixels(uv[keep], size, (320, 96))
    dense = complete_points(uv_small, z[keep], rings[keep], (320, 96), "ground")
    assert np.array_equal(prior[sparse == 0], dense[sparse == 0])
    # Without holding out, there is no separate target and the prior completes the whole input.
    plain = DepthDataset([drive], DatasetConfig(height=96, width=320, flip_prob=0.0, jitter=None, prior="ground"))[0]
    assert plain.lidar_target is None
    assert np.allclose(plain.prior[0].numpy(), prior_map(uv, z, rings, size, (320, 96), "ground"))
    batch = collate([ds[0], ds[1]])
    assert batch.prior.shape == batch.lidar_target.shape == (2, 1, 96, 320)


def test_the_lidar_term_supervises_the_held_out_ring() -> None:
    image = torch.rand(1, 3, 64, 192)
    target = torch.zeros(1, 1, 64, 192)
    target[:, :, 30, ::2] = 10.0
    from learn.data.batch import Batch

    batch = Batch(image=image, image_aug=image, sources=image[:, None], sources_aug=image[:, None],
                  sparse_depth=torch.zeros_like(target), K=torch.eye(3)[None], pose_valid=torch.ones(1, 1, dtype=bool),
                  imu_translation=torch.zeros(1, 1), imu_valid=torch.zeros(1, 1, dtype=bool),
                  frame=torch.zeros(1, dtype=torch.int64), drive=torch.zeros(1, dtype=torch.int64),
                  flipped=torch.zeros(1, dtype=bool), lidar_target=target)
    objective = Objective(LossConfig(photometric=False, smoothness=0.0, lidar="masked"))
    disp = torch.full((1, 1, 64, 192), 0.5)
    depth_of = lambda d: torch.full_like(d, 6.0)  # noqa: E731
    result = objective([disp], depth_of, batch, PoseInputs(None, batch.pose_valid))
    assert result.read()["lidar"] == pytest.approx(4.0)


def test_an_untrained_prior_checkpoint_predicts_the_classical_completion_of_a_real_frame(real_drive) -> None:
    spec = ModelSpec("monodepth2l", 18, 0.1, 100.0, 96, 320, 4, prior="ground", prior_bound=0.5)
    net = spec.build()
    predictor = DepthPredictor.from_checkpoint(Checkpoint(spec, {}, net.state_dict()))
    sd, _ = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))
    depth = predictor.predict(real_drive.image(10), sd)
    classical = complete(sd, "ground")
    rel = np.abs(depth - classical) / classical
    assert np.median(rel) < 0.01 and np.percentile(rel, 90) < 0.05
    # Scored as the classical completion is, against the 64-beam scan.
    gt, _ = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=None))
    a, b = MetricsAccumulator(rescale=False), MetricsAccumulator(rescale=False)
    a.update(depth, gt.depth)
    b.update(classical, gt.depth)
    assert a.result().abs_rel == pytest.approx(b.result().abs_rel, abs=0.003)
    # A depth map carries no rings: the error says what to give instead.
    with pytest.raises(ValueError, match="give the scan"):
        predictor.predict(real_drive.image(10), sd.depth)
    assert ModelSpec.from_dict({k: v for k, v in spec.as_dict().items() if k not in ("prior", "prior_bound")}
                               ).needs_prior is False


def test_train_from_a_data_root_validates_on_its_own_drive_beside_the_classical_rows(synthetic_drive, tmp_path,
                                                                                     capsys) -> None:
    import json

    import yaml

    from api.cli.main import main

    train = synthetic_drive(frames=6, seed=3, width=192, height=64, lead_vehicles=1)
    val = synthetic_drive(frames=4, seed=5, width=192, height=64, lead_vehicles=1, drive_id=2)
    root = train.parents[2]
    assert val.parents[2] == root
    recipe = yaml.safe_load((REPO / "configs" / "cpu_recipe.yaml").read_text())
    recipe["data"].update(height=64, width=192, batch_size=2, train_drives=[str(train.relative_to(root))],
                          val_drives=[str(val.relative_to(root))])
    recipe["run"] = {"checkpoint_every": 2, "log_every": 1, "bn_recalibration_batches": 0}
    config = tmp_path / "recipe.yaml"
    config.write_text(yaml.safe_dump(recipe))
    out = tmp_path / "run"
    assert main(["train", "--config", str(config), "--data-root", str(root), "--out", str(out), "--workers", "1",
                 "--max-steps", "2", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "classical (no learning), metric" in printed and "ground plane below" in printed
    report = json.loads((out / "validation.json").read_text())
    assert report["frames"] == 4 and report["step"] == 2
    assert set(report["classical"]) == {"ring interpolation of the 4 beams, ground plane below",
                                        "ring interpolation of the 4 beams", "nearest-neighbour fill of the 4 beams"}
    # Two training steps barely move a network that starts near its prior: it scores as the prior does.
    ground = report["classical"]["ring interpolation of the 4 beams, ground plane below"]["abs_rel"]
    assert report["metric"]["abs_rel"] == pytest.approx(ground, rel=0.1)
    previews = sorted((out / "previews").glob("*.png"))
    assert len(previews) == 2
    # The recipe trains on accumulated targets: made once per frame, in the run's frame cache.
    assert recipe["loss"]["lidar_target"] == "accumulated"
    assert len(list(out.glob("frame_cache/*/*/accumulated_*/*.npz"))) == 4   # the 4 targets of a 6-frame drive
    from geoservice.fileio import read_image

    assert read_image(previews[0]).shape == (5 * 64, 192, 3)
    # A validation drive that is also trained on, or one that is not there, is refused before training.
    recipe["data"]["val_drives"] = recipe["data"]["train_drives"]
    config.write_text(yaml.safe_dump(recipe))
    assert main(["train", "--config", str(config), "--data-root", str(root), "--out", str(tmp_path / "r2")]) == 2
    assert "must not be trained on" in capsys.readouterr().err
    recipe["data"]["val_drives"] = ["nowhere/drive"]
    config.write_text(yaml.safe_dump(recipe))
    assert main(["train", "--config", str(config), "--data-root", str(root), "--out", str(tmp_path / "r3")]) == 2
    assert "nowhere/drive" in capsys.readouterr().err
