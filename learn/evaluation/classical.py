"""Classical completion of the N-beam input (:mod:`geoservice.depth.completion`) as a depth model: the free
baseline that :func:`learn.evaluation.evaluate.evaluate_drive` scores beside every network."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoservice.depth.completion import Method, complete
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
