"""``lidartouch predict``: the depth map of one image (and its scan) as a KITTI depth PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from api.cli.common import CommandError, add_inference_options
from geoservice.calibration import load_calibration
from geoservice.depth_png import write_depth_png
from geoservice.fileio import read_image, write_png
from geoservice.lidar import load_scan
from geoservice.preview import depth_preview
from geoservice.sparsify import scan_sparse_depth
from learn.inference import DepthPredictor


def configure(p: argparse.ArgumentParser) -> None:
    p.description = ("Depth of one image at its own size, written as a KITTI depth PNG (uint16, metres x 256). A "
                     "LiDAR model (Monodepth2-L, S2D, NLSPN, ACMNet, SAN) also needs the frame's scan and "
                     "calibration: --calib is a KITTI raw date folder, a calib_cam_to_cam.txt with "
                     "calib_velo_to_cam.txt beside it, or an odometry "
                     "calib.txt; the scan is reduced to the checkpoint's beams.")
    p.add_argument("--checkpoint", required=True,
                   help="a checkpoint (.pt) written by train, or a .onnx written by export (run by ONNX Runtime)")
    p.add_argument("--image", required=True, help="PNG, JPEG, or .npy of (H, W, 3) uint8 RGB pixels")
    p.add_argument("--scan", help="KITTI velodyne .bin of the same frame")
    p.add_argument("--calib", help="calibration (see above); needed with --scan")
    p.add_argument("--out", required=True, help="output depth PNG")
    p.add_argument("--preview", action="store_true",
                   help="also write OUT with .preview.png: the image, the LiDAR input and the depth stacked")
    add_inference_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    predictor = DepthPredictor.load(args.checkpoint, args.device, args.precision, args.compile)
    image = read_image(args.image)
    h, w = image.shape[:2]
    sparse = K = None
    if args.scan:
        if not args.calib:
            raise CommandError("--scan needs --calib")
        calib = load_calibration(args.calib)
        if calib.image_size is not None and tuple(calib.image_size) != (w, h):
            raise CommandError(f"the image is {w}x{h} but the calibration is for {calib.image_size[0]}x"
                               f"{calib.image_size[1]}")
        scan = load_scan(args.scan)
        sparse = scan_sparse_depth(scan, calib, (w, h), predictor.spec.beams)[0]
        K = calib.K
    elif predictor.needs_lidar:
        raise CommandError(f"this {predictor.spec.arch} checkpoint needs the LiDAR: give --scan and --calib")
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
