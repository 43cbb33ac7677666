"""``lidartouch train``: train a depth network the LiDARTouch way."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from api.cli.common import CommandError, print_table, progress_bar
from geoservice.drive import open_drive
from geoservice.posebuild import PoseBuildParams, build_poses, plan_drive
from geoservice.posecache import PoseCache
from learn.config import ConfigError, TrainConfig, load_config
from learn.trainer import Training, build_dataset, with_resolution


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Train a depth network with the LiDARTouch losses (photometric with PnP poses + LiDAR) or "
                     "the ablations of the paper's Table 5 (configs/). Writes RUN/config.yaml, "
                     "RUN/checkpoints/last.pt and best.pt, RUN/metrics.jsonl and TensorBoard logs under "
                     "RUN/tensorboard. Run it again with the same --out to resume exactly where it stopped. "
                     "Under torchrun (--nproc-per-node K) it trains with DDP.")
    p.add_argument("--config", help="YAML config (default: LiDARTouch Monodepth2-L, PnP poses, masked L4)")
    p.add_argument("--drive", action="append", required=True, help="training drive folder (repeat for several)")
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
        cfg = load_config(args.config, extra)
        return with_resolution(cfg, args.height, args.width)
    except (ConfigError, ValueError) as exc:
        raise CommandError(str(exc).splitlines()[0]) from None


def pose_source_for(cfg: TrainConfig, drives: list, out: Path, pose_cache: str | None, workers: int, quiet: bool):
    """What the dataset reads poses from: a cache file (built first if needed), the service, or nothing."""
    if cfg.pose.source in ("posenet", "none"):
        return None
    if cfg.pose.source == "service":
        from learn.pose_client import HttpPoseSource

        return HttpPoseSource(cfg.pose.service_url, cfg.pose.service_api_key, cfg.pose.method)
    if pose_cache:
        if not Path(pose_cache).exists():
            raise CommandError(f"--pose-cache {pose_cache} does not exist")
        return Path(pose_cache)
    path = out / "poses.sqlite"
    params = PoseBuildParams(beams=cfg.data.beams, offsets=tuple(cfg.data.source_offsets))
    plans = [plan_drive(d, params) for d in drives]
    out.mkdir(parents=True, exist_ok=True)
    with PoseCache(path, params.to_dict()) as cache, \
            progress_bar(sum(len(p.requested) for p in plans), "poses", quiet) as advance:
        build_poses(plans, cache, params, workers=workers, progress=advance)
    return path


def run(args: argparse.Namespace) -> int:
    cfg = make_config(args)
    out = Path(args.out)
    drives = [open_drive(d) for d in args.drive]
    source = pose_source_for(cfg, drives, out, args.pose_cache, args.workers, args.quiet)
    try:
        dataset = build_dataset(cfg, drives, source)
        training = Training.create(cfg, dataset, out)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    start = training.step
    with progress_bar(training.total_steps, "train", args.quiet or not training.env.is_main) as advance:
        if start:
            advance(start)
        training.progress = lambda step, total: advance(1)
        result = training.run()
    if training.env.is_main:
        print_table([["steps", f"{result.steps} (from {start})"], ["last loss", f"{result.loss:.4f}"],
                     ["samples / s", f"{result.samples_per_second:.2f}"], ["time", f"{result.seconds:.1f} s"],
                     ["last checkpoint", result.last], ["best checkpoint", result.best or "-"]], ["train", ""])
    return 0



