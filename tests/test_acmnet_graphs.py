"""ACMNet's point graphs built in the data pipeline (NumPy + a k-d tree) with each sample's own K, and the
registry of networks that says what each network takes.

Real frames of two drives with different cameras (KITTI raw 2011_09_26 and odometry sequence 10):
the pipeline's graphs are the network's own (same points bit for bit, same neighbour sets), the
network gives the same outputs with either, and the intrinsics it is given change its neighbourhoods.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoservice.kitti.drive import open_drive
from learn.checkpoint import ModelSpec
from learn.config import ConfigError, load_config
from learn.data import DatasetConfig, DepthDataset, collate
from learn.data.point_graphs import nearest_neighbours, pooled_points
from learn.networks.acmnet import K_NEIGHBOURS, STRIDES
from learn.networks.depth_net import NETWORKS, build_depth_net
from learn.networks.graph import point_graph
from learn.training.trainer import dataset_config

SIZE = (96, 320)


@pytest.fixture(scope="module")
def two_cameras(data_root):
    """One sample of each of two drives with different intrinsics, with the pipeline's graphs."""
    cfg = DatasetConfig(height=SIZE[0], width=SIZE[1], flip_prob=0.0, jitter=None, graph_strides=STRIDES,
                        graph_k=K_NEIGHBOURS)
    drives = [open_drive(data_root / "kitti_raw/2011_09_26/2011_09_26_drive_0009_sync"),
              open_drive(data_root / "kitti_odometry/sequences/10")]
    samples = [DepthDataset([d], cfg, train=False)[5] for d in drives]
    assert not torch.allclose(samples[0].K, samples[1].K, rtol=0.02)   # two cameras, not one
    return samples


def _neighbour_sets(neighbours: torch.Tensor) -> torch.Tensor:
    return neighbours.sort(dim=1).values


def test_pipeline_graphs_are_the_networks_own_on_two_cameras(two_cameras) -> None:
    batch = collate(two_cameras)
    assert batch.graphs is not None and len(batch.graphs) == len(STRIDES)
    for stride, got in zip(STRIDES, batch.graphs, strict=True):
        want = point_graph(batch.sparse_depth, batch.K, stride, K_NEIGHBOURS)
        assert got.cells.shape[0] > 100
        assert torch.equal(got.cells, want.cells) and torch.equal(got.xyz, want.xyz)
        assert torch.equal(got.valid, want.valid) and got.valid.all()
        assert torch.equal(_neighbour_sets(got.neighbours), _neighbour_sets(want.neighbours))
        # No neighbour crosses from one sample into the other.
        first = (got.cells < got.map_cells).sum()
        assert (got.neighbours[:first] < first).all() and (got.neighbours[first:] >= first).all()


def test_acmnet_gives_the_same_outputs_with_the_pipelines_graphs(two_cameras) -> None:
    batch = collate(two_cameras)
    torch.manual_seed(0)
    net = build_depth_net("acmnet").eval()
    with torch.no_grad():
        own = net(batch.image, batch.sparse_depth, batch.K)
        given = net(batch.image, batch.sparse_depth, batch.K, graphs=batch.graphs)
    for a, b in zip(own, given, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_the_intrinsics_place_the_points_and_change_the_prediction(two_cameras) -> None:
    sample = two_cameras[0]
    sparse, K = sample.sparse_depth[0].numpy(), sample.K.numpy()
    cells, xyz = pooled_points(sparse, K, 2)
    wider = K.copy()
    wider[0, 0] *= 2.0          # twice the focal length: half the lateral offset at the same depth
    cells2, xyz2 = pooled_points(sparse, wider, 2)
    assert np.array_equal(cells, cells2) and np.array_equal(xyz[:, 2], xyz2[:, 2])
    np.testing.assert_allclose(xyz2[:, 0], xyz[:, 0] / 2.0, rtol=1e-6, atol=1e-6)
    torch.manual_seed(0)
    net = build_depth_net("acmnet").eval()
    other = two_cameras[1].K[None]
    with torch.no_grad():
        own = net(sample.image[None], sample.sparse_depth[None], sample.K[None])[0]
        moved = net(sample.image[None], sample.sparse_depth[None], other)[0]
    assert (own - moved).abs().max() > 1e-4      # a network that ignored K would give the same disparities
    with pytest.raises(ValueError, match="intrinsics"):
        net(sample.image[None], sample.sparse_depth[None])


def test_nearest_neighbours_closed_form() -> None:
    xyz = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [0, 0, 10]], np.float32)
    idx, valid = nearest_neighbours(xyz, 2)
    assert idx.tolist() == [[1, 2], [0, 2], [1, 0], [0, 1]] and valid.all()
    idx, valid = nearest_neighbours(xyz[:2], 2)       # one other point: the second neighbour is missing
    assert idx.tolist() == [[1, 0], [0, 1]] and valid.tolist() == [[True, False], [True, False]]
    assert nearest_neighbours(np.zeros((0, 3), np.float32), 6)[0].shape == (0, 6)


def test_training_data_carry_graphs_only_for_a_network_that_reads_them() -> None:
    assert dataset_config(load_config(None, ["model.arch=acmnet"])).graph_strides == STRIDES
    assert dataset_config(load_config(None, ["model.arch=monodepth2l"])).graph_strides == ()


def test_the_registry_says_what_each_network_takes() -> None:
    assert {n: c.display_name for n, c in NETWORKS.items()} == {
        "monodepth2": "Monodepth2", "monodepth2l": "Monodepth2-L", "s2d": "S2D", "nlspn": "NLSPN",
        "acmnet": "ACMNet", "san": "SAN"}
    # The paper's bodies by default: ResNet-34 for S2D and NLSPN, 18 otherwise, none for ACMNet.
    layers = {a: ModelSpec.of(load_config(None, [f"model.arch={a}"])).num_layers for a in NETWORKS}
    assert layers == {"monodepth2": 18, "monodepth2l": 18, "s2d": 34, "nlspn": 34, "acmnet": None, "san": 18}
    assert [len(layer) for layer in build_depth_net("s2d").backbone.layers] == [3, 4, 6, 3]   # ResNet-34
    # An option the network would ignore is refused, not dropped.
    with pytest.raises(ConfigError, match="ACMNet has no ResNet body"):
        load_config(None, ["model.arch=acmnet", "model.num_layers=18"])
    with pytest.raises(ConfigError, match="ResNet-18 or ResNet-34, not 50"):
        load_config(None, ["model.arch=monodepth2", "model.num_layers=50"])
    with pytest.raises(ConfigError, match="unknown depth network 'packnet'; allowed: monodepth2, monodepth2l"):
        load_config(None, ["model.arch=packnet"])
    # An ACMNet file written before num_layers was refused still loads.
    old = {"arch": "acmnet", "num_layers": 18, "min_depth": 0.1, "max_depth": 100.0, "height": 96, "width": 320,
           "beams": 4}
    assert ModelSpec.from_dict(old).num_layers is None and ModelSpec.from_dict(old).needs_intrinsics
