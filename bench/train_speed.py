"""Training and inference speed of Monodepth2-L (LiDARTouch loss, PnP poses), 192x640 by default.

Training: samples/s of full optimisation steps (``Training.train_step``: forward of the depth network,
warping of both sources at 4 scales, the loss, backward, Adam) on batches of real frames loaded
beforehand, so the number is the model's; the data loading time per sample is reported beside it.
Beside each whole step, the bare network step on the same batches (forward, the mean of its outputs
as the loss, backward, Adam): the whole step's ms over the bare one's is what everything around the
network costs. Then the profile of the whole step by its named ranges (step/network, step/objective,
step/backward, step/optimizer; ms per step). Inference: ms per frame through ``DepthPredictor``
(resize, network, upsampling to 1242x375). CPU in fp32 and in `run.precision: auto` (bf16 autocast +
channels-last where the CPU computes bf16), and CUDA alike when a GPU is present.

    python bench/train_speed.py [--height 192 --width 640] [--batch 4] [--steps 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from functools import partial
from pathlib import Path

import torch
from common import build_pose_cache, call_ms, real_drive_path

from geoservice.kitti.drive import open_drive
from learn.checkpoint import Checkpoint, save_checkpoint
from learn.config import load_config
from learn.data.batch import collate
from learn.deploy.inference import DepthPredictor
from learn.evaluation.evaluate import predict_frame
from learn.precision import autocast, autocast_dtype, precision_name
from learn.training.step import run_network
from learn.training.trainer import Training, build_dataset, with_resolution

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "lidartouch_monodepth2l.yaml"


RANGES = ("step/network", "step/objective", "step/backward", "step/optimizer")


def timed(fn, batches, dev: torch.device) -> float:
    """Median ms of ``fn(batch)`` over the batches (each moved to ``dev`` first, not timed)."""
    sync = torch.cuda.synchronize if dev.type == "cuda" else None
    return statistics.median(call_ms(partial(fn, b.to(dev)), sync) for b in batches)


def bare_step(training: Training, batch) -> None:
    """The network's own step: forward as the training runs it, the mean of its outputs, backward, Adam."""
    with autocast(training.device, training.autocast_dtype):
        disps = run_network(training.train_model, batch.image_aug, batch, training.spec)
    loss = sum(d.float().mean() for d in disps)
    training.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    training.optimizer.step()


def profile(training: Training, batches, dev: torch.device) -> dict[str, float]:
    """ms per step in each named range of the whole step (CPU time of the range's events)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for b in batches:
            training.train_step(b.to(dev))
    totals = {e.key: e.cpu_time_total / 1000 / len(batches) for e in prof.key_averages() if e.key in RANGES}
    return {r: totals.get(r, 0.0) for r in RANGES}


def measure(device: str, precision: str, args, dataset, batches, tmp: Path) -> tuple[float, float, dict]:
    sets = [f"data.batch_size={args.batch}", f"run.device={device}", f"run.precision={precision}",
            f"run.channels_last={str(precision != 'fp32').lower()}", "optim.max_steps=1000"]
    cfg = with_resolution(load_config(CONFIG, sets), args.height, args.width)
    training = Training.create(cfg, dataset, tmp / f"run-{device}-{precision}")
    dev = training.device
    training.train_step(batches[0].to(dev))   # warm-up (allocations, kernels)
    whole_ms = timed(lambda b: training.train_step(b, with_signs=False), batches[1:], dev)
    bare_step(training, batches[0].to(dev))
    bare_ms = timed(lambda b: bare_step(training, b), batches[1:], dev)
    parts = profile(training, batches[1:3], dev)
    train_sps = args.batch / whole_ms * 1000
    ckpt = tmp / f"m-{device}.pt"
    save_checkpoint(ckpt, Checkpoint(training.spec, cfg.model_dump(), training.model.state_dict()))
    predictor = DepthPredictor.load(ckpt, device)
    drive = dataset.drives[0]
    predict_frame(predictor, drive, 10)
    t0 = time.perf_counter()
    frames = range(10, 10 + args.frames)
    for f in frames:
        predict_frame(predictor, drive, f)
    infer_ms = 1000 * (time.perf_counter() - t0) / len(frames)
    return train_sps, infer_ms, {"whole": whole_ms, "bare": bare_ms, **parts}


def autocast_label(device: str) -> str:
    dtype = autocast_dtype("auto", torch.device(device))
    return "fp32 (no native bf16)" if dtype is None else f"channels-last + {precision_name(dtype)} autocast"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5, help="timed training steps (after one warm-up step)")
    ap.add_argument("--frames", type=int, default=10, help="timed inference frames")
    args = ap.parse_args()
    drive = open_drive(real_drive_path())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build_pose_cache(drive, tmp / "poses.sqlite")
        cfg = with_resolution(load_config(CONFIG), args.height, args.width)
        dataset = build_dataset(cfg, [drive], tmp / "poses.sqlite")
        t0 = time.perf_counter()
        n = (args.steps + 1) * args.batch
        samples = [dataset[i % len(dataset)] for i in range(n)]
        load_ms = 1000 * (time.perf_counter() - t0) / n
        batches = [collate(samples[i:i + args.batch]) for i in range(0, n, args.batch)]
        threads = torch.get_num_threads()
        rows = [("cpu", "fp32", f"cpu fp32 ({threads} threads)"),
                ("cpu", "auto", f"cpu {autocast_label('cpu')} ({threads} threads)")]
        if torch.cuda.is_available():
            name = torch.cuda.get_device_name(0)
            rows += [("cuda", "fp32", f"cuda fp32 ({name})"),
                     ("cuda", "auto", f"cuda {autocast_label('cuda')} ({name})")]
        print(f"Monodepth2-L, LiDARTouch loss (PnP, P+L4 masked, 2 sources, 4 scales), {args.height}x{args.width}, "
              f"batch {args.batch}; data loading {load_ms:.0f} ms/sample on the CPU (not in the figures below)")
        print(f"{'device':40s} {'train samples/s':>16s} {'inference ms/frame':>19s} {'step ms':>8s} "
              f"{'bare ms':>8s} {'x bare':>7s}   profile ms/step: " + " / ".join(r.split("/")[1] for r in RANGES))
        for device, precision, label in rows:
            sps, ms, t = measure(device, precision, args, dataset, batches, tmp)
            print(f"{label:40s} {sps:16.2f} {ms:19.1f} {t['whole']:8.0f} {t['bare']:8.0f} "
                  f"{t['whole'] / t['bare']:7.2f}   " + " / ".join(f"{t[r]:.0f}" for r in RANGES), flush=True)


if __name__ == "__main__":
    main()
