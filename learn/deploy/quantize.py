"""Static int8 quantisation of an exported network, calibrated on real frames of a drive.

ONNX Runtime's static quantiser (QDQ, int8 weights per output channel, uint8 activations) reads the
activation ranges of the fp32 network on ``frames`` frames spread over a calibration drive, made
into the network's inputs exactly as predict makes them (:meth:`learn.deploy.inference.DepthPredictor.inputs`:
resize, sparse depth, prior, K). Kept in fp32, always: the convolutions that feed a disparity head's
sigmoid (an int8 logit moves a far depth by a few per cent, as bf16 logits did: learn.networks.base)
and the first convolution of each input (the LiDAR's inverse depth spans 0 to 1 / min_depth, one
scale for all of it loses the far returns). The int8 file's depth is then compared with the fp32
file's on other frames of the drive (the ones between the calibration frames); the summary (frames,
kept layers, median / p99 relative difference, the int8 target and the CPU it was made on) goes into
the file's metadata beside the spec.

The weights are 8-bit for CPUs with VNNI or AMX, 7-bit (ONNX Runtime's ``reduce_range``) for the
others, whose int8 sums can saturate with 8 bits: the target is chosen by the CPU the export runs on,
or asked for (:mod:`learn.deploy.int8_cpu`).
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from geoservice import jsonio
from geoservice.errors import DataError
from geoservice.fileio import atomic_write_bytes
from geoservice.kitti.drive import Drive
from learn.deploy.int8_cpu import CpuInfo, Target, choose_target, reduce_range, saturates, this_cpu
from learn.deploy.onnx_network import QUANTIZATION_KEY, input_names
from learn.networks.base import disp_to_depth

DEFAULT_FRAMES = 16
# The int8 depth may differ from the fp32 file's by at most this (relative, 99th percentile of the pixels
# of the compared frames), or the file is not written: the goal bf16 meets (learn.networks.base).
INT8_TOLERANCE = 0.02
# While it differs by more: this many more convolutions, the lossiest measured, kept in fp32, at most
# this many times.
MEASURED_STEP = 2
MEASURED_ROUNDS = 4


@dataclass(frozen=True)
class QuantizationReport:
    """drive / frames: the calibration frames; fp32_nodes: the layers kept in fp32 by rule (the first
    layer of each input, the disparity heads); measured: those kept in fp32 because they measured too
    lossy; compared: the frames the int8 depth was compared on; depth_rel_median / _p99: relative to
    the fp32 file's (as computed on the CPU it was made on); target: "vnni" (8-bit weights) or
    "portable" (7-bit), weight_bits; made_on: that CPU (:meth:`learn.deploy.int8_cpu.CpuInfo.describe`)."""

    drive: str
    frames: list[int]
    fp32_nodes: list[str]
    compared: list[int]
    depth_rel_median: float
    depth_rel_p99: float
    measured: list[str] = field(default_factory=list)
    size_bytes: int = 0
    # A summary without these was written before targets existed, with 8-bit weights.
    target: Target = "vnni"
    weight_bits: int = 8
    made_on: str = ""


def spread(frames: list[int], n: int) -> tuple[list[int], list[int]]:
    """``n`` frames evenly spread over ``frames``, and as many others from between them to compare on."""
    if len(frames) < 2:
        raise ValueError("a calibration drive needs at least 2 frames")
    n = max(1, min(n, len(frames) // 2))
    picks = np.linspace(0, len(frames) - 1, 2 * n).round().astype(int)
    return [frames[i] for i in picks[0::2]], [frames[i] for i in picks[1::2]]


def _network_inputs(predictor, drive: Drive, frame: int) -> dict[str, np.ndarray]:
    tensors = predictor.drive_inputs(drive, frame)
    return {name: t.numpy() for name, t in zip(input_names(predictor.spec), tensors, strict=True)}


# Between a head's convolution and its sigmoid: padding and casts only (an ELU, exported as Where of
# Exp, must stop the walk, or the whole decoder would count as the head).
HEAD_OPS = {"Cast", "Identity", "Pad"}
# Between a graph input and the first convolution: the inputs' element-wise preparation (normalisation,
# inverse depth where there is a return, the prior channel joined).
INPUT_OPS = {"Cast", "Identity", "Add", "Sub", "Mul", "Div", "Where", "Greater", "Clip", "Reciprocal", "Pad",
             "Concat", "Max", "Min"}


def _upstream(producers: dict, inputs: set[str], name: str, ops: set, seen: set) -> list:
    """The nodes that produce ``name`` through ``ops``: the first other node on each path (None for one
    of the graph's ``inputs``; nothing for a weight or a constant)."""
    node = producers.get(name)
    if node is None:
        return [None] if name in inputs else []
    if node.name in seen:
        return []
    seen.add(node.name)
    if node.op_type not in ops:
        return [node]
    return [n for i in node.input for n in _upstream(producers, inputs, i, ops, seen)]


def fp32_nodes(model) -> list[str]:
    """The Conv nodes of an ONNX graph kept in fp32: those whose output reaches a Sigmoid through
    :data:`HEAD_OPS` only (the disparity heads), and those that read a graph input through
    :data:`INPUT_OPS` only (the first layer of each branch)."""
    producers = {o: n for n in model.graph.node for o in n.output}
    inputs = {i.name for i in model.graph.input}
    keep = set()
    for node in model.graph.node:
        if node.op_type == "Sigmoid":
            keep.update(n.name for n in _upstream(producers, inputs, node.input[0], HEAD_OPS, set())
                        if n is not None and n.op_type == "Conv")
        if node.op_type == "Conv" and None in _upstream(producers, inputs, node.input[0], INPUT_OPS, set()):
            keep.add(node.name)
    return sorted(keep)


class _Feeds:
    """Prepared input dicts as ONNX Runtime's calibration reader (``get_next``) and the debugger's
    (an iterable), each read once."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.items = iter(feeds)

    def get_next(self) -> dict | None:
        return next(self.items, None)

    def __iter__(self):
        return self.items


def _quantize(prepared: Path, out: Path, feeds: list[dict], keep: list[str], target: Target) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(str(prepared), str(out), _Feeds(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
                    reduce_range=reduce_range(target), activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, op_types_to_quantize=["Conv"], nodes_to_exclude=keep,
                    calibrate_method=CalibrationMethod.MinMax)


def _compare(quantized: Path, predictor, drive: Drive, frames: list[int]) -> tuple[float, float]:
    """Median and p99 relative depth difference of the int8 file to the fp32 one on ``frames``."""
    import onnxruntime as ort

    int8 = ort.InferenceSession(str(quantized), providers=["CPUExecutionProvider"])
    rel = []
    for f in frames:
        x = _network_inputs(predictor, drive, f)
        want = _depth(predictor, predictor.model.session.run(None, x)[0])
        rel.append((np.abs(_depth(predictor, int8.run(None, x)[0]) - want) / want).ravel())
    rel = np.concatenate(rel)
    return float(np.median(rel)), float(np.percentile(rel, 99))


def lossiest_convs(prepared: Path, prepared_model, quantized: Path, feed: dict, tmp: Path, keep: set[str],
                   n: int) -> list[str]:
    """The ``n`` Conv nodes (not in ``keep``) whose quantised input loses the most: the signal to
    quantisation noise ratio of every activation before and after its QuantizeLinear / DequantizeLinear
    pair in ``quantized`` on one frame (ONNX Runtime's qdq_loss_debug), lowest first, each mapped to
    the convolutions that read it in ``prepared_model`` (the fp32 file ``prepared``, loaded), beside
    whose activations the quantised ones are measured."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations,
        compute_activation_error,
        create_activation_matching,
        modify_model_output_intermediate_tensors,
    )

    augmented, floats = tmp / "augmented.onnx", tmp / "floats.onnx"
    modify_model_output_intermediate_tensors(str(quantized), str(augmented),
                                             op_types_for_saving=["QuantizeLinear", "DequantizeLinear"])
    modify_model_output_intermediate_tensors(str(prepared), str(floats), op_types_for_saving=["Conv"])
    matched = create_activation_matching(collect_activations(str(augmented), _Feeds([feed])),
                                         collect_activations(str(floats), _Feeds([feed])))
    errors = compute_activation_error({k: v for k, v in matched.items()
                                       if {"pre_qdq", "post_qdq", "float"} <= set(v)})
    ranked = sorted((v["qdq_err"], name) for name, v in errors.items()
                    if np.isfinite(v.get("qdq_err", np.nan)))
    readers: dict[str, list[str]] = {}
    for node in prepared_model.graph.node:
        if node.op_type == "Conv":
            readers.setdefault(node.input[0], []).append(node.name)
    out: list[str] = []
    for _, name in ranked:
        out += [c for c in readers.get(name, []) if c not in keep and c not in out]
        if len(out) >= n:
            break
    return out[:n]


def quantize_int8(fp32_path: str | Path, out: str | Path, predictor, drive: Drive,
                  frames: int = DEFAULT_FRAMES, tolerance: float = INT8_TOLERANCE,
                  rounds: int = MEASURED_ROUNDS, target: Target | str = "auto",
                  cpu: CpuInfo | None = None) -> QuantizationReport:
    """Write to ``out`` (atomically) the int8 model of the fp32 export ``fp32_path``, calibrated on
    ``frames`` frames of ``drive``; ``predictor``: the fp32 export loaded (it makes the inputs).
    ``target``: "vnni", "portable", or "auto": chosen by ``cpu`` (default: this CPU), which also
    computes the comparison with fp32.

    Starting from the rules of :func:`fp32_nodes`, while the depth differs from fp32 by more than
    ``tolerance`` at p99, the :data:`MEASURED_STEP` convolutions whose inputs measure lossiest
    (:func:`lossiest_convs`) are kept in fp32 too, at most ``rounds`` times; ValueError,
    nothing written, when it still differs by more."""
    import onnx
    from onnxruntime.quantization.shape_inference import quant_pre_process

    cpu = cpu or this_cpu()
    target = choose_target(target, cpu)
    calib_frames, compare_frames = spread([f for f in drive.frames if f in set(drive.image_frames)], frames)
    feeds = [_network_inputs(predictor, drive, f) for f in calib_frames]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        prepared, quantized = tmp / "prepared.onnx", tmp / "int8.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        prepared_model = onnx.load(str(prepared))
        keep, measured = fp32_nodes(prepared_model), []
        for attempt in range(rounds + 1):
            _quantize(prepared, quantized, feeds, keep + measured, target)
            median, p99 = _compare(quantized, predictor, drive, compare_frames)
            if p99 <= tolerance or attempt == rounds:
                break
            more = lossiest_convs(prepared, prepared_model, quantized, feeds[0], tmp, set(keep + measured),
                                  MEASURED_STEP)
            if not more:
                break
            measured += more
        report = QuantizationReport(drive.name, calib_frames, keep, compare_frames, median, p99, measured=measured,
                                    target=target, weight_bits=7 if reduce_range(target) else 8,
                                    made_on=cpu.describe())
        if not p99 <= tolerance:
            hint = "" if not saturates(target, cpu) else (
                "; this CPU has no VNNI, where 8-bit weights saturate: --int8-target portable (auto does so here)")
            raise ValueError(f"the int8 depth differs from fp32 by {100 * p99:.1f} % at p99 on {len(compare_frames)} "
                             f"frames of {drive.name} (median {100 * median:.2f} %; {len(measured)} more layers "
                             f"kept in fp32 as measured; target {target}, on {cpu.describe()}), more than "
                             f"{100 * tolerance:g} %: not written (keep the fp32 export, or allow more with "
                             f"--int8-tolerance{hint})")
        model = onnx.load(str(quantized))
        props = {p.key: p.value for p in onnx.load(str(fp32_path), load_external_data=False).metadata_props}
        props[QUANTIZATION_KEY] = jsonio.dumps(asdict(report))
        onnx.helper.set_model_props(model, props)
        data = model.SerializeToString()
    atomic_write_bytes(out, data)
    return QuantizationReport(**{**asdict(report), "size_bytes": len(data)})


def _depth(predictor, disparity: np.ndarray) -> np.ndarray:
    return disp_to_depth(disparity.astype(np.float64), predictor.spec.min_depth, predictor.spec.max_depth)


def check_calibration_drive(drive: Drive, spec) -> None:
    """DataError unless ``drive`` can calibrate a network of ``spec`` (images, and scans for LiDAR)."""
    if len(drive.image_frames) < 2:
        raise DataError(drive.path, "a calibration drive needs at least 2 images")
    if spec.needs_lidar and not drive.scan_frames:
        raise DataError(drive.path, f"this {spec.arch} network needs the LiDAR: the calibration drive has no scans")
