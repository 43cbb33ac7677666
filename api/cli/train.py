"""``lidartouch train``: train a depth network the LiDARTouch way."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from api.cli.common import CommandError, print_table, progress_bar
from api.cli.evaluate import print_classical, print_depth_evaluation
from geoservice import jsonio
from geoservice.depth.completion import METHODS
from geoservice.fileio import atomic_write_text
from geoservice.kitti.drive import Drive, open_drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.drive_poses import drive_trajectory
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.plan import plan_drive
from learn.config import ConfigError, TrainConfig, load_config
from learn.data.splits import samples_from_split
from learn.deploy.inference import DepthPredictor
from learn.evaluation.accumulated_input import AccumulatedInputPredictor
from learn.evaluation.classical import ClassicalPredictor
from learn.evaluation.evaluate import evaluate_each
from learn.training.trainer import Training, build_dataset, with_resolution


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Train a depth network with the LiDARTouch losses (photometric with PnP poses + LiDAR) or "
                     "the ablations of the paper's Table 5 (configs/). Writes RUN/config.yaml, "
                     "RUN/checkpoints/last.pt and best.pt, RUN/metrics.jsonl and TensorBoard logs under "
                     "RUN/tensorboard. Run it again with the same --out to resume exactly where it stopped. "
                     "Under torchrun (--nproc-per-node K) it trains with DDP.")
    p.add_argument("--config", help="YAML config (default: LiDARTouch Monodepth2-L, PnP poses, masked L4)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--drive", action="append", help="training drive folder (repeat for several): every frame "
                                                       "with its image, scan and source frames is a target")
    src.add_argument("--kitti-root", help="KITTI raw root holding date/drive folders: the targets are exactly the "
                                          "frames of --split (e.g. ../shared/data/splits/eigen_train_files.txt)")
    src.add_argument("--data-root", help="folder that the config's data.train_drives and data.val_drives are "
                                         "relative to (configs/cpu_recipe.yaml: ../shared/data)")
    p.add_argument("--split", help="split file of the training targets, with --kitti-root; a listed frame whose "
                                   "image, scan or source frames are missing is skipped and reported")
    p.add_argument("--val-split", help="split file of validation frames under --kitti-root, evaluated at every "
                                       "checkpoint (Eigen metrics, no rescaling; val/... in the logs); best.pt is "
                                       "then the checkpoint of the lowest validation AbsRel")
    p.add_argument("--gt-root", help="KITTI's annotated depth tree (train/ and val/) for the validation ground "
                                     "truth; without it, each drive's proj_depth/ or its projected scan")
    p.add_argument("--out", required=True, help="run folder (resumed when it holds a checkpoint)")
    p.add_argument("--pose-cache", help="pose cache (SQLite) for a PnP config; built into RUN/poses.sqlite if "
                                        "not given")
    p.add_argument("--max-steps", type=int, help="stop after N optimisation steps (overrides optim.epochs)")
    p.add_argument("--height", type=int, help="training height (multiple of 32)")
    p.add_argument("--width", type=int, help="training width (multiple of 32)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set optim.lr=2e-4 --set loss.lidar=hinted")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes for building poses")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def make_config(args) -> TrainConfig:
    try:
        extra = list(args.set)
        if args.max_steps:
            extra.append(f"optim.max_steps={args.max_steps}")
        cfg = with_resolution(load_config(args.config, extra), args.height, args.width)
    except (ConfigError, ValueError) as exc:
        raise CommandError(str(exc).splitlines()[0]) from None
    if cfg.data.cache_dir is None:
        # Decoded frames and LiDAR returns on disk: every later epoch and worker reads them back.
        data = cfg.data.model_copy(update={"cache_dir": str(Path(args.out) / "frame_cache")})
        cfg = cfg.model_copy(update={"data": data})
    return cfg


def pose_source_for(cfg: TrainConfig, drives: list, targets: list[list[int] | None] | None, out: Path,
                    pose_cache: str | None, workers: int, quiet: bool):
    """What the dataset reads poses from: a cache file (built first if needed, for ``targets`` per
    drive, default every frame), the service, or nothing."""
    if cfg.pose.source in ("posenet", "none"):
        return None
    if cfg.pose.source == "service":
        from api.client.poses import HttpPoseSource

        return HttpPoseSource(cfg.pose.service_url, cfg.pose.service_api_key, cfg.pose.method,
                              retries=cfg.pose.service_retries, block=cfg.pose.service_batch)
    if pose_cache:
        if not Path(pose_cache).exists():
            raise CommandError(f"--pose-cache {pose_cache} does not exist")
        return Path(pose_cache)
    path = out / "poses.sqlite"
    params = PoseBuildParams(beams=cfg.data.beams, offsets=tuple(cfg.data.source_offsets))
    plans = [plan_drive(d, params, None if targets is None else targets[i]) for i, d in enumerate(drives)]
    out.mkdir(parents=True, exist_ok=True)
    with PoseCache(path, params.to_dict()) as cache, \
            progress_bar(sum(len(p.requested) for p in plans), "poses", quiet) as advance:
        build_poses(plans, cache, params, workers=workers, progress=advance)
    return path


@dataclass
class Targets:
    """The training drives, their (drive index, frame) targets (None: every valid frame), the
    validation frames, and the line reporting what a split lists but lacks."""

    drives: list[Drive]
    samples: list[tuple[int, int]] | None
    validation: list[tuple[Drive, int]]
    report: str | None = None

    def frames_per_drive(self) -> list[list[int]] | None:
        if self.samples is None:
            return None
        out: list[list[int]] = [[] for _ in self.drives]
        for i, f in self.samples:
            out[i].append(f)
        return out

    def posed_drives(self, cfg: TrainConfig) -> tuple[list[Drive], list[list[int] | None] | None]:
        """The drives whose poses the run reads and the frames of each (None: every frame): the
        training drives' targets, and every frame of the validation drives when the network's input
        holds past frames' beams (data.input_accumulate)."""
        per_drive = self.frames_per_drive()
        names = {d.name for d in self.drives}
        extra = [] if not cfg.data.input_accumulate else list({d.name: d for d, _ in self.validation
                                                                if d.name not in names}.values())
        if not extra:
            return self.drives, per_drive
        return self.drives + extra, None if per_drive is None else per_drive + [None] * len(extra)


def drive_targets(root: Path, cfg: TrainConfig, gt_root: str | None) -> Targets:
    """The config's training drives (every valid frame) and validation drives (every frame with an
    image and a scan), under ``root``."""
    if not cfg.data.train_drives:
        raise CommandError("--data-root needs data.train_drives in the config (folders relative to it)")
    overlap = sorted(set(cfg.data.train_drives) & set(cfg.data.val_drives))
    if overlap:
        raise CommandError(f"data.val_drives must not be trained on: {', '.join(overlap)}")

    def opened(name: str) -> Drive:
        path = root / name
        if not path.is_dir():
            raise CommandError(f"drive {name} of the config is not under --data-root {root}")
        return open_drive(path, gt_root)

    drives = [opened(d) for d in cfg.data.train_drives]
    validation = []
    for name in cfg.data.val_drives:
        drive = opened(name)
        validation += [(drive, f) for f in drive.paired_frames]
    return Targets(drives, None, validation)


def targets_of(args, cfg: TrainConfig) -> Targets:
    if args.data_root:
        if args.split or args.val_split:
            raise CommandError("--split and --val-split go with --kitti-root, not --data-root")
        return drive_targets(Path(args.data_root), cfg, args.gt_root)
    if args.drive:
        if args.split or args.val_split:
            raise CommandError("--split and --val-split go with --kitti-root, not --drive")
        return Targets([open_drive(d, args.gt_root) for d in args.drive], None, [])
    if not args.split:
        raise CommandError("--kitti-root needs --split")
    found = samples_from_split(args.split, args.kitti_root, tuple(cfg.data.source_offsets), args.gt_root)
    reports = [found.report(f"split {args.split}")]
    if not found.samples:
        raise CommandError(f"none of the frames of {args.split} can be trained on under {args.kitti_root}"
                           + (f" ({reports[0]})" if reports[0] else ""))
    validation: list[tuple[Drive, int]] = []
    if args.val_split:
        val = samples_from_split(args.val_split, args.kitti_root, (), args.gt_root)
        if not val.samples:
            raise CommandError(f"none of the frames of {args.val_split} is under {args.kitti_root}")
        validation = val.items
        reports.append(val.report(f"validation split {args.val_split}"))
    return Targets(found.drives, found.samples, validation, "; ".join(r for r in reports if r) or None)


def _write_skipped(out: Path, targets: Targets, main: bool) -> None:
    if targets.report is None:
        return
    print(f"lidartouch train: warning: {targets.report}", file=sys.stderr)
    if main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "skipped.txt", targets.report + "\n")


def run(args: argparse.Namespace) -> int:
    cfg = make_config(args)
    out = Path(args.out)
    targets = targets_of(args, cfg)
    source = pose_source_for(cfg, *targets.posed_drives(cfg), out, args.pose_cache, args.workers, args.quiet)
    try:
        dataset = build_dataset(cfg, targets.drives, source, samples=targets.samples)
        training = Training.create(cfg, dataset, out, validation=targets.validation)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    _write_skipped(out, targets, training.env.is_main)
    start = training.step
    with progress_bar(training.total_steps, "train", args.quiet or not training.env.is_main) as advance:
        if start:
            advance(start)
        training.progress = lambda step, total: advance(1)
        result = training.run()
    if training.env.is_main:
        print_table([["targets", len(dataset)], ["steps", f"{result.steps} (from {start})"],
                     ["last loss", f"{result.loss:.4f}"], ["samples / s", f"{result.samples_per_second:.2f}"],
                     ["time", f"{result.seconds:.1f} s"], ["last checkpoint", result.last],
                     ["best checkpoint", f"{result.best or '-'} (by {training.checkpoints.best_by})"]], ["train", ""])
        if targets.validation and result.best is not None:
            validation_table(result.best, targets.validation, out, args.quiet, source)
    return 0


def validation_table(best: Path, validation: list[tuple[Drive, int]], out: Path, quiet: bool,
                     pose_cache: Path | None = None) -> None:
    """Print the best checkpoint's Eigen metrics on the validation frames beside the classical
    completions of the same LiDAR input (no learning), and write them to RUN/validation.json.
    ``pose_cache``: the run's, for a network fed past frames' beams."""
    predictor = DepthPredictor.load(best)
    classical = [ClassicalPredictor(m, predictor.spec.beams) for m in METHODS]
    fed = predictor
    if predictor.spec.input_accumulate:
        fed = AccumulatedInputPredictor(predictor, lambda drive: drive_trajectory(drive, "cache", pose_cache))
    with progress_bar(len(validation), "validate best", quiet) as advance:
        result, *baselines = evaluate_each([fed, *classical], validation, "auto", advance)
    by_label = {c.label: r for c, r in zip(classical, baselines, strict=True)}
    print(f"validation, {best.name} at step {predictor.step}, {result.frames} frames:")
    print_depth_evaluation(result)
    print_classical(by_label)
    atomic_write_text(out / "validation.json", jsonio.dumps(
        {"checkpoint": str(best), "step": predictor.step, **result.as_dict(),
         "classical": {k: r.metric.as_dict() for k, r in by_label.items()}}, indent=2) + "\n")
