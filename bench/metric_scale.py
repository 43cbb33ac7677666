"""The paper's claim in miniature: LiDARTouch depth is metric, a camera-only metric baseline is not, for
every network of the paper, each given the same CPU budget (wall-clock seconds of training).

Models (configs/ beside each):
  LiDARTouch-Monodepth2-L, -S2D, -NLSPN, -ACMNet, -SAN: PnP poses from the 4-beam LiDAR, photometric +
      masked L4 loss with the paper's dilated LiDAR supervision (lidartouch_<arch>.yaml);
  ACMNet naive L4: the LiDAR alone, no photometric term (acmnet_naive_l4.yaml; the paper's failing
      ablation); ACMNet supervised with ground truth (acmnet_supervised_gt.yaml; the upper bound, only
      with --models ...,acmnet_gt);
  Monodepth2 with a pose network and IMU (OXTS) translation supervision (camera only).
Every model is evaluated WITHOUT rescaling: AbsRel, RMSE, delta < 1.25, the median scale ratio
(median prediction / median ground truth per image, then the median over images) and CDR(0.5) on the
vehicle masks, on frames it never trained on and, beside them, on its training frames:

1. Synthetic: trained on a synthetic drive with lead vehicles (seed 21), evaluated on another (seed 22;
   exact ground truth and instance masks).
2. Real: trained on frames 0-34 of the real drive of ../shared/data, evaluated on frames 36-50 (never
   trained on; 35 is only a source image of 34) against their 64-beam scans projected into the image,
   beside the classical completions of the same 4-beam input (nearest fill, ring interpolation: the free
   baselines a learned model must beat).

    python bench/metric_scale.py [--budget 240] [--models md2l,acmnet,...] [--height 96 --width 320]
                                 [--skip-real] [--skip-synthetic] [--steps N] [--precision auto|fp32|bf16]

Settings for short CPU runs (all models): batch 4, lr 5e-4 with the official step schedule (x0.1 when
half the budget is spent, so the checkpoint is not a noisy high-lr step), the trainer's precision
(auto: bf16 + channels-last where the CPU computes bf16) unless --precision says otherwise.
Without the LiDAR dilation, a few
hundred steps leave the multi-scale network metric only on the LiDAR rows (scale ratio 1.19 synthetic,
1.65 real at 240 s); with it, 0.99-1.17 synthetic and 0.98 real. The goals (every LiDARTouch network
metric, scale ratio in [0.9, 1.1]; LiDARTouch-ACMNet at least as good as LiDARTouch-Monodepth2-L on
AbsRel on the synthetic test drive; the naive ablation far from it; every learned LiDAR model better
than the best classical completion on the held-out real frames) are checked and printed under the tables.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from common import build_pose_cache, real_drive_path

from geoservice.kitti.drive import open_drive
from geoservice.synth.writer import write_synthetic_drive
from learn.config import load_config
from learn.data.dataset import DepthDataset, valid_targets
from learn.deploy.inference import DepthPredictor
from learn.evaluation.classical import ClassicalPredictor
from learn.evaluation.evaluate import Evaluation, evaluate_drive
from learn.training.trainer import Training, dataset_config, with_resolution

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BASELINE = "baseline"
# key: (label, config, extra overrides)
MODELS = {
    "md2l": ("LiDARTouch-Monodepth2-L", "lidartouch_monodepth2l.yaml", ["loss.lidar_dilation=10"]),
    "s2d": ("LiDARTouch-S2D", "lidartouch_s2d.yaml", []),
    "nlspn": ("LiDARTouch-NLSPN", "lidartouch_nlspn.yaml", []),
    "acmnet": ("LiDARTouch-ACMNet", "lidartouch_acmnet.yaml", []),
    "san": ("LiDARTouch-SAN", "lidartouch_san.yaml", []),
    "acmnet_naive": ("ACMNet naive L4 (LiDAR only)", "acmnet_naive_l4.yaml", []),
    "acmnet_gt": ("ACMNet supervised GT (upper bound)", "acmnet_supervised_gt.yaml", []),
    BASELINE: ("Monodepth2 + pose net + IMU", "monodepth2_posenet_imu.yaml", []),
}
LIDARTOUCH = ("md2l", "s2d", "nlspn", "acmnet", "san")
DEFAULT_MODELS = (*LIDARTOUCH, "acmnet_naive", BASELINE)
REAL_TRAIN = range(0, 35)
REAL_TEST = range(36, 51)
CLASSICAL = (ClassicalPredictor("nearest"), ClassicalPredictor("rings"))


def _config(name: str, extra: list[str], args):
    # A time budget instead of a step count: the schedule's halfway is half the budget.
    budget = ([f"optim.max_steps={args.steps}"] if args.steps else
              ["optim.max_steps=1000000", f"run.time_budget_s={args.budget}"])
    sets = [f"data.batch_size={args.batch}", "run.log_every=10", f"optim.lr={args.lr}", *budget,
            "optim.schedule=official", "run.checkpoint_every=1000000", "data.cache_images=true",
            f"run.precision={args.precision}", f"run.channels_last={str(args.precision != 'fp32').lower()}", *extra]
    return with_resolution(load_config(CONFIGS / name, sets), args.height, args.width)


def train_for(key: str, drive, frames, cache: Path | None, out: Path, args) -> tuple[Path, int]:
    """Train model ``key`` on the targets ``frames`` of ``drive`` for the budget; its last checkpoint and
    the steps taken."""
    _, name, extra = MODELS[key]
    cfg = _config(name, extra, args)
    config = dataset_config(cfg)
    samples = [(0, t) for t in valid_targets(drive, config.source_offsets) if t in frames]
    dataset = DepthDataset([drive], config, samples, pose_cache=cache)
    result = Training.create(cfg, dataset, out).run()
    return result.last, result.steps


def _cells(ev: Evaluation) -> str:
    m = ev.metric
    cdr = f"{100 * ev.cdr.get(0.5, float('nan')):5.1f}%" if ev.cdr_masks else "     -"
    return f"{m.abs_rel:7.3f} {m.rmse:7.3f} {m.a1:6.3f} {m.scale_ratio_median:6.3f} {cdr:>6s}"


def table(title: str, train_drive, train_frames, test_drive, test_frames, args, tmp: Path) -> dict[str, Evaluation]:
    """Train every model of ``args.models`` and print its row; the held-out evaluations by model key."""
    cache = build_pose_cache(train_drive, tmp / f"{title}.sqlite")
    budget = f"{args.steps} steps" if args.steps else f"{args.budget:.0f} s"
    train_eval = sorted(set(train_frames) & set(train_drive.scan_frames) & set(train_drive.image_frames))
    print(f"\n{title}: trained on {train_drive.name} frames {train_eval[0]}-{train_eval[-1]}, tested on "
          f"{test_drive.name} frames {test_frames[0]}-{test_frames[-1]} (never trained on); "
          f"{args.height}x{args.width}, {budget} of training each; no rescaling")
    print(f"{'model':36s} {'steps':>6s} | {'test: AbsRel':>12s} {'RMSE m':>7s} {'d1':>6s} {'scale':>6s} "
          f"{'CDR.5':>6s} | {'train: AbsRel':>13s} {'scale':>6s}")
    results = {}
    rows = [(k, *MODELS[k]) for k in args.models]
    for key, label, _, _ in rows:
        ckpt, steps = train_for(key, train_drive, set(train_frames), cache, tmp / title / key, args)
        predictor = DepthPredictor.load(ckpt)
        test = evaluate_drive(predictor, test_drive, test_frames)
        train = evaluate_drive(predictor, train_drive, train_eval)
        results[key] = test
        print(f"{label:36s} {steps:6d} | {_cells(test):>41s} | {train.metric.abs_rel:13.3f} "
              f"{train.metric.scale_ratio_median:6.3f}", flush=True)
    for classical in CLASSICAL:
        results[classical.label] = evaluate_drive(classical, test_drive, test_frames)
        print(f"{classical.label:36s} {'-':>6s} | {_cells(results[classical.label]):>41s} |")
    goals(results)
    return results


def goals(results: dict[str, Evaluation]) -> None:
    def yes(ok: bool) -> str:
        return "yes" if ok else "NO"

    for key in LIDARTOUCH:
        if key in results:
            s = results[key].metric.scale_ratio_median
            print(f"goal: {MODELS[key][0]} metric, scale {s:.3f} in [0.9, 1.1]: {yes(0.9 <= s <= 1.1)}")
    if "acmnet" in results and "md2l" in results:
        a, m = results["acmnet"].metric.abs_rel, results["md2l"].metric.abs_rel
        print(f"goal: LiDARTouch-ACMNet AbsRel {a:.3f} <= LiDARTouch-Monodepth2-L {m:.3f}: {yes(a <= m)}")
    if "acmnet" in results and "acmnet_naive" in results:
        a, n = results["acmnet"].metric.abs_rel, results["acmnet_naive"].metric.abs_rel
        print(f"goal: naive L4 far from LiDARTouch-ACMNet: AbsRel {n:.3f} against {a:.3f} ({n / a:.1f}x)")
    best = min((c.label for c in CLASSICAL), key=lambda k: results[k].metric.abs_rel)
    near = results[best].metric.abs_rel
    for key in (*LIDARTOUCH, "acmnet_gt"):
        if key in results:
            a = results[key].metric.abs_rel
            print(f"goal: {MODELS[key][0]} beats the best classical completion ({best}): AbsRel {a:.3f} < "
                  f"{near:.3f}: {yes(a < near)}")
    if BASELINE in results and "md2l" in results:
        ours, base = results["md2l"], results[BASELINE]
        if ours.cdr_masks and base.cdr_masks:
            lower = ours.cdr.get(0.5, 1.0) < base.cdr.get(0.5, 0.0)
            print(f"goal: LiDARTouch-Monodepth2-L CDR(0.5) lower than the camera-only baseline's: {yes(lower)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=240.0, help="training seconds per model (default 240)")
    ap.add_argument("--models", default=",".join(DEFAULT_MODELS),
                    help=f"comma-separated, of {', '.join(MODELS)} (default: all but acmnet_gt)")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--frames", type=int, default=40, help="frames of the synthetic training drive")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--steps", type=int, help="train this many steps instead of --budget seconds (bit-reproducible)")
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                    help="training precision (default auto, the trainer's: bf16 + channels-last where the CPU "
                         "computes bf16; fp32 without channels-last)")
    args = ap.parse_args()
    args.models = [m for m in args.models.split(",") if m]
    unknown = set(args.models) - set(MODELS)
    if unknown:
        ap.error(f"unknown models {sorted(unknown)}; allowed: {', '.join(MODELS)}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.skip_synthetic:
            size = dict(width=args.width * 2, height=args.height * 2)
            train = open_drive(write_synthetic_drive(tmp / "train", args.frames, seed=21, lead_vehicles=2,
                                                     workers=2, **size))
            test = open_drive(write_synthetic_drive(tmp / "test", 20, seed=22, lead_vehicles=2, workers=2,
                                                    drive_id=2, **size))
            table("synthetic", train, train.frames, test, test.paired_frames,
                  args, tmp)
        if not args.skip_real:
            real = open_drive(real_drive_path())
            table("real", real, REAL_TRAIN, real, list(REAL_TEST), args, tmp)


if __name__ == "__main__":
    main()
