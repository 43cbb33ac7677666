"""Trajectories from relative poses (chaining consecutive poses) and their KITTI / TUM export."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.geometry.se3 import R_to_quat, invert
from geoservice.kitti.formats import format_poses
from geoservice.types import RelativePose


def _forward_motion(meas: dict[tuple[int, int], np.ndarray], a: int, b: int) -> np.ndarray | None:
    """T_a_b (frame b expressed in frame a) from a measured pair between a and b, either direction."""
    if (a, b) in meas:
        return invert(meas[(a, b)])  # the pose (a, b) maps a into b
    if (b, a) in meas:
        return meas[(b, a)]          # the pose (b, a) maps b into a
    return None


@dataclass(frozen=True)
class Chain:
    """poses: T_world_cam per frame (world = first frame); steps: the measured T_prev_f of consecutive
    frames; gaps: consecutive (prev, f) with no usable pose, bridged by repeating the previous step."""

    poses: dict[int, np.ndarray]
    steps: dict[tuple[int, int], np.ndarray]
    gaps: list[tuple[int, int]]


def chain_poses(meas: dict[tuple[int, int], np.ndarray], frames: list[int]) -> Chain:
    """Chain the (target, source) -> T measurements of consecutive frames, either direction; where
    neither direction is measured the previous step is repeated (constant velocity)."""
    frames = sorted(frames)
    poses: dict[int, np.ndarray] = {}
    steps: dict[tuple[int, int], np.ndarray] = {}
    gaps: list[tuple[int, int]] = []
    last = np.eye(4)
    for i, f in enumerate(frames):
        if i == 0:
            poses[f] = np.eye(4)
            continue
        a = frames[i - 1]
        step = _forward_motion(meas, a, f)
        if step is None:
            gaps.append((a, f))
            step = last
        else:
            steps[(a, f)] = step
        poses[f] = poses[a] @ step
        last = step
    return Chain(poses, steps, gaps)


def chain_trajectory(poses: list[RelativePose], frames: list[int]) -> tuple[dict[int, np.ndarray], list[int]]:
    """T_world_cam per frame (world = first frame) by chaining the usable poses of consecutive frames;
    returns the trajectory and the frames reached by repeating the previous step (no usable pose)."""
    chain = chain_poses({(p.target, p.source): p.T for p in poses if p.usable}, frames)
    return chain.poses, [f for _, f in chain.gaps]


def format_kitti_trajectory(traj: dict[int, np.ndarray]) -> str:
    """KITTI poses text: one line per frame, in frame order (12 numbers, row-major 3x4)."""
    return format_poses(np.stack([traj[f] for f in sorted(traj)]))


def format_tum_trajectory(traj: dict[int, np.ndarray], timestamps: dict[int, float] | None) -> str:
    """TUM text: ``time tx ty tz qx qy qz qw`` per frame; frame index as time without timestamps."""
    lines = []
    for f in sorted(traj):
        T = traj[f]
        t = float(f) if not timestamps or f not in timestamps else timestamps[f]
        q = R_to_quat(T[:3, :3])
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    return "\n".join(lines) + "\n"
