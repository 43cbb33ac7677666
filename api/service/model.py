"""The depth network behind ``/v1/depth``: loaded once, called by one thread at a time.

``learn.inference`` (and with it torch) is imported only here and only when a checkpoint is
configured, so a server without a model starts fast and serves the geometry endpoints.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.types import SparseDepth


class DepthModel:
    """A loaded :class:`learn.inference.DepthPredictor` behind a lock (the predictor is not thread-safe)."""

    def __init__(self, predictor, checkpoint: Path) -> None:
        self.predictor = predictor
        self.checkpoint = Path(checkpoint)
        self._lock = threading.Lock()

    @classmethod
    def load(cls, checkpoint: Path, device: str = "cpu", precision: str = "auto", compile: bool = False
             ) -> DepthModel:
        """ValueError / DataError with the predictor's message for a file that is not a checkpoint.
        With ``compile``, the first (slow) compiled forward is made here, not in a request."""
        from learn.inference import DepthPredictor

        predictor = DepthPredictor.load(checkpoint, device=device, precision=precision, compile=compile)
        if compile:
            predictor.warm_up()
        return cls(predictor, checkpoint)

    @property
    def needs_lidar(self) -> bool:
        return bool(self.predictor.needs_lidar)

    @property
    def info(self) -> dict:
        info = {k: v for k, v in dict(self.predictor.info).items() if k != "checkpoint"}
        info["checkpoint"] = self.checkpoint.name  # the file name only: server paths stay private
        return info

    def predict(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None) -> tuple[np.ndarray, float, float]:
        """(H, W) float32 depth in metres at the image's size (``sparse``: the image's LiDAR, see
        :meth:`learn.inference.DepthPredictor.predict`), the seconds the network took, and the
        seconds spent waiting for it (another request had it)."""
        asked = time.perf_counter()
        with self._lock:
            t0 = time.perf_counter()
            try:
                depth = self.predictor.predict(image, sparse)
            except ValueError as exc:  # the predictor's word on an input it cannot use
                raise DataError("image", str(exc)) from None
            seconds = time.perf_counter() - t0
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != image.shape[:2]:
            raise RuntimeError(f"the predictor returned a {depth.shape} map for a {image.shape[:2]} image")
        return depth, seconds, t0 - asked
