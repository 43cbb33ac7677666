"""Depth of every frame of a :class:`~api.frames.source.FrameSource` in one process, written as
each finishes.

Three stages overlap: a loader thread decodes the next frame and prepares its inputs (``prepare``:
the image, its scan projected into it) while the caller's thread computes the depth of this one
(``infer``: a network, or a request to a service), and a writer thread encodes and writes the one
before (KITTI depth PNG, and a preview if asked). A frame's PNG is written atomically, so a killed run
leaves whole files only, and ``skip_existing`` goes on from where it stopped. A bad frame (a corrupt
image, a truncated scan) stops the run with its error after the frames before it are written.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from api.frames.source import Frame, FrameSource
from geoservice import jsonio
from geoservice.depth.preview import depth_preview
from geoservice.fileio import atomic_write_bytes, write_png
from geoservice.kitti.depth_png import write_depth_png

# Frames decoded ahead of the one being computed: enough to hide a slow decode, little memory.
PREFETCH = 2
SUMMARY_FILE = "predict.json"


@dataclass(frozen=True)
class Inferred:
    """What ``infer`` gives for a frame: (H, W) float32 metres; the seconds of the network alone (None
    where it is not known, e.g. behind a service); the LiDAR input as an (H, W) map for the preview."""

    depth: np.ndarray
    network_s: float | None = None
    lidar: np.ndarray | None = None


@dataclass(frozen=True)
class RunSummary:
    """frames: written this run; skipped: already there (``skip_existing``); seconds: the whole run, from
    the first decode to the last file written; network_s: the network alone, summed (None if unknown)."""

    frames: int
    skipped: int
    seconds: float
    network_s: float | None

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def network_frames_per_s(self) -> float | None:
        return None if not self.network_s else self.frames / self.network_s

    def line(self) -> str:
        text = f"{self.frames} frames in {self.seconds:.1f} s: {self.frames_per_s:.2f} frames/s"
        if self.network_frames_per_s is not None:
            text += (f" (the network alone: {self.network_frames_per_s:.2f} frames/s; the whole run "
                     f"{self.frames_per_s / self.network_frames_per_s:.2f}x of it)")
        if self.skipped:
            text += f"; {self.skipped} already written, skipped"
        return text


def _lower_priority() -> None:
    """Run this thread at a lower priority than the caller's: the network's threads, which wait for
    each other at every operator, then lose no time slice to a decode or a PNG; these get the gaps.
    (Linux: a thread's nice value is its own.)"""
    try:
        nice = min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10)
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        pass   # elsewhere the threads keep the process's priority


def _next_batch(ahead: deque[Future], loader: ThreadPoolExecutor, next_inputs: Callable[[], Any], batch: int
                ) -> tuple[list, BaseException | None]:
    """Up to ``batch`` prepared frames from the loader's queue (refilled as they are taken), and the
    error of a frame that failed to load (the frames before it in the batch are kept)."""
    items: list = []
    while len(items) < batch and ahead:
        try:
            item = ahead.popleft().result()
        except Exception as exc:
            return items, exc
        if item is None:
            break
        ahead.append(loader.submit(next_inputs))
        items.append(item)
    return items, None


def _write(out: Path, frame: Frame, result: Inferred, preview_max_depth: float | None) -> None:
    write_depth_png(out / f"{frame.name}.png", result.depth)
    if preview_max_depth is not None:
        write_png(out / f"{frame.name}.preview.png",
                  depth_preview(frame.image, result.depth, result.lidar, preview_max_depth))


def run_frames(source: FrameSource, prepare: Callable[[Frame], Any], infer: Callable[[list[Any]], list[Inferred]],
               out_dir: str | Path, preview_max_depth: float | None = None, skip_existing: bool = False,
               progress: bool = True, info: dict | None = None, batch: int = 1) -> RunSummary:
    """Depth of every frame of ``source`` into ``out_dir``/<name>.png (and <name>.preview.png with a
    ``preview_max_depth``, metres); ``OUT/predict.json`` gets the summary and ``info`` at the end.
    ``infer`` gets the prepared inputs of up to ``batch`` frames at once and gives one result each."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    todo = [not (skip_existing and (out / f"{n}.png").is_file()) for n in source.names]
    # One iterator of (frame, wanted) for every call of next_inputs: each goes on where the last stopped.
    frames = zip(iter(source), todo, strict=False)
    t0 = time.perf_counter()
    network: list[float | None] = []

    def next_inputs() -> tuple[Frame, Any] | None:
        for frame, wanted in frames:
            if wanted:
                return frame, prepare(frame)
        return None

    with ThreadPoolExecutor(1, "frame-loader", _lower_priority) as loader, \
            ThreadPoolExecutor(1, "frame-writer", _lower_priority) as writer, \
            tqdm(total=sum(todo), unit="frame", disable=not progress, desc=f"depth -> {out}") as bar:
        depth = PREFETCH + batch - 1   # frames decoded ahead, and results waiting to be written
        ahead: deque[Future] = deque(loader.submit(next_inputs) for _ in range(depth))
        written: deque[Future] = deque()
        failed: BaseException | None = None
        while failed is None:
            items, failed = _next_batch(ahead, loader, next_inputs, batch)
            if not items:
                break
            for (frame, _), result in zip(items, infer([inputs for _, inputs in items]), strict=True):
                network.append(result.network_s)
                written.append(writer.submit(_write, out, frame, result, preview_max_depth))
            while written and (written[0].done() or len(written) > depth):
                written.popleft().result()
            bar.update(len(items))
        for w in written:
            w.result()
        if failed is not None:   # the frames before the bad one are written: raise its error now
            raise failed
    known = None if None in network else float(sum(network))
    summary = RunSummary(len(network), len(todo) - sum(todo), time.perf_counter() - t0, known)
    record = {**asdict(summary), "frames_per_s": summary.frames_per_s,
              "network_frames_per_s": summary.network_frames_per_s, **(info or {})}
    atomic_write_bytes(out / SUMMARY_FILE, jsonio.dumps(record, indent=2).encode())
    return summary
