"""The mutation check of docs/testing.md: each deliberate break of MUTATIONS, made alone in a scratch
git worktree of HEAD, must turn the suite of ``make test`` red. Prints, per break, the first test that
failed and the seconds it took (the fast unit files first, then, if they all pass, the whole suite).

    .venv/bin/python tests/mutations/run.py [INDEX ...]

A break whose text no longer matches its file is reported, not skipped: rewrite it with the code."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

FAST = ["tests/" + f for f in ("test_lidar.py", "test_projection.py", "test_pose_units.py", "test_learn_losses.py",
                               "test_learn_objective.py", "test_learn_warping.py", "test_learn_dataset.py",
                               "test_learn_metrics.py", "test_api_units.py", "test_synth.py", "test_calibration.py",
                               "test_drive.py", "test_oxts_depth.py", "test_api_depth.py")]

MUTATIONS = [
    ("the sign of the LiDAR loss flipped", "learn/losses/lidar.py",
     "    loss = lidar_weight * lidar + photo\n", "    loss = -lidar_weight * lidar + photo\n"),
    ("the pose inverted (target->source used as source->target)", "learn/training/objective.py",
     "        warped, _ = warp(batch.sources[:, j], depth, poses.T[:, j], batch.K)\n",
     "        warped, _ = warp(batch.sources[:, j], depth, torch.linalg.inv(poses.T[:, j]), batch.K)\n"),
    ("K not scaled when the image is resized", "learn/data/sample_steps.py",
     "                          scale_intrinsics(drive.calibration.K, (w0, h0), size), T,",
     "                          drive.calibration.K.copy(), T,"),
    ("disparity mapped to depth with min and max swapped", "learn/networks/base.py",
     "    min_disp = 1.0 / max_depth\n    max_disp = 1.0 / min_depth\n    return 1.0 / (min_disp",
     "    min_disp = 1.0 / min_depth\n    max_disp = 1.0 / max_depth\n    return 1.0 / (min_disp"),
    ("the warping grid shifted by one pixel", "learn/warping.py",
     "    x = (2.0 * pixels[:, 0] + 1.0) / image_width - 1.0\n",
     "    x = (2.0 * (pixels[:, 0] + 1.0) + 1.0) / image_width - 1.0\n"),
    ("SSIM's alpha set to 0", "learn/config.py",
     "    ssim_alpha: float = Field(0.85, ge=0, le=1)\n", "    ssim_alpha: float = Field(0.0, ge=0, le=1)\n"),
    ("the ring order reversed in sparsification", "geoservice/kitti/scan.py",
     "    return ring_ids_from_starts(ring_starts(points), len(points))\n",
     "    ids = ring_ids_from_starts(ring_starts(points), len(points))\n"
     "    return (ids.max() - ids).astype(ids.dtype)\n"),
    ("the z-buffer keeping the farthest point", "geoservice/geometry/projection.py",
     "    order = np.lexsort((z[idx], lin))\n", "    order = np.lexsort((-z[idx], lin))\n"),
    ("PnP fed pixel coordinates without the principal point", "geoservice/poses/pnp.py",
     "    img32 = np.ascontiguousarray(img, dtype=np.float64)\n",
     "    img32 = np.ascontiguousarray(img - K[:2, 2], dtype=np.float64)\n"),
    ("the service returning depth in centimetres", "api/service/routers/depth.py",
     "    depth, model_s, waited_s = model.predict(rgb, lidar.sparse, lidar.K)\n",
     "    depth, model_s, waited_s = model.predict(rgb, lidar.sparse, lidar.K)\n    depth = depth * 100\n"),
]



def run_break(worktree: Path, path: str, old: str, new: str) -> dict:
    subprocess.run(["git", "checkout", "--", "."], cwd=worktree, check=True)
    f = worktree / path
    text = f.read_text()
    if text.count(old) != 1:
        return {"error": f"{path}: the text to break is found {text.count(old)} times, not once"}
    f.write_text(text.replace(old, new))
    env = {**os.environ, "CI": "true", "PYTHONPATH": str(worktree)}
    env.setdefault("LIDARTOUCH_TEST_DATA", str(REPO.parent / "shared" / "data"))
    t0 = time.time()
    stage = "unit files"
    pytest = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider"]
    r = subprocess.run([*pytest, *FAST], cwd=worktree, env=env, capture_output=True, text=True)
    if r.returncode == 0:
        stage = "whole suite"
        r = subprocess.run(pytest, cwd=worktree, env=env, capture_output=True, text=True)
    failed = [x for x in r.stdout.splitlines() if x.startswith(("FAILED", "ERROR"))]
    return {"red": r.returncode != 0, "stage": stage, "first_failure": failed[:1], "seconds": round(time.time() - t0)}


def main(argv: list[str]) -> int:
    chosen = {int(a) for a in argv}
    with tempfile.TemporaryDirectory() as tmp:
        worktree = Path(tmp) / "mutant"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(worktree), "HEAD"], cwd=REPO, check=True)
        try:
            green = 0
            for i, (name, path, old, new) in enumerate(MUTATIONS):
                if chosen and i not in chosen:
                    continue
                result = {"break": name, **run_break(worktree, path, old, new)}
                green += not result.get("red", False)
                print(json.dumps(result), flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO, check=True)
    return 1 if green else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
