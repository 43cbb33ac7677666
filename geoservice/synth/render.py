"""Render one synthetic frame: the colour image, dense depth and instance ids, and the LiDAR sweep."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.geometry.se3 import invert
from geoservice.synth import shading
from geoservice.synth.raycast import cast, make_ray_grid
from geoservice.synth.rig import (
    FRAME_PERIOD_S,
    HDL64_ELEVATIONS_DEG,
    LIDAR_AZIMUTH_STEPS,
    LIDAR_MAX_RANGE_M,
    LIDAR_MIN_RANGE_M,
    Rig,
)
from geoservice.synth.scene import Street

GT_MAX_DEPTH_M = 200.0
CAMERA_VIEW_AHEAD_M = 400.0
CAMERA_VIEW_BEHIND_M = 40.0


@dataclass(frozen=True)
class FrameData:
    image: np.ndarray        # (H, W, 3) uint8 RGB
    depth: np.ndarray        # (H, W) float64 metres (camera z), 0 = none (sky or beyond GT_MAX_DEPTH_M)
    instances: np.ndarray    # (H, W) uint16 vehicle ids, 0 = none
    scan: np.ndarray         # (N, 4) float32 velodyne x y z reflectance, beam by beam
    T_world_imu: np.ndarray  # (4, 4)


def _shade(objects: list, o: np.ndarray, d: np.ndarray, t: np.ndarray, ids: np.ndarray, fp: np.ndarray,
           seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) colours in [0, 1] and (M,) instance ids of rays with their nearest hit (t, ids)."""
    colour = np.zeros((len(d), 3))
    inst = np.zeros(len(d), dtype=np.int32)
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    sky = ids < 0
    colour[sky] = shading.sky(unit[sky])
    g = ids == 0
    if np.any(g):
        p = o[None, :] + t[g, None] * d[g]
        # geometric mean of the footprint across and along the view: keeps detail on the road
        colour[g] = shading.ground(p, fp[g] / np.sqrt(np.maximum(np.abs(unit[g, 2]), 0.0025)), seed) * shading.lambert(
            np.array([[0.0, 0.0, 1.0]]))[0]
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    bounds = np.searchsorted(sorted_ids, np.arange(1, len(objects) + 2))
    for k, ob in enumerate(objects):
        rays = order[bounds[k]:bounds[k + 1]]
        if len(rays) == 0:
            continue
        pl, face, nw = ob.surface(o, d[rays], t[rays])
        cos_inc = np.maximum(np.abs(np.einsum("ij,ij->i", nw, unit[rays])), 0.15)
        f = fp[rays] / cos_inc
        if ob.material == "facade":
            c = shading.facade(pl, face, f, ob.seed, ob.params)
        elif ob.material == "car":
            c = shading.car(pl, face, f, ob.seed, ob.params)
        else:
            c = shading.pole(pl, f, ob.seed)
        colour[rays] = c * shading.lambert(nw)[:, None]
        inst[rays] = ob.instance
    return np.clip(colour, 0.0, 1.0), inst


def camera_rays(rig: Rig, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and (H*W, 3) world directions through pixel centres, scaled so that t = camera z."""
    w, h = rig.image_size
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    Kinv = np.linalg.inv(rig.K)
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(w * h)], axis=1)
    d_cam = pix @ Kinv.T
    return T_world_cam[:3, 3].copy(), d_cam @ T_world_cam[:3, :3].T


def lidar_directions() -> np.ndarray:
    """(64 * steps, 3) unit directions in the velodyne frame, beam by beam, azimuth increasing from 0."""
    el = np.radians(HDL64_ELEVATIONS_DEG)[:, None]
    az = np.radians((np.arange(LIDAR_AZIMUTH_STEPS) + 0.5) * 360.0 / LIDAR_AZIMUTH_STEPS)[None, :]
    # a small per-beam azimuth offset, as the lasers of a real head are not aligned
    az = az + np.radians(0.05) * np.sin(np.arange(len(el)))[:, None]
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], axis=-1)
    return d.reshape(-1, 3)


def render_frame(street: Street, rig: Rig, frame: int, lidar_dirs: np.ndarray | None = None) -> FrameData:
    t_s = frame * FRAME_PERIOD_S
    T_world_imu = street.traj.imu_pose(t_s)
    T_world_cam = T_world_imu @ invert(rig.T_cam2_imu)
    T_world_velo = T_world_imu @ invert(rig.T_velo_imu)
    x = float(T_world_imu[0, 3])
    w, h = rig.image_size

    # camera
    objects = street.objects_near(x, CAMERA_VIEW_BEHIND_M, CAMERA_VIEW_AHEAD_M, t_s)
    o, d = camera_rays(rig, T_world_cam)
    grid = make_ray_grid(o, d, (h, w), (16, 16))
    t, ids = cast(grid, objects)
    # metres per pixel along the ray: t is camera z, |d| >= 1
    fp = t * np.linalg.norm(d, axis=1) / rig.K[0, 0]
    fp = np.where(np.isfinite(fp), fp, 1e3)
    colour, inst = _shade(objects, o, d, t, ids, fp, street.seed)
    image = np.round(colour.reshape(h, w, 3) * 255.0).astype(np.uint8)
    depth = np.where((ids >= 0) & (t <= GT_MAX_DEPTH_M), t, 0.0).reshape(h, w)
    instances = inst.reshape(h, w).astype(np.uint16)

    # LiDAR
    if lidar_dirs is None:
        lidar_dirs = lidar_directions()
    objects_l = street.objects_near(x, LIDAR_MAX_RANGE_M + 20, LIDAR_MAX_RANGE_M + 20, t_s)
    ol = T_world_velo[:3, 3].copy()
    dl = lidar_dirs @ T_world_velo[:3, :3].T
    grid_l = make_ray_grid(ol, dl, (len(HDL64_ELEVATIONS_DEG), LIDAR_AZIMUTH_STEPS), (4, 50))
    tl, idl = cast(grid_l, objects_l)
    keep = (idl >= 0) & (tl >= LIDAR_MIN_RANGE_M) & (tl <= LIDAR_MAX_RANGE_M)
    fp_l = np.where(np.isfinite(tl), tl * np.radians(0.18), 1e3)
    col_l, _ = _shade(objects_l, ol, dl[keep], tl[keep], idl[keep], fp_l[keep], street.seed)
    pts = np.empty((int(keep.sum()), 4), dtype=np.float32)
    pts[:, :3] = lidar_dirs[keep] * tl[keep, None]
    pts[:, 3] = np.clip(col_l.mean(axis=1) * 0.8, 0, 1)
    return FrameData(image=image, depth=depth, instances=instances, scan=pts, T_world_imu=T_world_imu)
