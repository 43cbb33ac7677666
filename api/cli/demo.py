"""``lidartouch demo``: the end-to-end job on an embedded default (a synthetic drive), no downloads."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from api.cli.common import print_table, progress_bar
from api.cli.evaluate import print_depth_evaluation
from api.cli.info import drive_info
from api.cli.poses import print_build_reports, print_evaluation
from geoservice.depth.compare import compare_with_dense
from geoservice.depth.preview import depth_preview
from geoservice.depth.sparsify import SparsifyParams, frame_sparse_depth
from geoservice.depth.sparsify_job import run_sparsify
from geoservice.fileio import write_png
from geoservice.kitti.depth_png import write_depth_png
from geoservice.kitti.drive import open_drive
from geoservice.poses.build import build_poses
from geoservice.poses.cache import PoseCache
from geoservice.poses.estimate import PoseBuildParams
from geoservice.poses.evaluation import evaluate_cache
from geoservice.poses.plan import plan_drive
from geoservice.synth.writer import drive_path, write_synthetic_drive
from learn.config import load_config
from learn.deploy.inference import DepthPredictor
from learn.evaluation.cdr import plot_cdr, write_cdr_csv
from learn.evaluation.evaluate import evaluate_drive, predict_frame
from learn.networks.depth_net import ARCHS, DISPLAY_NAMES
from learn.training.trainer import Training, build_dataset, with_resolution


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Render a synthetic drive with lead vehicles, describe it, sparsify its LiDAR to 4 beams and "
                     "check the sparse depth against the exact ground truth, build the pose cache of the drive (SIFT + "
                     "RANSAC PnP + GTSAM) and evaluate it against the exact poses, train a small LiDARTouch depth "
                     "network (Monodepth2-L unless --arch says otherwise) on the drive and evaluate it (Eigen "
                     "metrics, CDR plot, a depth PNG and its preview: image, LiDAR and depth stacked), and call the "
                     "HTTP service once for depth and once for a pose. Needs no data and no network.")
    p.add_argument("--out", default="lidartouch-demo", help="working folder (default ./lidartouch-demo)")
    p.add_argument("--frames", type=int, default=30, help="frames of the synthetic drive (default 30)")
    p.add_argument("--seed", type=int, default=7, help="scene seed (default 7)")
    p.add_argument("--train-steps", type=int, default=150,
                   help="training steps of the small depth model (default 150, a few minutes on 2 CPU cores; "
                        "0 skips training)")
    p.add_argument("--arch", choices=ARCHS, default="monodepth2l",
                   help="the depth network to train (default monodepth2l; s2d, nlspn and acmnet work at full "
                        "resolution and take several times longer per step on a CPU; the demo gives S2D and NLSPN "
                        "a ResNet-18 body, the paper a ResNet-34)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _step(title: str) -> float:
    print(f"\n== {title}")
    return time.perf_counter()


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    t0 = _step(f"1. synthetic drive: {args.frames} frames, seed {args.seed}, 2 lead vehicles")
    path = drive_path(out / "data")
    if not (path / "synth.json").exists():
        with progress_bar(args.frames, "rendering", args.quiet) as advance:
            write_synthetic_drive(out / "data", args.frames, args.seed, lead_vehicles=2, overwrite=True,
                                  progress=advance)
    drive = open_drive(path)
    info = drive_info(drive)
    print(f"{drive.path}  ({time.perf_counter() - t0:.1f} s)")
    print(f"frames {info['frames']}, rings per scan {sorted(set(info['rings_per_scan'].values()))}, "
          f"K fx={info['calibration']['fx']:.1f} cx={info['calibration']['cx']:.1f}")

    t0 = _step("2. sparsify to 4 beams (1 ring in 16)")
    params = SparsifyParams(beams=4)
    with progress_bar(len(drive.scan_frames), "sparsify", args.quiet) as advance:
        report = run_sparsify(drive, out / "sparse_4beams", params, workers=2, progress=advance)
    entries = report.done or [{"beams_in_image": "-", "points_in_image": 0}]
    print(f"{len(report.done)} frames written, {report.skipped} already there, {len(report.failed)} failed "
          f"({time.perf_counter() - t0:.1f} s); beams in image: "
          f"{sorted({e['beams_in_image'] for e in entries})}")

    t0 = _step("3. LiDAR depth against the exact ground truth (64 beams, sub-pixel)")
    totals = {"points": 0, "within_tol": 0, "edge": 0, "occluded": 0, "nearer": 0}
    errs = []
    for f in drive.scan_frames:
        sd, _ = frame_sparse_depth(drive, f, SparsifyParams(beams=None))
        c = compare_with_dense(sd, drive.depth_gt(f))
        for k in totals:
            totals[k] += c[k]
        errs.append(np.abs(c["errors"][c["smooth"]]))
    e = np.concatenate(errs)
    n = totals["points"]
    print_table([["points compared", n],
                 ["within 1 cm", f"{100 * totals['within_tol'] / n:.2f}%"],
                 ["at depth edges", f"{100 * totals['edge'] / n:.2f}%"],
                 ["hidden from the camera", f"{100 * totals['occluded'] / n:.2f}%"],
                 ["nearer than ground truth", totals["nearer"]],
                 ["median |error| (smooth)", f"{1000 * np.median(e):.2f} mm"]], ["check", "value"])
    print(f"({time.perf_counter() - t0:.1f} s)")
    ok = totals["nearer"] == 0

    _step("4. pose cache: SIFT + RANSAC PnP on 4 beams, rejection, GTSAM smoothing (offsets -1, 1)")
    pose_params = PoseBuildParams(beams=4, offsets=(-1, 1))
    plan = plan_drive(drive, pose_params)
    with PoseCache(out / "poses.sqlite", pose_params.to_dict(), overwrite=True) as cache, \
            progress_bar(len(plan.requested), "poses", args.quiet) as advance:
        reports = build_poses([plan], cache, pose_params, workers=2, progress=advance)
    print_build_reports(reports)

    _step("5. the poses against the exact ground truth")
    with PoseCache(out / "poses.sqlite") as cache:
        evaluation = evaluate_cache(cache, "gt")
    print_evaluation(evaluation)
    ok &= evaluation.summaries["smoothed"].usable == len(plan.requested)
    checkpoint = None
    if args.train_steps > 0:
        checkpoint = train_and_evaluate(drive, out, out / "poses.sqlite", args.train_steps, args.quiet, args.arch)
        ok &= checkpoint is not None
    ok &= call_service(drive, out, checkpoint)
    return 0 if ok else 1


def call_service(drive, out: Path, checkpoint: Path | None) -> bool:
    """Step 8: the HTTP service on loopback, asked once for depth and once for a pose, then stopped."""
    import httpx

    from api.client.in_process import image_upload, lidar_uploads, serve_in_background
    from api.service.settings import Settings

    t0 = _step("8. the HTTP service: POST /v1/depth and POST /v1/pose on 127.0.0.1, then stop it")
    frame = drive.frames[len(drive.frames) // 2]
    image, source, geo = image_upload(drive, frame), image_upload(drive, frame + 1), lidar_uploads(drive, frame)
    settings = Settings(checkpoint=checkpoint, data_root=out / "data", pose_cache=out / "poses.sqlite",
                        compute_threads=2)
    ok = True
    with serve_in_background(settings) as url, httpx.Client(base_url=url, timeout=120) as client:
        print(f"serving on {url}")
        if checkpoint is not None:
            r = client.post("/v1/depth", params={"format": "json"}, files={"image": image, **geo})
            ok &= r.status_code == 200
            print(f"POST /v1/depth?format=json (frame {frame}) -> {r.status_code}: {r.text[:400]}")
        r = client.post("/v1/pose", files={"image_target": image, "image_source": source, **geo})
        ok &= r.status_code == 200
        body = r.json()
        T = body.get("T")
        print(f"POST /v1/pose (target {frame}, source {frame + 1}) -> {r.status_code}: status {body.get('status')}, "
              f"inliers {body.get('inliers')}, t = {None if T is None else [round(row[3], 3) for row in T[:3]]} m")
    print(f"server stopped ({time.perf_counter() - t0:.0f} s)")
    return ok


def train_and_evaluate(drive, out: Path, poses: Path, steps: int, quiet: bool, arch: str = "monodepth2l"
                       ) -> Path | None:
    """Steps 6-7: a small LiDARTouch network on the drive, its metrics, a depth PNG with its preview
    (image, LiDAR, depth) and the CDR plot."""
    name = f"LiDARTouch-{DISPLAY_NAMES[arch]}"
    t0 = _step(f"6. train {name} (PnP poses, photometric + masked 4-beam LiDAR), {steps} steps "
               "at 96x320 on the CPU")
    # The defaults are configs/lidartouch_monodepth2l.yaml (the paper's LiDARTouch setting), plus the
    # paper's dilated LiDAR supervision: in a few hundred steps the network is otherwise metric only on
    # the LiDAR rows (bench/metric_scale.py). The other networks take the same objective, as in the paper.
    settings = [f"optim.max_steps={steps}", "optim.lr=5e-4", "run.checkpoint_every=50", "run.log_every=10",
                "data.cache_images=true", "loss.lidar_dilation=10", f"model.arch={arch}"]
    cfg = with_resolution(load_config(None, settings), 96, 320)
    dataset = build_dataset(cfg, [drive], poses)
    # The batch size does not shape the samples, so one dataset serves; a tiny drive gets a smaller batch.
    cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"batch_size": max(1, min(4, len(dataset)))})})
    training = Training.create(cfg, dataset, out / "run")
    with progress_bar(training.total_steps, "train", quiet) as advance:
        advance(training.step)
        training.progress = lambda step, total: advance(1)
        result = training.run()
    print(f"{result.steps} steps, last loss {result.loss:.3f}, {result.samples_per_second:.1f} samples/s "
          f"({time.perf_counter() - t0:.0f} s); checkpoint {result.last}")

    t0 = _step("7. evaluate against the exact ground truth (no rescaling), depth PNG and CDR plot")
    predictor = DepthPredictor.load(result.last)
    frames = drive.paired_frames
    with progress_bar(len(frames), "evaluate", quiet) as advance:
        ev = evaluate_drive(predictor, drive, frames, progress=advance)
    print_depth_evaluation(ev)
    frame = frames[len(frames) // 2]
    depth = predict_frame(predictor, drive, frame)
    write_depth_png(out / f"depth_{frame:010d}.png", depth)
    lidar = predictor.drive_lidar(drive, frame)
    write_png(out / f"depth_{frame:010d}.preview.png",
              depth_preview(drive.image(frame), depth, None if lidar is None else lidar.depth,
                            predictor.spec.max_depth))
    write_cdr_csv(out / "cdr.csv", {name: ev.cdr})
    plot_cdr(out / "cdr.png", {name: ev.cdr})
    print(f"wrote {out / f'depth_{frame:010d}.png'} (+ .preview.png), {out / 'cdr.csv'}, {out / 'cdr.png'} "
          f"({time.perf_counter() - t0:.0f} s)")
    return result.last if np.isfinite(ev.metric.abs_rel) else None
