"""ONNX export (``lidartouch export``) of every network, and the exported file run by predict, evaluate
and the service (ONNX Runtime) with the depth of the checkpoint it came from. The files are the
session's exports of its small trained checkpoints (tests/conftest.py: ``exported``)."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import onnx
import pytest
import torch

from api.cli.main import main
from api.client.in_process import image_upload, lidar_uploads, serve_in_background
from api.service.settings import Settings
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.errors import DataError
from geoservice.kitti.depth_png import decode_depth_png, read_depth_png
from learn.checkpoint import ModelSpec, load_checkpoint, save_checkpoint
from learn.deploy import int8_cpu
from learn.deploy.inference import DepthPredictor
from learn.deploy.onnx_network import QUANTIZATION_KEY, SPEC_KEY
from learn.deploy.quantize import INT8_TOLERANCE, quantize_int8
from learn.networks.depth_net import ARCHS

# The depth of an export against its checkpoint's, relative (the goal of the export).
TOLERANCE = 1e-3


def relative(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / want


@pytest.fixture(scope="module")
def frame10(real_drive):
    return (real_drive.image(10), frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))[0],
            real_drive.calibration.K)


# The export of a network traces it for 10-40 s here. make test exports one network of each set of inputs
# (the image; the image and its LiDAR; those and the intrinsics); the learning tier exports the others.
IN_THE_SLOW_TIER = {"s2d", "nlspn", "san"}


@pytest.mark.parametrize("arch", [pytest.param(a, marks=pytest.mark.learning) if a in IN_THE_SLOW_TIER else a
                                  for a in ARCHS])
def test_every_network_exports_a_checked_file_that_predicts_the_checkpoints_depth(arch, trained, exported,
                                                                                   frame10) -> None:
    ckpt = load_checkpoint(trained(arch).checkpoint)
    export = exported(arch)
    assert "onnx.checker passed" in export.summary and f"{export.path.stat().st_size / 1e6:.1f} MB" in export.summary
    model = onnx.load(str(export.path))
    onnx.checker.check_model(model, full_check=True)
    meta = {p.key: p.value for p in model.metadata_props}
    assert ModelSpec.from_dict(json.loads(meta[SPEC_KEY])) == ckpt.spec
    inputs = {i.name: i.type.tensor_type.shape.dim for i in model.graph.input}
    expected = ["image", "sparse_depth", "intrinsics"] if arch == "acmnet" else ["image", "sparse_depth"]
    assert list(inputs) == (expected if ckpt.spec.needs_lidar else ["image"])
    for name, dims in inputs.items():  # any batch, the training size (K: 3 x 3)
        assert dims[0].dim_param and [d.dim_value for d in dims[1 + (name != "intrinsics"):]] == (
            [3, 3] if name == "intrinsics" else [64, 192])

    image, sparse, K = frame10
    want = DepthPredictor.from_checkpoint(ckpt, precision="fp32").predict(image, sparse, K)
    onnx_predictor = DepthPredictor.load(export.path)
    assert onnx_predictor.backend == "onnxruntime" and onnx_predictor.info["arch"] == arch
    got = onnx_predictor.predict(image, sparse, K)
    assert got.shape == (375, 1242)
    rel = relative(got, want)
    assert np.percentile(rel, 99) <= TOLERANCE
    # Elsewhere only float32 rounding: at most a few 1e-3 where the depth nears 100 m (learn.deploy.export).
    assert np.all(rel <= 10 * TOLERANCE * np.maximum(want / 10, 1))


def test_an_exported_model_takes_any_batch(trained, exported) -> None:
    from learn.deploy.export import example_inputs
    from learn.deploy.onnx_network import OnnxNetwork

    ckpt = load_checkpoint(trained("monodepth2l").checkpoint)
    net = OnnxNetwork.load(exported("monodepth2l").path)
    image, sparse = example_inputs(ckpt.spec, batch=3, seed=7)
    reference = ckpt.spec.build()
    reference.load_state_dict(ckpt.model)
    with torch.no_grad():
        want = reference.eval()(image, sparse)[0].numpy()
    got = net(image, sparse)[0].numpy()
    assert got.shape == (3, 1, 64, 192)
    assert np.max(np.abs(got - want)) < 1e-4


@pytest.fixture(scope="module")
def checkpoint_and_export(trained, exported) -> tuple[Path, Path]:
    return trained("monodepth2l").checkpoint, exported("monodepth2l").path


def test_predict_and_evaluate_run_the_onnx_file_as_the_checkpoint(checkpoint_and_export, real_drive, data_root,
                                                                   tmp_path, capsys) -> None:
    image_path = real_drive.path / "image_02" / "data" / "0000000010.png"
    scan_path = real_drive.path / "velodyne_points" / "data" / "0000000010.bin"
    calib = real_drive.path.parent
    checkpoint, onnx_file = checkpoint_and_export
    for name, ckpt in (("onnx", onnx_file), ("pt", checkpoint)):
        assert main(["predict", "--checkpoint", str(ckpt), "--image", str(image_path), "--scan", str(scan_path),
                     "--calib", str(calib), "--precision", "fp32", "--out", str(tmp_path / f"{name}.png")]) == 0
    a, b = read_depth_png(tmp_path / "onnx.png"), read_depth_png(tmp_path / "pt.png")
    # The PNGs round to 1/256 m: equal to that, or within the export's tolerance.
    assert np.all(np.abs(a - b) <= np.maximum(TOLERANCE * b, 1 / 256 + 1e-6))

    capsys.readouterr()
    split = tmp_path / "test.txt"   # four of the Eigen test frames of the drive
    name = f"2011_09_26/{real_drive.path.name}"
    split.write_text("".join(f"{name}/image_02/data/{f:010d}.png\n" for f in (0, 16, 32, 48)))
    results = {}
    for name, ckpt in (("onnx", onnx_file), ("pt", checkpoint)):
        assert main(["evaluate", "--checkpoint", str(ckpt), "--kitti-root", str(data_root / "kitti_raw"), "--split",
                     str(split), "--gt", "velodyne", "--precision", "fp32", "--json"]) == 0
        results[name] = json.loads(capsys.readouterr().out)
    for key, value in results["pt"]["metric"].items():
        assert results["onnx"]["metric"][key] == pytest.approx(value, rel=TOLERANCE, abs=1e-6), key
    assert results["onnx"]["frames"] == results["pt"]["frames"] == 4


def test_the_service_serves_the_onnx_file(checkpoint_and_export, real_drive) -> None:
    checkpoint, onnx_file = checkpoint_and_export
    files = {"image": image_upload(real_drive, 10), **lidar_uploads(real_drive, 10)}
    sparse = frame_sparse_depth(real_drive, 10, SparsifyParams(beams=4))[0]
    want = DepthPredictor.load(checkpoint, "cpu", "fp32").predict(real_drive.image(10), sparse)
    with serve_in_background(Settings(checkpoint=onnx_file, compute_threads=2)) as url, \
            httpx.Client(base_url=url, timeout=120) as c:
        info = c.get("/v1/models").json()["models"][0]["info"]
        assert info["backend"] == "onnxruntime" and info["checkpoint"] == onnx_file.name
        r = c.post("/v1/depth", files=files)
        assert r.status_code == 200, r.text
        got = decode_depth_png(r.content)
    assert np.all(np.abs(got - want) <= np.maximum(TOLERANCE * want, 0.5 / 256 + 1e-6))


# torch's exporter warns of its own deprecated pytree use while exporting the foreign model.
@pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")
def test_files_that_are_not_lidartouch_exports_are_refused(tmp_path, checkpoint_and_export) -> None:
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model at all")
    with pytest.raises(DataError, match="not a readable ONNX model"):
        DepthPredictor.load(garbage)
    foreign = tmp_path / "foreign.onnx"
    torch.onnx.export(torch.nn.Linear(3, 1).eval(), (torch.zeros(1, 3),), str(foreign), dynamo=True, verbose=False)
    with pytest.raises(DataError, match="not an ONNX model exported by lidartouch"):
        DepthPredictor.load(foreign)
    with pytest.raises(DataError, match="computes in fp32"):
        DepthPredictor.load(checkpoint_and_export[1], precision="bf16")
    with pytest.raises(DataError, match="not found"):
        DepthPredictor.load(tmp_path / "missing.onnx")


def test_export_refuses_an_output_that_is_not_onnx(checkpoint_and_export, tmp_path, capsys) -> None:
    checkpoint = checkpoint_and_export[0]
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "model.pt")]) == 2
    assert "--out must end in .onnx" in capsys.readouterr().err
    assert not (tmp_path / "model.pt").exists()
    broken = tmp_path / "broken.pt"
    save_checkpoint(broken, load_checkpoint(checkpoint))
    broken.write_bytes(broken.read_bytes()[:1000])
    assert main(["export", "--checkpoint", str(broken), "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


def int8_weights(model) -> np.ndarray:
    """Every quantised weight of an int8 ONNX model (the int8 initialisers its DequantizeLinear nodes read)."""
    int8 = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer
            if t.data_type == onnx.TensorProto.INT8}
    names = {n.input[0] for n in model.graph.node if n.op_type == "DequantizeLinear"} & set(int8)
    return np.concatenate([int8[n].ravel().astype(np.int32) for n in sorted(names)])


def test_int8_export_is_calibrated_on_real_frames_and_runs_like_any_onnx(checkpoint_and_export, real_drive,
                                                                         real_drive_path, tmp_path, capsys) -> None:
    checkpoint, fp32_file = checkpoint_and_export
    out = tmp_path / "int8.onnx"
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--int8"]) == 2
    assert "--int8 and --calibration-drive go together" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(fp32_file), "--out", str(out)]) == 2
    assert "already an .onnx export" in capsys.readouterr().err
    # The session's fp32 export quantised as it is (export --int8 of the .pt makes that file first).
    assert main(["export", "--checkpoint", str(fp32_file), "--out", str(out), "--int8", "--calibration-drive",
                 str(real_drive_path), "--frames", "2"]) == 0
    printed = capsys.readouterr().out
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in model.metadata_props}
    summary = json.loads(meta[QUANTIZATION_KEY])
    assert ModelSpec.from_dict(json.loads(meta[SPEC_KEY])) == load_checkpoint(checkpoint).spec
    assert summary["drive"] == real_drive.name and len(summary["frames"]) == len(summary["compared"]) == 2
    # The target this CPU computes right: 8-bit weights with VNNI / AMX, else 7-bit (they never saturate).
    cpu = int8_cpu.this_cpu()
    target = int8_cpu.choose_target("auto", cpu)
    assert (summary["target"], summary["made_on"]) == (target, cpu.describe())
    assert f"target {target}" in printed and cpu.describe() in printed
    weights = int8_weights(model)
    assert summary["weight_bits"] == {"portable": 7, "vnni": 8}[target]
    assert np.abs(weights).max() == {"portable": 64, "vnni": 127}[target]
    assert not set(summary["frames"]) & set(summary["compared"])       # compared on frames it was not calibrated on
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    names = {n.name for n in model.graph.node}
    # Kept in fp32: the first layer of the image and of the LiDAR branch, and the disparity head.
    assert len(summary["fp32_nodes"]) == 3 and set(summary["fp32_nodes"]) <= names
    assert ", ".join(summary["fp32_nodes"]) in printed and f"{100 * summary['depth_rel_p99']:.2f} % at p99" in printed
    assert out.stat().st_size < 0.5 * fp32_file.stat().st_size
    # Written, so within the tolerance on this CPU with the target chosen for it.
    assert 0 < summary["depth_rel_median"] < summary["depth_rel_p99"] <= INT8_TOLERANCE
    int8 = DepthPredictor.load(out)
    assert int8.precision == "int8" and int8.info["precision"] == "int8"
    f = summary["compared"][0]
    sparse = frame_sparse_depth(real_drive, f, SparsifyParams(beams=4))[0]
    want = DepthPredictor.load(fp32_file).predict(real_drive.image(f), sparse)
    rel = np.abs(int8.predict(real_drive.image(f), sparse) - want) / want
    assert 0 < np.median(rel) < 0.05
    # A file further from fp32 than asked is not written, after keeping in fp32 (2 at a time, here once) the
    # convolutions whose inputs measured lossiest (the CLI's --int8-tolerance; the export is not redone).
    refused = tmp_path / "refused.onnx"
    with pytest.raises(ValueError, match=r"2 more layers kept in fp32 as measured.*not written"):
        quantize_int8(fp32_file, refused, DepthPredictor.load(fp32_file), real_drive, 2, tolerance=1e-6, rounds=1)
    assert not refused.exists()

