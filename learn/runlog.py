"""What a training run writes besides checkpoints: ``metrics.jsonl`` and TensorBoard scalars/images."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch


def colourise_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB rendering of an (H, W) depth map (metres): near = warm, far = dark;
    0 (no depth) stays black. Inverse depth is coloured so that near structure gets the contrast."""
    import cv2

    valid = depth > 0
    inv = np.zeros_like(depth, dtype=np.float32)
    inv[valid] = 1.0 / depth[valid]
    hi = float(np.percentile(inv[valid], 95)) if valid.any() else 1.0
    lo = 1.0 / max_depth if max_depth else 0.0
    norm = np.clip((inv - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    bgr[~valid] = 0
    return bgr[..., ::-1].copy()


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
            f.write(json.dumps({"step": step, **values}) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(k, v, step)

    def depth_image(self, step: int, tag: str, depth: torch.Tensor, max_depth: float) -> None:
        if not self.enabled or self._tb is None:
            return
        img = colourise_depth(depth.detach().float().cpu().numpy(), max_depth)
        self._tb.add_image(tag, img, step, dataformats="HWC")

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_metrics(out_dir: str | Path) -> list[dict]:
    """The logged lines of a run, in order."""
    path = Path(out_dir) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
