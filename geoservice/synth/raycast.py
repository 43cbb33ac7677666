"""Vectorised ray casting against a ground plane, yawed boxes and vertical cylinders.

Rays share one origin (a camera centre or a LiDAR origin) and come in a 2D grid, cut into tiles;
each tile is bounded by a cone, so an object is only intersected with the rays of the tiles whose
cone meets its bounding sphere. Geometry is float64 throughout: depths are exact to ~1e-9 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """A box of half extents ``half`` (3,) centred at ``center`` (3,), turned by ``yaw`` about z."""

    center: np.ndarray
    half: np.ndarray
    yaw: float
    material: str
    instance: int = 0
    seed: int = 0
    params: tuple = ()

    @property
    def bound(self) -> tuple[np.ndarray, float]:
        return self.center, float(np.linalg.norm(self.half))

    def to_local(self, p: np.ndarray) -> np.ndarray:
        """(M, 3) world points (or directions with center = 0) -> box frame."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        x, y = p[:, 0], p[:, 1]
        return np.stack([c * x + s * y, -s * x + c * y, p[:, 2]], axis=1)

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(M,) ray parameter of the first hit (inf where missed); rays o + t d, o (3,), d (M, 3)."""
        ol = self.to_local((o - self.center)[None, :])[0]
        dl = self.to_local(d)
        tnear = tfar = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in range(3):
                inv = 1.0 / dl[:, a]
                t1 = (-self.half[a] - ol[a]) * inv
                t2 = (self.half[a] - ol[a]) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                tnear = lo if tnear is None else np.maximum(tnear, lo)
                tfar = hi if tfar is None else np.minimum(tfar, hi)
        hit = (tnear <= tfar) & (tnear > 1e-9)
        return np.where(hit, tnear, np.inf)

    def surface(self, o: np.ndarray, d: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local hit points (M, 3) (box frame, z from the box bottom), face (M,) and world normals (M, 3).

        Faces: 0/1/2 = the -x/-y/-z faces, 3/4/5 = the +x/+y/+z faces of the box frame."""
        pl = self.to_local(o[None, :] + t[:, None] * d - self.center)
        rel = np.abs(pl) / self.half
        axis = np.argmax(rel, axis=1)
        sign = np.sign(pl[np.arange(len(pl)), axis])
        nl = np.zeros_like(pl)
        nl[np.arange(len(pl)), axis] = sign
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        nw = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], axis=1)
        pl[:, 2] += self.half[2]
        return pl, axis + 3 * (sign > 0), nw


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder of ``radius`` from z = 0 to ``height`` at (x, y)."""

    x: float
    y: float
    radius: float
    height: float
    material: str
    instance: int = 0
    seed: int = 0
    params: tuple = ()

    @property
    def bound(self) -> tuple[np.ndarray, float]:
        return np.array([self.x, self.y, self.height / 2]), float(np.hypot(self.radius, self.height / 2))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        ox, oy = o[0] - self.x, o[1] - self.y
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2.0 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox * ox + oy * oy - self.radius ** 2
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        z = o[2] + t * d[:, 2]
        hit = (disc >= 0) & (a > 0) & (t > 1e-9) & (z >= 0) & (z <= self.height)
        return np.where(hit, t, np.inf)

    def surface(self, o: np.ndarray, d: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = o[None, :] + t[:, None] * d
        nx, ny = (p[:, 0] - self.x) / self.radius, (p[:, 1] - self.y) / self.radius
        ang = np.arctan2(ny, nx)
        local = np.stack([ang * self.radius, np.zeros_like(ang), p[:, 2]], axis=1)
        nw = np.stack([nx, ny, np.zeros_like(nx)], axis=1)
        return local, np.zeros(len(p), dtype=np.int64), nw


def intersect_ground(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(M,) ray parameter of the hit with the plane z = 0 seen from above (inf otherwise)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    return np.where((d[:, 2] < 0) & (o[2] > 0), t, np.inf)


@dataclass(frozen=True)
class RayGrid:
    """Rays o + t d of a (rows, cols) grid; ``dirs`` (N, 3) world frame, row-major; tiles for culling."""

    origin: np.ndarray
    dirs: np.ndarray
    tile_rays: np.ndarray   # (n_tiles, tile_size) int64 ray indices, -1 = padding
    tile_axis: np.ndarray   # (n_tiles, 3) unit cone axes
    tile_half: np.ndarray   # (n_tiles,) cone half-angles, rad


def make_ray_grid(origin: np.ndarray, dirs: np.ndarray, shape: tuple[int, int], tile: tuple[int, int]) -> RayGrid:
    rows, cols = shape
    th, tw = tile
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    ntr, ntc = -(-rows // th), -(-cols // tw)
    idx = np.full((ntr * th, ntc * tw), -1, dtype=np.int64)
    idx[:rows, :cols] = np.arange(rows * cols).reshape(rows, cols)
    tiles = idx.reshape(ntr, th, ntc, tw).transpose(0, 2, 1, 3).reshape(ntr * ntc, th * tw)
    valid = tiles >= 0
    u = np.where(valid[..., None], unit[np.maximum(tiles, 0)], 0.0)
    axis = u.sum(axis=1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cosang = np.where(valid, np.einsum("tkc,tc->tk", u, axis), 1.0)
    half = np.arccos(np.clip(cosang.min(axis=1), -1.0, 1.0)) + 1e-6
    return RayGrid(np.asarray(origin, dtype=np.float64), dirs, tiles, axis, half)


def cast(grid: RayGrid, objects: list) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of every ray: (N,) parameter t (inf = none) and (N,) object id
    (-1 none, 0 ground, k >= 1 ``objects[k - 1]``)."""
    o, d = grid.origin, grid.dirs
    best_t = intersect_ground(o, d)
    best_id = np.where(np.isfinite(best_t), 0, -1).astype(np.int32)
    if not objects:
        return best_t, best_id
    centers = np.stack([ob.bound[0] for ob in objects]) - o
    radii = np.array([ob.bound[1] for ob in objects])
    dist = np.linalg.norm(centers, axis=1)
    inside = dist <= radii
    alpha = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0, 1))
    cos_t = (grid.tile_axis @ centers.T) / np.maximum(dist, 1e-9)   # (tiles, objects)
    theta = np.arccos(np.clip(cos_t, -1.0, 1.0))
    candidate = (theta <= grid.tile_half[:, None] + alpha[None, :]) | inside[None, :]
    for k, ob in enumerate(objects):
        rays = grid.tile_rays[candidate[:, k]].ravel()
        rays = rays[rays >= 0]
        if len(rays) == 0:
            continue
        t = ob.intersect(o, d[rays])
        closer = t < best_t[rays]
        if closer.any():
            r = rays[closer]
            best_t[r] = t[closer]
            best_id[r] = k + 1
    return best_t, best_id
