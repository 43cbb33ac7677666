"""The Python client of a lidartouch service: httpx, with the overload policy of :mod:`api.client.retry`.

A 503 with ``Retry-After`` (a full queue, a deadline passed) is retried after that many seconds with
jitter, a bounded number of times; then :class:`ServiceBusy` says so in one line. Any other answer is
returned as it is.
"""

from __future__ import annotations

import io
import random
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from api.client.retry import RetryPolicy, gave_up
from api.frames.runner import Inferred, RunSummary, run_frames
from api.frames.source import DriveFrames, Frame, FrameSource
from api.service.traffic.admission import TIMEOUT_HEADER
from geoservice.kitti.calibration import ODOMETRY_CALIB, RAW_CAM_TO_CAM, RAW_VELO_TO_CAM
from geoservice.kitti.drive import Drive

Upload = tuple[str, bytes, str]  # (file name, content, media type), as httpx takes a file field


def calibration_uploads(drive: Drive) -> dict[str, Upload]:
    """A drive's calibration as file fields: ``calib`` + ``calib_velo`` (the KITTI raw pair of the date
    folder) or ``calib`` alone (an odometry ``calib.txt``)."""
    if drive.layout == "raw":
        return {field: (name, (drive.path.parent / name).read_bytes(), "text/plain")
                for field, name in (("calib", RAW_CAM_TO_CAM), ("calib_velo", RAW_VELO_TO_CAM))}
    return {"calib": (ODOMETRY_CALIB, (drive.path / ODOMETRY_CALIB).read_bytes(), "text/plain")}


def npy_upload(name: str, image: np.ndarray) -> Upload:
    """(H, W, 3) uint8 RGB pixels as an ``image`` field the service takes without decoding."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(image), allow_pickle=False)
    return (f"{name}.npy", buf.getvalue(), "application/octet-stream")


class ServiceBusy(RuntimeError):
    """The service stayed overloaded for every retry of the policy: ``retries`` made, the server's
    last ``detail``."""

    def __init__(self, message: str, retries: int, detail: str) -> None:
        super().__init__(message)
        self.retries = retries
        self.detail = detail


class ServiceClient:
    """Requests to ``base_url`` (``http://host:port``); ``api_key`` sent as ``X-API-Key``;
    ``deadline_s`` sent as ``X-Request-Timeout`` (how long a request may queue on the server)."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 120.0,
                 policy: RetryPolicy | None = None, deadline_s: float | None = None, seed: int | None = None) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        if deadline_s is not None:
            headers[TIMEOUT_HEADER] = f"{deadline_s:g}"
        self.http = httpx.Client(base_url=base_url, timeout=timeout_s, headers=headers)
        self.policy = policy or RetryPolicy()
        self.rng = random.Random(seed)
        self.retried = 0

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """The answer to ``method path`` (httpx keyword arguments), 503s retried per the policy;
        :class:`ServiceBusy` after the last retry."""
        for attempt in range(self.policy.retries + 1):
            r = self.http.request(method, path, **kwargs)
            if r.status_code != 503 or "Retry-After" not in r.headers:
                return r
            if attempt == self.policy.retries:
                break
            self.retried += 1
            time.sleep(self.policy.wait_s(r.headers.get("Retry-After"), self.rng))
        detail = answer_detail(r)
        raise ServiceBusy(gave_up(f"{method} {path}", self.policy.retries, detail), self.policy.retries, detail)

    def depth(self, files: dict, **params: Any) -> np.ndarray:
        """(H, W) float32 depth in metres of a frame (``files``: the multipart fields of ``/v1/depth``:
        image, and scan + calib or sparse_depth); other answers raise httpx.HTTPStatusError."""
        r = self.request("POST", "/v1/depth", files=files, params={**params, "format": "npy"})
        r.raise_for_status()
        return np.load(io.BytesIO(r.content), allow_pickle=False)

    def depth_frames(self, source: FrameSource, out_dir: str | Path, calibration: dict[str, Upload] | None = None,
                     beams: int = 4, skip_existing: bool = False, progress: bool = True) -> RunSummary:
        """The depth of every frame of ``source`` (:mod:`api.frames.source`: a drive, a folder of
        images, a video) from the service, written to ``out_dir`` as ``lidartouch predict`` writes them
        (:func:`api.frames.runner.run_frames`: one request at a time, the next frame read
        meanwhile, a progress bar, the frames/s). ``calibration``: the calib file fields sent with each
        scan (a drive's own by default); ``beams``: the LiDAR beams the server keeps."""
        if calibration is None and isinstance(source, DriveFrames):
            calibration = calibration_uploads(source.drive)

        def prepare(frame: Frame) -> dict[str, Upload]:
            files = {"image": npy_upload(frame.name, frame.image)}
            if frame.scan is not None and calibration is not None:
                files["scan"] = (frame.scan.name, frame.scan.read_bytes(), "application/octet-stream")
                files.update(calibration)
            return files

        def infer(batch: list[dict[str, Upload]]) -> list[Inferred]:
            return [Inferred(self.depth(files, beams=beams)) for files in batch]

        return run_frames(source, prepare, infer, out_dir, skip_existing=skip_existing, progress=progress,
                          info={"service": str(self.http.base_url)})


def answer_detail(r: httpx.Response) -> str:
    """The ``detail`` of an error answer's JSON body, else its reason phrase."""
    try:
        return str(r.json().get("detail", r.reason_phrase))
    except ValueError:
        return r.reason_phrase

