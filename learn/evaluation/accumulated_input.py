"""The causal variant of a LiDAR network (``data.input_accumulate: P``): its input holds frame t's beams
with the filtered beams of the P frames before it, moved into frame t with the drive's poses, as a
stream has them (the input of ``lidartouch complete --accumulate P``). It needs the drive and the
frame, not one image, so :func:`learn.evaluation.evaluate.evaluate_each` asks it with ``predict_at``."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams, accumulated_returns
from geoservice.depth.sparsify import SparsifyParams
from geoservice.kitti.drive import Drive
from learn.checkpoint import ModelSpec
from learn.deploy.inference import DepthPredictor
from learn.evaluation.classical import DrivePoses


def input_params(spec: ModelSpec) -> AccumulateParams | None:
    """The window (P:0) and the filters (a completion's: its prior is one) of the input of a network of
    ``spec``; None for a network fed its frame's own beams."""
    return AccumulateParams.for_completion(Window(spec.input_accumulate, 0)) if spec.input_accumulate else None


class AccumulatedInputPredictor(DrivePoses):
    """``predictor`` (whose spec has ``input_accumulate``) fed each frame's window, moved with the poses
    ``poses_of(drive)`` gives (T_world_cam per frame)."""

    needs_lidar = True

    def __init__(self, predictor: DepthPredictor, poses_of: Callable[[Drive], dict[int, np.ndarray]]) -> None:
        super().__init__(poses_of)
        params = input_params(predictor.spec)
        if params is None:
            raise ValueError("this checkpoint takes one frame's LiDAR: evaluate it as it is")
        self.predictor, self.spec, self.params = predictor, predictor.spec, params

    def predict_at(self, drive: Drive, frame: int) -> np.ndarray:
        """(H, W) float32 metres of ``frame`` of ``drive``."""
        acc = accumulated_returns(drive, frame, self.poses(drive), self.params, SparsifyParams(self.spec.beams))
        return self.predictor.predict(drive.image(frame), acc.returns, drive.calibration.K)
