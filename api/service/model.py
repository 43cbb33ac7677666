"""The depth network behind ``/v1/depth``: loaded once, run by one thread of its own.

``learn.deploy.inference`` (and with it torch) is imported only here and only when a checkpoint is
configured, so a server without a model starts fast and serves the geometry endpoints.

One thread loads the network and runs every prediction, whichever request thread asks. torch's
OpenMP pool belongs to the thread that calls it: a second calling thread makes a second pool, and
then the idle pool's threads and the busy one's share the CPUs (Monodepth2-L at 192x640 in bf16 on
this project's 2-core CPU: 82 ms per frame from a request thread after loading in another, 50 ms
with the loading and every prediction on one thread).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from geoservice.errors import DataError
from geoservice.types import SparseDepth


def _load_predictor(checkpoint: Path, device: str, precision: str, compile: bool):
    from learn.deploy.inference import load_one_frame

    predictor = load_one_frame(checkpoint, device, precision, compile)
    if compile:
        predictor.warm_up()
    return predictor


class DepthModel:
    """A loaded :class:`learn.deploy.inference.DepthPredictor` and the one thread that runs it (its queue
    serialises the requests)."""

    def __init__(self, predictor, checkpoint: Path, thread: ThreadPoolExecutor) -> None:
        """``thread``: the single-thread executor that loaded ``predictor`` (see :meth:`load`)."""
        self.predictor = predictor
        self.checkpoint = Path(checkpoint)
        self._thread = thread

    @classmethod
    def load(cls, checkpoint: Path, device: str = "cpu", precision: str = "auto", compile: bool = False
             ) -> DepthModel:
        """ValueError / DataError with the predictor's message for a file that is not a checkpoint (or an
        exported .onnx). With ``compile``, the first (slow) compiled forward is made here, not in a request."""
        thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="depth-model")
        try:
            predictor = thread.submit(_load_predictor, checkpoint, device, precision, compile).result()
        except BaseException:
            thread.shutdown(wait=False)
            raise
        return cls(predictor, checkpoint, thread)

    def close(self) -> None:
        """Stop the model's thread (after the prediction it runs, if any)."""
        self._thread.shutdown(wait=True)

    @property
    def needs_lidar(self) -> bool:
        return bool(self.predictor.needs_lidar)

    @property
    def needs_intrinsics(self) -> bool:
        return bool(self.predictor.spec.needs_intrinsics)

    @property
    def info(self) -> dict:
        info = {k: v for k, v in dict(self.predictor.info).items() if k != "checkpoint"}
        info["checkpoint"] = self.checkpoint.name  # the file name only: server paths stay private
        return info

    def predict(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None, K: np.ndarray | None = None
                ) -> tuple[np.ndarray, float, float]:
        """(H, W) float32 depth in metres at the image's size (``sparse``: the image's LiDAR, ``K`` its
        camera's intrinsics, see :meth:`learn.deploy.inference.DepthPredictor.predict`), the seconds the network
        took, and the seconds spent waiting for it (another request had it)."""
        asked = time.perf_counter()
        try:
            depth, t0, seconds = self._thread.submit(self._timed_predict, image, sparse, K).result()
        except ValueError as exc:  # the predictor's word on an input it cannot use
            raise DataError("image", str(exc)) from None
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != image.shape[:2]:
            raise RuntimeError(f"the predictor returned a {depth.shape} map for a {image.shape[:2]} image")
        return depth, seconds, t0 - asked

    def _timed_predict(self, image: np.ndarray, sparse: SparseDepth | np.ndarray | None, K: np.ndarray | None
                       ) -> tuple[np.ndarray, float, float]:
        t0 = time.perf_counter()
        depth = self.predictor.predict(image, sparse, K)
        return depth, t0, time.perf_counter() - t0
