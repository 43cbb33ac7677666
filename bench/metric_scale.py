"""The paper's claim in miniature: LiDARTouch depth is metric, a camera-only metric baseline is not.

Two models, the same CPU budget (wall-clock seconds of training) each:
  A. LiDARTouch-Monodepth2-L: PnP poses from the 4-beam LiDAR, photometric + masked L4 loss;
  B. Monodepth2 with a pose network and IMU (OXTS) translation supervision (camera only).
Both are evaluated WITHOUT rescaling: AbsRel, RMSE, delta < 1.25, the median scale ratio
(median prediction / median ground truth per image, then the median over images) and CDR(0.5)
on the vehicle masks.

1. Synthetic: trained on one synthetic drive with lead vehicles, evaluated on another (exact
   ground truth and instance masks).
2. Real: trained on the real drive of ../shared/data and evaluated on the same frames against its
   64-beam scans projected into the image (the excerpt has no separate test drive and no masks).

    python bench/metric_scale.py [--budget 400] [--height 96 --width 320] [--skip-real] [--steps N]

Settings for short CPU runs (both models unless said): batch 4, lr 5e-4 with the official step
schedule (x0.1 when half the budget is spent, so the checkpoint is not a noisy high-lr step), and for
LiDARTouch the paper's dilated LiDAR supervision (2 iterations of a 10x10 dilation). Without the
dilation, a few hundred steps leave the multi-scale network metric only on the LiDAR rows (scale
ratio 1.19 synthetic, 1.65 real at 240 s); with it, 0.99-1.17 synthetic and 0.98 real.
The goal (LiDARTouch metric, scale ratio in [0.9, 1.1], and a lower CDR(0.5) than the baseline) is
checked and printed under each table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import real_drive_path

from geoservice.drive import open_drive
from geoservice.posebuild import PoseBuildParams, build_poses, plan_drive
from geoservice.posecache import PoseCache
from geoservice.synth.writer import write_synthetic_drive
from learn.config import load_config
from learn.evaluate import evaluate_drive
from learn.inference import DepthPredictor
from learn.trainer import Training, build_dataset, with_resolution

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
LIDARTOUCH = "LiDARTouch-Monodepth2-L (PnP, P+L4)"
BASELINE = "Monodepth2 + pose net + IMU"
MODELS = {LIDARTOUCH: ("lidartouch_monodepth2l.yaml", ["loss.lidar_dilation=10"]),
          BASELINE: ("monodepth2_posenet_imu.yaml", [])}


def _config(name: str, extra: list[str], args):
    # A time budget instead of a step count: the schedule's halfway is half the budget.
    budget = ([f"optim.max_steps={args.steps}"] if args.steps else
              ["optim.max_steps=1000000", f"run.time_budget_s={args.budget}"])
    sets = [f"data.batch_size={args.batch}", "run.log_every=10", f"optim.lr={args.lr}", *budget,
            "optim.schedule=official", "run.checkpoint_every=1000000", "data.cache_images=true", *extra]
    return with_resolution(load_config(CONFIGS / name, sets), args.height, args.width)


def train_for(name: str, extra: list[str], drive, cache: Path | None, out: Path, args) -> tuple[Path, int]:
    """Train config ``name`` (with overrides ``extra``) for ``args.budget`` seconds; its last checkpoint
    and the steps taken."""
    cfg = _config(name, extra, args)
    result = Training.create(cfg, build_dataset(cfg, [drive], cache), out).run()
    return result.last, result.steps


def pose_cache(drive, path: Path) -> Path:
    params = PoseBuildParams(beams=4, offsets=(-1, 1))
    with PoseCache(path, params.to_dict()) as cache:
        build_poses([plan_drive(drive, params)], cache, params, workers=2)
    return path


def table(title: str, train_drive, test_drive, args, tmp: Path) -> None:
    cache = pose_cache(train_drive, tmp / f"{title}.sqlite")
    print(f"\n{title}: train {train_drive.name} ({len(train_drive.frames)} frames), "
          f"test {test_drive.name}, {args.height}x{args.width}, "
          + (f"{args.steps} steps" if args.steps else f"{args.budget:.0f} s") + " of training each")
    print(f"{'model':40s} {'steps':>6s} {'AbsRel':>7s} {'RMSE m':>7s} {'d<1.25':>7s} {'scale':>6s} "
          f"{'CDR(0.5)':>9s} {'masks':>6s}")
    results = {}
    for label, (cfg_name, extra) in MODELS.items():
        ckpt, steps = train_for(cfg_name, extra, train_drive, cache, tmp / title / cfg_name, args)
        ev = evaluate_drive(DepthPredictor.load(ckpt), test_drive)
        results[label] = ev
        m = ev.metric
        cdr = ev.cdr.get(0.5, float("nan"))
        cdr_text = f"{100 * cdr:8.1f}%" if ev.cdr_masks else "       -"
        print(f"{label:40s} {steps:6d} {m.abs_rel:7.3f} {m.rmse:7.3f} {m.a1:7.3f} {m.scale_ratio_median:6.3f} "
              f"{cdr_text:>9s} {ev.cdr_masks:6d}", flush=True)
    ours, base = results[LIDARTOUCH], results[BASELINE]
    scale = ours.metric.scale_ratio_median
    print(f"goal: LiDARTouch scale ratio {scale:.3f} in [0.9, 1.1]: {'yes' if 0.9 <= scale <= 1.1 else 'NO'}", end="")
    if ours.cdr_masks and base.cdr_masks:
        lower = ours.cdr.get(0.5, 1.0) < base.cdr.get(0.5, 0.0)
        print(f"; CDR(0.5) lower than the baseline's: {'yes' if lower else 'NO'}")
    else:
        print("; CDR: no instance masks on this drive")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=400.0, help="training seconds per model (default 400)")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--frames", type=int, default=40, help="frames of the synthetic training drive")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--steps", type=int, help="train this many steps instead of --budget seconds (bit-reproducible)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        size = dict(width=args.width * 2, height=args.height * 2)
        train = open_drive(write_synthetic_drive(tmp / "train", args.frames, seed=21, lead_vehicles=2, workers=2,
                                                 **size))
        test = open_drive(write_synthetic_drive(tmp / "test", 20, seed=22, lead_vehicles=2, workers=2, drive_id=2,
                                                **size))
        table("synthetic", train, test, args, tmp)
        if not args.skip_real:
            real = open_drive(real_drive_path())
            table("real", real, real, args, tmp)


if __name__ == "__main__":
    main()
