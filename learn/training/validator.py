"""A run's validation at every checkpoint: Eigen metrics of the network on the validation frames (no
rescaling), logged as val/..., which score the checkpoint; and the stacked previews of two of them."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from geoservice.depth.completion import METHODS, complete
from geoservice.depth.preview import depth_preview
from geoservice.fileio import write_png
from geoservice.kitti.drive import Drive
from learn.checkpoint import ModelSpec
from learn.deploy.inference import DepthPredictor
from learn.evaluation.accumulated_input import AccumulatedInputPredictor
from learn.evaluation.evaluate import evaluate_frames
from learn.evaluation.metrics import METRIC_NAMES
from learn.training.runlog import RunLogger


class Validator:
    """``frames``: the (drive, frame) validated; ``out``: the run folder (previews in out/previews);
    ``writes``: whether this process writes the previews (the main one); ``poses_of``: T_world_cam per
    frame of a drive, for a network whose input holds past frames' beams (``spec.input_accumulate``)."""

    def __init__(self, frames: Sequence[tuple[Drive, int]], spec: ModelSpec, out: Path, writes: bool,
                 poses_of: Callable[[Drive], dict[int, np.ndarray]] | None = None) -> None:
        self.frames, self.spec, self.out, self.writes = list(frames), spec, Path(out), writes
        if spec.input_accumulate and poses_of is None:
            raise ValueError("a network fed past frames' beams is validated with the drives' poses: give poses_of")
        self.poses_of = poses_of

    def _fed(self, predictor: DepthPredictor) -> DepthPredictor | AccumulatedInputPredictor:
        """``predictor`` as the validation frames are given to it."""
        if not self.spec.input_accumulate:
            return predictor
        return AccumulatedInputPredictor(predictor, self.poses_of)

    def score(self, predictor: DepthPredictor, step: int, logger: RunLogger) -> float:
        """The validation AbsRel of ``predictor`` (inf without frames that have ground truth), its
        metrics logged at ``step``; the previews written."""
        ev = evaluate_frames(self._fed(predictor), self.frames)
        self.previews(predictor, step, logger)
        m = ev.metric
        logger.scalars(step, {**{f"val/{k}": getattr(m, k) for k in METRIC_NAMES},
                              "val/scale": m.scale_ratio_median, "val/frames": float(m.count)})
        return m.abs_rel if m.count else math.inf

    def previews(self, predictor: DepthPredictor, step: int, logger: RunLogger) -> None:
        """The stacked preview (image, LiDAR input, classical completion, prediction, their difference)
        of the first and the middle validation frame: in TensorBoard (val/preview/...) and as
        RUN/previews/<drive>_<frame>.png, replaced at every checkpoint."""
        if not self.writes:
            return
        # The classical completion beside the prediction: the network's prior where that is one of them
        # (the standing prior is not: a single frame cannot choose it, docs/geometry.md#standing).
        method = self.spec.prior if self.spec.needs_prior and self.spec.prior in METHODS else "ground"
        picks = sorted({0, len(self.frames) // 2})
        fed = self._fed(predictor)
        for drive, frame in (self.frames[i] for i in picks):
            image = drive.image(frame)
            sparse = predictor.drive_lidar(drive, frame, always=True)
            if isinstance(fed, AccumulatedInputPredictor):
                depth = fed.predict_at(drive, frame)
            else:
                depth = predictor.predict(image, sparse if self.spec.needs_lidar else None, drive.calibration.K)
            rgb = depth_preview(image, depth, sparse.depth, self.spec.max_depth, complete(sparse, method))
            name = f"{drive.name.replace('/', '_')}_{frame:06d}"
            logger.image(step, f"val/preview/{name}", rgb)
            write_png(self.out / "previews" / f"{name}.png", rgb)
