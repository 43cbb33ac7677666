"""Trajectories from relative poses, KITTI / TUM export, and evaluation against reference poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.drive import format_poses
from geoservice.se3 import R_to_quat, invert, rotation_error_deg
from geoservice.types import RelativePose


def chain_trajectory(poses: list[RelativePose], frames: list[int]) -> tuple[dict[int, np.ndarray], list[int]]:
    """T_world_cam per frame (world = first frame) by chaining consecutive pairs, either direction.

    Where neither (f, f') nor (f', f) has a usable pose, the previous step is repeated (constant
    velocity); returns the trajectory and the frames reached that way.
    """
    meas = {(p.target, p.source): p.T for p in poses if p.usable}
    frames = sorted(frames)
    out: dict[int, np.ndarray] = {}
    guessed = []
    last = np.eye(4)
    for i, f in enumerate(frames):
        if i == 0:
            out[f] = np.eye(4)
            continue
        a = frames[i - 1]
        if (a, f) in meas:
            step = invert(meas[(a, f)])
        elif (f, a) in meas:
            step = meas[(f, a)]
        else:
            step = last
            guessed.append(f)
        out[f] = out[a] @ step
        last = step
    return out, guessed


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


@dataclass(frozen=True)
class PairError:
    drive: str
    target: int
    source: int
    translation_m: float
    rotation_deg: float
    magnitude_ratio: float


def pair_errors(poses: list[tuple[str, RelativePose]], reference: dict[str, dict[int, np.ndarray]]
                ) -> tuple[list[PairError], int]:
    """Errors of the usable poses against reference T_world_cam; and how many had no usable pose."""
    out, missing = [], 0
    for drive, p in poses:
        ref = reference.get(drive, {})
        if p.target not in ref or p.source not in ref:
            continue
        if not p.usable:
            missing += 1
            continue
        T_ref = invert(ref[p.source]) @ ref[p.target]
        n_ref = float(np.linalg.norm(T_ref[:3, 3]))
        out.append(PairError(drive, p.target, p.source, float(np.linalg.norm(p.T[:3, 3] - T_ref[:3, 3])),
                             rotation_error_deg(p.T, T_ref),
                             float(np.linalg.norm(p.T[:3, 3]) / n_ref) if n_ref > 0 else float("nan")))
    return out, missing


def summarize(errors: list[PairError], missing: int, threshold_m: float = 0.5) -> dict:
    """Median / p90 / max of translation and rotation errors, count above ``threshold_m``."""
    if not errors:
        return {"pairs": missing, "usable": 0, "missing": missing}
    t = np.array([e.translation_m for e in errors])
    r = np.array([e.rotation_deg for e in errors])
    m = np.array([e.magnitude_ratio for e in errors])
    return {
        "pairs": len(errors) + missing, "usable": len(errors), "missing": missing,
        "t_median_m": float(np.median(t)), "t_p90_m": float(np.percentile(t, 90)), "t_max_m": float(t.max()),
        f"t_above_{threshold_m:g}m": int((t > threshold_m).sum()),
        "r_median_deg": float(np.median(r)), "r_p90_deg": float(np.percentile(r, 90)), "r_max_deg": float(r.max()),
        "ratio_median": float(np.nanmedian(m)),
    }
