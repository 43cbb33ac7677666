"""The pose cache: one SQLite file holding the relative poses of many drives, with provenance.

Tables: ``meta`` (format version and the build parameters, so a cache built with other settings is
never silently mixed), ``drives`` (path, state), ``poses`` (one row per drive, target, source and
method: pnp, filtered or smoothed) and ``trajectories`` (the smoothed T_world_cam per frame).
Every write is one SQLite transaction, so a killed writer leaves the cache as it was before that
transaction; WAL mode lets readers (the trainer, the HTTP service) read while a build writes.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoservice import jsonio
from geoservice.errors import DataError
from geoservice.types import POSE_METHODS, PoseMethod, PoseStatus, RelativePose

FORMAT_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS drives (
    drive TEXT PRIMARY KEY, path TEXT NOT NULL, layout TEXT NOT NULL, state TEXT NOT NULL,
    frames INTEGER NOT NULL DEFAULT 0, updated REAL NOT NULL);
CREATE TABLE IF NOT EXISTS poses (
    drive TEXT NOT NULL, target INTEGER NOT NULL, source INTEGER NOT NULL, method TEXT NOT NULL,
    requested INTEGER NOT NULL, status TEXT NOT NULL, T TEXT, inliers INTEGER NOT NULL,
    inlier_ratio REAL NOT NULL, rmse_px REAL, correspondences INTEGER NOT NULL, covariance TEXT,
    reason TEXT NOT NULL, PRIMARY KEY (drive, target, source, method));
CREATE TABLE IF NOT EXISTS trajectories (
    drive TEXT NOT NULL, frame INTEGER NOT NULL, T TEXT NOT NULL, PRIMARY KEY (drive, frame));
"""


def _enc(a: np.ndarray | None) -> str | None:
    """Strict JSON of a matrix, row-major; a non-finite entry is stored as null."""
    return None if a is None else jsonio.dumps(np.asarray(a, dtype=np.float64).ravel())


def _dec(s: str | None, shape: tuple[int, int]) -> np.ndarray | None:
    if s is None:
        return None
    values = [np.nan if v is None else v for v in json.loads(s)]
    return np.array(values, dtype=np.float64).reshape(shape)


def settings_difference(recorded: dict, wanted: dict) -> str | None:
    """Why a cache built with the ``recorded`` parameters cannot take poses built with ``wanted``: its
    first differing keys ("beams: 4 there, 8 asked"); None when they are the same."""
    wanted = jsonio.jsonable(wanted)
    diff = sorted(k for k in set(recorded) | set(wanted) if recorded.get(k) != wanted.get(k))
    return ", ".join(f"{k}: {recorded.get(k)} there, {wanted.get(k)} asked" for k in diff[:4]) or None


@dataclass(frozen=True)
class DriveRecord:
    """A drive of the cache: its name (``date/drive`` or ``sequences/NN``), folder, KITTI layout,
    build state ("building" or "complete") and number of frames in its pairs."""

    drive: str
    path: str
    layout: str
    state: str
    frames: int


class PoseCache:
    """Read and write access to a pose cache file.

    ``params`` (a JSON-able dict) are the build settings: opening an existing cache with other
    params raises DataError unless ``overwrite`` (which empties it). Opened read-only when params is
    None.
    """

    def __init__(self, path: str | Path, params: dict | None = None, overwrite: bool = False) -> None:
        self.path = Path(path)
        readonly = params is None
        if readonly and not self.path.exists():
            raise DataError(self.path, "pose cache not found")
        if not readonly:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        uri = f"file:{self.path}?mode=ro" if readonly else f"file:{self.path}"
        try:
            self.db = sqlite3.connect(uri, uri=True, timeout=30.0, check_same_thread=False)
            if not readonly:
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.executescript(_SCHEMA)
            meta = dict(self.db.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.DatabaseError as exc:
            raise DataError(self.path, f"not a pose cache ({exc})") from None
        if readonly:
            if "params" not in meta:
                raise DataError(self.path, "pose cache has no build parameters (empty or not a pose cache)")
            self.params = json.loads(meta["params"])
        else:
            self._check_params(meta, params, overwrite)
            self.params = jsonio.jsonable(params)

    def _check_params(self, meta: dict, params: dict, overwrite: bool) -> None:
        wanted = jsonio.dumps(params, sort_keys=True)
        if "params" in meta and meta["params"] != wanted and not overwrite:
            difference = settings_difference(json.loads(meta["params"]), params)
            raise DataError(self.path, f"was built with other settings ({difference}); use another cache file "
                                       "or rebuild it (poses build --rebuild)")
        with self.db:
            if "params" in meta and meta["params"] != wanted:
                for table in ("poses", "trajectories", "drives"):
                    self.db.execute(f"DELETE FROM {table}")
            self.db.execute("INSERT OR REPLACE INTO meta VALUES ('format_version', ?)", (str(FORMAT_VERSION),))
            self.db.execute("INSERT OR REPLACE INTO meta VALUES ('params', ?)", (wanted,))

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> PoseCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- drives ------------------------------------------------------------------------------------
    def register_drive(self, drive: str, path: str, layout: str, frames: int) -> None:
        with self.db:
            self.db.execute("INSERT INTO drives VALUES (?, ?, ?, 'building', ?, ?) ON CONFLICT(drive) DO UPDATE "
                            "SET path = excluded.path, frames = excluded.frames", (drive, path, layout, frames,
                                                                                    time.time()))

    def drives(self) -> list[DriveRecord]:
        rows = self.db.execute("SELECT drive, path, layout, state, frames FROM drives ORDER BY drive").fetchall()
        return [DriveRecord(*r) for r in rows]

    def drive(self, name: str) -> DriveRecord | None:
        """The drive called ``name`` in the cache, or None."""
        r = self.db.execute("SELECT drive, path, layout, state, frames FROM drives WHERE drive = ?",
                            (name,)).fetchone()
        return None if r is None else DriveRecord(*r)

    def count(self) -> int:
        """Pose rows in the cache (every method); reading it proves the file is a readable cache."""
        return int(self.db.execute("SELECT COUNT(*) FROM poses").fetchone()[0])

    # --- poses -------------------------------------------------------------------------------------
    def done_pairs(self, drive: str, method: PoseMethod = "pnp") -> set[tuple[int, int]]:
        rows = self.db.execute("SELECT target, source FROM poses WHERE drive = ? AND method = ?", (drive, method))
        return {(int(t), int(s)) for t, s in rows}

    def _rows(self, drive: str, poses: Iterable[RelativePose], requested: set[tuple[int, int]]):
        for p in poses:
            yield (drive, p.target, p.source, p.method, int((p.target, p.source) in requested), p.status,
                   _enc(p.T), p.inliers, p.inlier_ratio, None if not np.isfinite(p.rmse_px) else p.rmse_px,
                   p.correspondences, _enc(p.covariance), p.reason)

    def add_poses(self, drive: str, poses: list[RelativePose], requested: set[tuple[int, int]]) -> None:
        """Insert (or replace) poses in one transaction."""
        with self.db:
            self.db.executemany("INSERT OR REPLACE INTO poses VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                                self._rows(drive, poses, requested))

    def replace_stage(self, drive: str, filtered: list[RelativePose], smoothed: list[RelativePose],
                      trajectory: dict[int, np.ndarray] | None, requested: set[tuple[int, int]]) -> None:
        """Replace a drive's filtered and smoothed poses and its trajectory, and mark it complete,
        in one transaction."""
        with self.db:
            self.db.execute("DELETE FROM poses WHERE drive = ? AND method IN ('filtered', 'smoothed')", (drive,))
            self.db.execute("DELETE FROM trajectories WHERE drive = ?", (drive,))
            rows = list(self._rows(drive, filtered, requested)) + list(self._rows(drive, smoothed, requested))
            self.db.executemany("INSERT INTO poses VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
            if trajectory:
                self.db.executemany("INSERT INTO trajectories VALUES (?, ?, ?)",
                                    [(drive, int(f), _enc(T)) for f, T in sorted(trajectory.items())])
            self.db.execute("UPDATE drives SET state = 'complete', updated = ? WHERE drive = ?", (time.time(), drive))

    def poses(self, drive: str | None = None, method: PoseMethod = "smoothed", requested_only: bool = True
              ) -> list[tuple[str, RelativePose]]:
        """(drive, pose) rows of one method, ordered by drive, target, source."""
        if method not in POSE_METHODS:
            raise ValueError(f"method must be one of {POSE_METHODS}")
        q = ("SELECT drive, target, source, method, status, T, inliers, inlier_ratio, rmse_px, correspondences, "
             "covariance, reason FROM poses WHERE method = ?")
        args: list = [method]
        if drive is not None:
            q += " AND drive = ?"
            args.append(drive)
        if requested_only:
            q += " AND requested = 1"
        q += " ORDER BY drive, target, source"
        return [(r[0], self._pose(r[1:])) for r in self.db.execute(q, args)]

    @staticmethod
    def _pose(r) -> RelativePose:
        t, s, method, status, T, inl, ratio, rmse, n, cov, reason = r
        return RelativePose(int(t), int(s), _dec(T, (4, 4)), PoseStatus(status), method, int(inl), float(ratio),
                            float("nan") if rmse is None else float(rmse), int(n), _dec(cov, (6, 6)), reason)

    def expect(self, drive: str, pairs: list[tuple[int, int]]) -> None:
        """Nothing to do: a cache holds every pose it has (the pose-source interface of the trainer,
        whose server source fetches announced pairs in blocks)."""

    def get(self, drive: str, target: int, source: int, method: PoseMethod = "smoothed") -> RelativePose | None:
        r = self.db.execute("SELECT target, source, method, status, T, inliers, inlier_ratio, rmse_px, "
                            "correspondences, covariance, reason FROM poses WHERE drive = ? AND target = ? AND "
                            "source = ? AND method = ?", (drive, int(target), int(source), method)).fetchone()
        return None if r is None else self._pose(r)

    def trajectory(self, drive: str) -> dict[int, np.ndarray]:
        rows = self.db.execute("SELECT frame, T FROM trajectories WHERE drive = ? ORDER BY frame", (drive,))
        return {int(f): _dec(T, (4, 4)) for f, T in rows}

    def dump(self) -> list[tuple]:
        """Every pose and trajectory row, sorted: two caches with equal dumps hold the same poses."""
        poses = self.db.execute("SELECT * FROM poses ORDER BY drive, target, source, method").fetchall()
        traj = self.db.execute("SELECT * FROM trajectories ORDER BY drive, frame").fetchall()
        return poses + traj
