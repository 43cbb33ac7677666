"""``lidartouch predict``: depth maps as KITTI depth PNGs, of one image, or of every frame of a drive, a
folder of images or a video in one process (:mod:`api.frames.runner`)."""

from __future__ import annotations

import argparse
import gc
from pathlib import Path

import cv2
import numpy as np

from api.cli.common import CommandError, add_inference_options, announce
from api.frames.runner import Inferred, run_frames
from api.frames.source import DriveFrames, Frame, FrameSource, ImageFolder, VideoFrames
from geoservice.depth.preview import depth_preview
from geoservice.depth.sparsify import scan_sparse_depth
from geoservice.fileio import read_image, write_png
from geoservice.kitti.calibration import load_calibration
from geoservice.kitti.depth_png import write_depth_png
from geoservice.kitti.drive import open_drive
from geoservice.kitti.scan import load_scan
from geoservice.types import Calibration, SparseDepth
from learn.deploy.inference import DepthPredictor, load_one_frame

# Frames per network call in predict --drive / --images / --video, each on a lane of its own where
# the network runs on torch's CPU threads (DepthPredictor.in_lanes; docs/benchmarks.md#predict).
BATCH = 2


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Depth maps at the images' own size, written as KITTI depth PNGs (uint16, metres x 256): of "
                     "one --image (OUT is the PNG), or of every frame of a --drive, an --images folder or a "
                     "--video in one process (OUT is a folder: one <frame>.png each, written as it finishes, and "
                     "predict.json with the frame rates; a progress bar on stderr, the frames/s at the end). A "
                     "LiDAR model (Monodepth2-L, S2D, NLSPN, ACMNet, SAN) also needs each frame's scan and the "
                     "calibration: a drive has both; otherwise --scan / --scans and --calib, which is a KITTI raw "
                     "date folder, a calib_cam_to_cam.txt with calib_velo_to_cam.txt beside it, or an odometry "
                     "calib.txt. Scans are reduced to the checkpoint's beams.")
    p.add_argument("--checkpoint", required=True,
                   help="a checkpoint (.pt) written by train, or a .onnx written by export (run by ONNX Runtime)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="one image: PNG, JPEG, or .npy of (H, W, 3) uint8 RGB pixels")
    src.add_argument("--drive", help="a KITTI raw drive folder (..._sync) or an odometry sequence folder: its frames, "
                                     "with their scans and calibration")
    src.add_argument("--images", help="a folder of PNG / JPEG images, by name")
    src.add_argument("--video", help="a video file (whatever OpenCV's FFmpeg decodes); frames named 000000, ...")
    p.add_argument("--scan", help="with --image: the KITTI velodyne .bin of the same frame")
    p.add_argument("--scans", help="with --images: a folder of .bin scans named as the images; with --video: the "
                                   "i-th .bin by name for the i-th frame")
    p.add_argument("--calib", help="calibration (see above); needed with --scan / --scans, and by ACMNet")
    p.add_argument("--frames", help="with --drive: the frames to predict, FIRST:LAST (inclusive) or a comma list")
    p.add_argument("--skip-existing", action="store_true",
                   help="leave frames whose PNG is already in OUT (go on with a run that was stopped)")
    p.add_argument("--out", required=True, help="output depth PNG (--image) or folder")
    p.add_argument("--preview", action="store_true",
                   help="also write a .preview.png beside each PNG: the image, the LiDAR input and the depth stacked")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_inference_options(p)
    p.set_defaults(func=run)


def parse_frames(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        if ":" in text:
            first, last = (int(v) for v in text.split(":"))
            return list(range(first, last + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise CommandError(f"--frames {text!r}: give FIRST:LAST or a comma list of frame numbers") from None


def _calibration(args: argparse.Namespace) -> Calibration | None:
    return None if not args.calib else load_calibration(args.calib)


def source_of(args: argparse.Namespace) -> FrameSource:
    """The frames that ``--drive``, ``--images`` or ``--video`` name."""
    if args.scan or (args.frames and not args.drive) or (args.scans and args.drive):
        raise CommandError("--scan goes with --image, --frames with --drive, --scans with --images or --video")
    if args.drive:
        if args.calib:
            raise CommandError("a drive has its own calibration: leave out --calib")
        return DriveFrames(open_drive(args.drive), parse_frames(args.frames))
    if args.scans and not args.calib:
        raise CommandError("--scans needs --calib")
    if args.images:
        return ImageFolder(args.images, args.scans, _calibration(args))
    return VideoFrames(args.video, args.scans, _calibration(args))


def frame_lidar(predictor: DepthPredictor, image: np.ndarray, scan_path: str | Path | None,
                calib: Calibration | None) -> tuple[SparseDepth | None, np.ndarray | None]:
    """The sparse depth of a frame (None without a scan) and the K to give the predictor (None without a
    calibration); CommandError for what the checkpoint needs and does not have."""
    h, w = image.shape[:2]
    if calib is not None:
        calib.check_image_size((w, h), "--image")
    if scan_path is None:
        if predictor.needs_lidar:
            raise CommandError(f"this {predictor.spec.arch} checkpoint needs the LiDAR: give the frames' scans and "
                               "the calibration")
        return None, None if calib is None else calib.K
    if calib is None:
        raise CommandError("a scan needs the calibration: give --calib")
    return scan_sparse_depth(load_scan(scan_path), calib, (w, h), predictor.spec.beams)[0], calib.K


def load_one_frame_predictor(args: argparse.Namespace) -> DepthPredictor:
    """The checkpoint of ``args``; CommandError for one that cannot take a single frame's LiDAR."""
    try:
        return load_one_frame(args.checkpoint, args.device, args.precision, args.compile)
    except ValueError as exc:
        raise CommandError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    if args.image is None:
        return run_many(args)
    if args.scans or args.frames or args.skip_existing:
        raise CommandError("--scans, --frames and --skip-existing go with --drive, --images or --video")
    predictor = load_one_frame_predictor(args)
    announce(predictor)
    image = read_image(args.image)
    h, w = image.shape[:2]
    if args.scan and not args.calib:
        raise CommandError("--scan needs --calib")
    sparse, K = frame_lidar(predictor, image, args.scan, _calibration(args))
    try:
        depth = predictor.predict(image, sparse, K)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    write_depth_png(args.out, depth)
    out = Path(args.out)
    msg = f"{out}: {w}x{h}, depth {depth.min():.2f}-{depth.max():.2f} m, median {float(np.median(depth)):.2f} m"
    if args.preview:
        preview = out.with_suffix(".preview.png")
        lidar = None if sparse is None else sparse.depth
        write_png(preview, depth_preview(image, depth, lidar, predictor.spec.max_depth))
        msg += f"; preview {preview}"
    print(msg)
    return 0


def run_many(args: argparse.Namespace) -> int:
    source = source_of(args)
    predictor = load_one_frame_predictor(args)
    if predictor.needs_lidar and not source.has_scans:
        raise CommandError(f"this {predictor.spec.arch} checkpoint needs the LiDAR: give --scans (and --calib), "
                           "or a --drive with its velodyne_points")
    announce(predictor, f"{len(source)} frames; ")
    # OpenCV's own worker threads (made at its first call, at the caller's priority) decoded and resized
    # beside the network's threads at the same priority, slowing it by a tenth on 2 cores: the loader
    # and the writer decode and encode in their own (lower-priority) threads alone.
    cv2.setNumThreads(1)

    def prepare(frame: Frame) -> tuple[tuple, tuple[int, int], np.ndarray | None]:
        # In the loader thread: the scan projected, the network's inputs made (resize, prior).
        sparse, K = frame_lidar(predictor, frame.image, frame.scan if predictor.needs_lidar else None,
                                source.calibration)
        try:
            inputs = predictor.inputs(frame.image, sparse, K)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        return inputs, frame.image.shape[:2], None if sparse is None else sparse.depth

    def infer(batch: list[tuple[tuple, tuple[int, int], np.ndarray | None]]) -> list[Inferred]:
        depths = predictor.predict_batch([inputs for inputs, _, _ in batch], [size for _, size, _ in batch])
        each_s = predictor.last_network_s / len(batch)
        return [Inferred(depth, each_s, lidar) for depth, (_, _, lidar) in zip(depths, batch, strict=True)]

    with predictor.in_lanes(BATCH) as lanes:
        predictor.warm_up()
        # The imported libraries' and the model's objects out of the collector's way: its full passes over
        # them, triggered by the frames' allocations, would run on the network's cores.
        gc.freeze()
        summary = run_frames(source, prepare, infer, args.out, predictor.spec.max_depth if args.preview else None,
                             args.skip_existing, progress=not args.quiet,
                             info={"model": predictor.info, "lanes": lanes}, batch=BATCH)
    print(f"{args.out}: {summary.line()}")
    return 0
