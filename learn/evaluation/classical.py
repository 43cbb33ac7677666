"""Classical completion of the N-beam input (:mod:`geoservice.depth.completion`) as a depth model: the free
baseline that :func:`learn.evaluation.evaluate.evaluate_drive` scores beside every network."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoservice.depth.accumulate import Window
from geoservice.depth.accumulated_depth import AccumulateParams, accumulated_returns, complete_accumulated
from geoservice.depth.completion import Method, complete
from geoservice.depth.sparsify import SparsifyParams
from geoservice.kitti.drive import Drive
from geoservice.types import SparseDepth

LABELS = {"rings": "ring interpolation of the {beams} beams", "nearest": "nearest-neighbour fill of the {beams} beams",
          "ground": "ring interpolation of the {beams} beams, ground plane below"}


@dataclass(frozen=True)
class _Spec:
    beams: int


class ClassicalPredictor:
    """What ``evaluate_drive`` asks of a :class:`learn.deploy.inference.DepthPredictor`, with no network."""

    needs_lidar = True

    def __init__(self, method: Method, beams: int = 4) -> None:
        self.method = method
        self.spec = _Spec(beams)

    @property
    def label(self) -> str:
        return LABELS[self.method].format(beams=self.spec.beams)

    def predict(self, image: np.ndarray, sparse: SparseDepth, K: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float32 metres from the sparse depth of the frame; the image and K are not used."""
        return complete(sparse, self.method)


class DrivePoses:
    """The poses ``poses_of(drive)`` gives (T_world_cam per frame), asked once per drive."""

    def __init__(self, poses_of: Callable[[Drive], dict[int, np.ndarray]]) -> None:
        self.poses_of = poses_of
        self._poses: dict[str, dict[int, np.ndarray]] = {}

    def poses(self, drive: Drive) -> dict[int, np.ndarray]:
        if drive.name not in self._poses:
            self._poses[drive.name] = self.poses_of(drive)
        return self._poses[drive.name]


class AccumulatedClassicalPredictor(DrivePoses):
    """The ``ground`` completion of a frame's own beams with the filtered beams of its window's other
    frames (:mod:`geoservice.depth.accumulated_depth`), moved with the poses ``poses_of(drive)`` gives
    (T_world_cam per frame): it needs the drive and the frame, not one image, so
    :func:`learn.evaluation.evaluate.evaluate_each` asks it with :meth:`predict_at`."""

    needs_lidar = True

    def __init__(self, window: Window, poses_of: Callable[[Drive], dict[int, np.ndarray]], beams: int = 4) -> None:
        super().__init__(poses_of)
        self.params = AccumulateParams.for_completion(window)
        self.spec = _Spec(beams)

    @property
    def label(self) -> str:
        kind = "before" if self.params.window.causal else "around"
        return (f"ground completion of the {self.spec.beams} beams with those of {self.params.window} frames "
                f"{kind}, filtered")

    def predict_at(self, drive: Drive, frame: int) -> np.ndarray:
        """(H, W) float32 metres of ``frame`` of ``drive``."""
        acc = accumulated_returns(drive, frame, self.poses(drive), self.params, SparsifyParams(self.spec.beams))
        return complete_accumulated(acc.returns, drive.calibration.image_size, "ground", drive.calibration.K)
