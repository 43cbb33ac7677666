"""Training input pipeline speed: samples/s of the LiDARTouch training samples of the real drive (target
and two source images resized, jitter and flip, the 4-beam sparse depth, poses from a cache), through
a DataLoader with 1 worker and with one per CPU, at 192x640 and 384x1280.

Rows: the pipeline as it was before the frame cache and the OpenCV hue jitter (every sample decodes
three PNGs, projects a scan and jitters the hue in torch alone), without the frame cache, with the
disk frame cache while it fills (first epoch), and with it filled (every later epoch; `lidartouch
train` keeps it in RUN/frame_cache). A GPU step of Monodepth2-L at 192x640 takes a few tens of ms for a batch,
so the pipeline must deliver on the order of a hundred samples per second not to be the bottleneck.

    python bench/data_speed.py [--sizes 192x640,384x1280] [--batch 4] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from common import build_pose_cache, real_drive_path
from torch.utils.data import DataLoader

import learn.data.augment as augment
from geoservice.kitti.drive import open_drive
from learn.config import load_config
from learn.data.batch import collate
from learn.training.trainer import build_dataset, with_resolution

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "lidartouch_monodepth2l.yaml"


def samples_per_second(dataset, batch: int, workers: int) -> float:
    """One pass over ``dataset`` in batches, as the trainer's DataLoader makes them."""
    loader = DataLoader(dataset, batch_size=batch, collate_fn=collate, num_workers=workers,
                        persistent_workers=False)
    t0 = time.perf_counter()
    n = sum(b.image.shape[0] for b in loader)
    return n / (time.perf_counter() - t0)


@contextmanager
def torch_hue() -> Iterator[None]:
    """The hue jitter in torch alone, as the pipeline had it (DataLoader workers fork with it)."""
    fast = augment.shift_hue
    augment.shift_hue = augment.shift_hue_torch
    try:
        yield
    finally:
        augment.shift_hue = fast


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="192x640,384x1280", help="HxW training resolutions")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="the 'all workers' count")
    args = ap.parse_args()
    drive = open_drive(real_drive_path())
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        build_pose_cache(drive, tmp / "poses.sqlite", args.workers)
        counts = sorted({1, args.workers})
        print(f"{drive.name}, batch {args.batch}, samples/s through a DataLoader (one pass over the drive's "
              f"targets); {os.cpu_count()} CPUs")
        print(f"{'resolution':10} {'pipeline':34} " + " ".join(f"{f'{w} workers':>10}" for w in counts))
        for size in args.sizes.split(","):
            h, w = (int(v) for v in size.split("x"))
            rows: dict[str, list[float]] = {"before (no cache, torch hue)": [], "no frame cache": [],
                                            "frame cache, first epoch": [], "frame cache, later epochs": []}
            for workers in counts:
                cfg = with_resolution(load_config(CONFIG), h, w)
                with torch_hue():
                    rows["before (no cache, torch hue)"].append(
                        samples_per_second(build_dataset(cfg, [drive], tmp / "poses.sqlite"), args.batch, workers))
                rows["no frame cache"].append(
                    samples_per_second(build_dataset(cfg, [drive], tmp / "poses.sqlite"), args.batch, workers))
                cached = cfg.model_copy(update={"data": cfg.data.model_copy(
                    update={"cache_dir": str(tmp / f"frames-{size}-{workers}")})})
                ds = build_dataset(cached, [drive], tmp / "poses.sqlite")
                rows["frame cache, first epoch"].append(samples_per_second(ds, args.batch, workers))
                rows["frame cache, later epochs"].append(samples_per_second(ds, args.batch, workers))
            for label, values in rows.items():
                print(f"{size:10} {label:34} " + " ".join(f"{v:10.1f}" for v in values))
            base = rows["before (no cache, torch hue)"][0]
            print(f"{size:10} {'speed-up over before, 1 worker':34} "
                  f"{rows['frame cache, later epochs'][0] / base:10.1f}x")


if __name__ == "__main__":
    main()
