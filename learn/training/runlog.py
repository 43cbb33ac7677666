"""What a training run writes besides checkpoints: ``metrics.jsonl`` and TensorBoard scalars/images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from geoservice import jsonio
from geoservice.depth.preview import colourise_depth


class RunLogger:
    """Appends one JSON line per logged step (always) and mirrors it to TensorBoard (when installed).
    Only the process of rank 0 logs."""

    def __init__(self, out_dir: Path, enabled: bool = True) -> None:
        self.enabled = enabled
        self.path = Path(out_dir) / "metrics.jsonl"
        self._tb = None
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional; metrics.jsonl always has the numbers
            return
        self._tb = SummaryWriter(str(Path(out_dir) / "tensorboard"))

    def scalars(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(jsonio.dumps({"step": step, **values}) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(k, v, step)

    def depth_image(self, step: int, tag: str, depth: torch.Tensor, max_depth: float) -> None:
        if not self.enabled or self._tb is None:
            return
        img = colourise_depth(depth.detach().float().cpu().numpy(), max_depth)
        self._tb.add_image(tag, img, step, dataformats="HWC")

    def image(self, step: int, tag: str, rgb: np.ndarray) -> None:
        """An (H, W, 3) uint8 RGB image in TensorBoard under ``tag``."""
        if self.enabled and self._tb is not None:
            self._tb.add_image(tag, rgb, step, dataformats="HWC")

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_metrics(out_dir: str | Path) -> list[dict]:
    """The logged lines of a run, in order."""
    path = Path(out_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
