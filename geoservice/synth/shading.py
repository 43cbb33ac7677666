"""Procedural textures fixed in the world (or on a vehicle), band-limited to the pixel footprint.

Every texture is a function of surface coordinates only, so a surface looks the same from every
viewpoint (the photometric assumption holds exactly, up to sampling), and octaves finer than about
two pixels are faded out so that distant surfaces do not alias into noise.
"""

from __future__ import annotations

import numpy as np

_M = np.uint64(0xFFFFFFFF)


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.int64).astype(np.uint64) * np.uint64(374761393)
         + iy.astype(np.int64).astype(np.uint64) * np.uint64(668265263)
         + np.uint64((seed * 1442695041) & 0xFFFFFFFF)) & _M
    h = ((h ^ (h >> np.uint64(13))) * np.uint64(1274126177)) & _M
    h = h ^ (h >> np.uint64(16))
    return h.astype(np.float64) / 4294967296.0


def cell_random(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """[0, 1) value constant over each integer cell (ix, iy)."""
    return _hash01(ix, iy, seed)


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 2D value noise in [-1, 1]."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    ux, uy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    v00 = _hash01(ix, iy, seed)
    v10 = _hash01(ix + 1, iy, seed)
    v01 = _hash01(ix, iy + 1, seed)
    v11 = _hash01(ix + 1, iy + 1, seed)
    a = v00 + (v10 - v00) * ux
    b = v01 + (v11 - v01) * ux
    return 2.0 * (a + (b - a) * uy) - 1.0


def fbm(x: np.ndarray, y: np.ndarray, seed: int, freq: float, octaves: int, footprint: np.ndarray,
        gain: float = 0.55) -> np.ndarray:
    """Fractal noise in about [-1, 1]; an octave of frequency f (cycles/m) gets full weight when its
    wavelength spans at least 4 footprints (metres per pixel) and none below 2."""
    total = np.zeros_like(x)
    norm, amp, f = 0.0, 1.0, freq
    for o in range(octaves):
        w = np.clip(1.0 / (2.0 * f * footprint) - 1.0, 0.0, 1.0)
        if np.any(w > 0):
            total += amp * w * value_noise(x * f, y * f, seed + 7919 * o)
        norm += amp
        amp *= gain
        f *= 2.0
    return total / norm


def box_coverage(dist_inside: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Anti-aliased inside-ness of a region whose boundary is ``dist_inside`` metres away (> 0 inside)."""
    return np.clip(dist_inside / np.maximum(footprint, 1e-6) + 0.5, 0.0, 1.0)


def rect_coverage(a: np.ndarray, b: np.ndarray, a0: float, a1: float, b0: float, b1: float,
                  footprint: np.ndarray) -> np.ndarray:
    """Coverage of the rectangle [a0, a1] x [b0, b1] in surface coordinates (a, b)."""
    da = np.minimum(a - a0, a1 - a)
    db = np.minimum(b - b0, b1 - b)
    return box_coverage(np.minimum(da, db), footprint)


def fade(feature_size_m: float, footprint: np.ndarray) -> np.ndarray:
    """Weight of a detail of ``feature_size_m``: 1 when it spans 4+ pixels, 0 below 2 pixels."""
    return np.clip(feature_size_m / (2.0 * footprint) - 1.0, 0.0, 1.0)


def spots(x: np.ndarray, y: np.ndarray, cell_x: float, cell_y: float, seed: int, footprint: np.ndarray,
          density: float = 0.5) -> np.ndarray:
    """Signed blob field in [-1, 1]: elliptic spots of random size, sign and place, one per
    (cell_x, cell_y) cell with probability ``density``; faded where they get smaller than the footprint."""
    cx, cy = np.floor(x / cell_x), np.floor(y / cell_y)
    scale = 0.12 + 0.2 * cell_random(cx, cy, seed)
    px = (cx + 0.3 + 0.4 * cell_random(cx, cy, seed + 1)) * cell_x
    py = (cy + 0.3 + 0.4 * cell_random(cx, cy, seed + 2)) * cell_y
    rx, ry = scale * cell_x, scale * cell_y
    d = np.hypot((x - px) / rx, (y - py) / ry)
    minor = np.minimum(rx, ry)
    inside = box_coverage((1.0 - d) * minor, footprint)
    sign = np.where(cell_random(cx, cy, seed + 3) < 0.5, -1.0, 1.0)
    present = cell_random(cx, cy, seed + 4) < density
    return inside * sign * present * fade(2 * minor, footprint)


def bricks(a: np.ndarray, z: np.ndarray, seed: int, footprint: np.ndarray, w: float = 0.42,
           h: float = 0.16) -> np.ndarray:
    """Multiplicative masonry pattern around 1: blocks with their own shade, lighter joints."""
    row = np.floor(z / h)
    a2 = a + 0.5 * w * (np.mod(row, 2))
    col = np.floor(a2 / w)
    shade = 0.78 + 0.44 * cell_random(col, row, seed)
    la, lz = a2 - col * w, z - row * h
    border = np.minimum(np.minimum(la, w - la), np.minimum(lz, h - lz))
    joint = box_coverage(0.012 - border, footprint)
    pattern = shade * (1 - joint) + 1.25 * joint
    return 1.0 + (pattern - 1.0) * fade(h, footprint)


def mix(c0: np.ndarray, c1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Blend (M, 3) or (3,) colours with (M,) weights."""
    return c0 + (np.asarray(c1) - c0) * w[:, None]


# --- materials: each returns (M, 3) linear RGB in [0, 1] ----------------------------------------

ROAD_HALF_WIDTH = 5.5
SIDEWALK_OUTER = 12.0


def ground(p: np.ndarray, fp: np.ndarray, seed: int) -> np.ndarray:
    """Asphalt with lane markings, paved sidewalks, then dirt; p (M, 3) world points on z = 0."""
    x, y = p[:, 0], p[:, 1]
    ay = np.abs(y)
    n = fbm(x, y, seed, 0.7, 8, fp)
    # stains and grit, long along the street so that they stay blobs when seen at a grazing angle
    grit = spots(x, y, 0.9, 0.3, seed + 31, fp, 0.6) + 0.8 * spots(x, y, 2.4, 0.8, seed + 37, fp, 0.5)
    asphalt = np.array([0.31, 0.31, 0.33])[None, :] * (1.0 + 0.5 * n + 0.4 * grit)[:, None]
    # manhole covers: dark discs with a light rim
    mx, my = np.floor(x / 13.0), np.floor(y / 3.5)
    mcx = (mx + 0.2 + 0.6 * cell_random(mx, my, seed + 51)) * 13.0
    mr = np.hypot(x - mcx, y - (my + 0.5) * 3.5)
    has = cell_random(mx, my, seed + 52) < 0.6
    asphalt = mix(asphalt, np.array([0.55, 0.55, 0.55]), box_coverage(0.38 - mr, fp) * has)
    asphalt = mix(asphalt, np.array([0.12, 0.12, 0.13]), box_coverage(0.32 - mr, fp) * has)
    # repaired patches: darker rectangles on a 6 m lattice
    cx, cy = np.floor(x / 6.0), np.floor(y / 3.0)
    r = cell_random(cx, cy, seed + 11)
    patch = rect_coverage(x - cx * 6.0, y - cy * 3.0, 1.0, 1.0 + 3.5 * r, 0.6, 2.4, fp) * (r > 0.55)
    asphalt = mix(asphalt, asphalt * 0.72, patch)
    white = np.array([0.86, 0.86, 0.82])
    dash_phase = np.mod(x, 9.0)
    centre = box_coverage(0.07 - ay, fp) * box_coverage(np.minimum(dash_phase, 3.0 - dash_phase), fp)
    edge = box_coverage(0.08 - np.abs(ay - 3.45), fp)
    road = mix(asphalt, white, np.clip(centre + edge, 0, 1) * (0.9 + 0.1 * n))
    # sidewalk: 0.5 m slabs, each with its own shade, dark joints
    sx, sy = np.floor(x / 0.5), np.floor(y / 0.5)
    slab = 0.8 + 0.3 * cell_random(sx, sy, seed + 23)
    lx, ly = x - sx * 0.5, y - sy * 0.5
    border = np.minimum(np.minimum(lx, 0.5 - lx), np.minimum(ly, 0.5 - ly))
    joint = 1.0 - 0.35 * box_coverage(0.02 - border, fp)
    walk = np.array([0.62, 0.58, 0.52])[None, :] * (slab * joint * (1.0 + 0.2 * n + 0.25 * grit))[:, None]
    dirt = np.array([0.36, 0.40, 0.25])[None, :] * (1.0 + 0.4 * n[:, None])
    out = np.where((ay < ROAD_HALF_WIDTH)[:, None], road, np.where((ay < SIDEWALK_OUTER)[:, None], walk, dirt))
    curb = box_coverage(0.1 - np.abs(ay - ROAD_HALF_WIDTH), fp)
    return mix(out, np.array([0.75, 0.74, 0.7]), curb)


def facade(pl: np.ndarray, face: np.ndarray, fp: np.ndarray, seed: int, params: tuple) -> np.ndarray:
    """Building wall with a grid of windows; pl local hit points (z from the ground)."""
    base, win_w, win_h, pitch_a, floor_h = params
    a = np.where((face == 0) | (face == 3), pl[:, 1], pl[:, 0])
    z = pl[:, 2]
    n = fbm(a, z, seed, 0.8, 7, fp)
    masonry = bricks(a, z, seed + 41, fp)
    wall = np.asarray(base)[None, :] * ((1.0 + 0.3 * n) * masonry)[:, None]
    # posters and shop signs at street level
    pa, pz = np.floor(a / 2.3), np.floor(z / 1.1)
    pr = cell_random(pa, pz, seed + 43)
    poster = rect_coverage(a - pa * 2.3, z - pz * 1.1, 0.3, 0.3 + 1.4 * pr, 0.2, 0.9, fp) * (pr > 0.6) * (z < 3.0)
    poster_col = np.stack([cell_random(pa, pz, seed + 44 + k) for k in range(3)], axis=1)
    wall = mix(wall, poster_col * (0.8 + 0.4 * value_noise(a * 6, z * 6, seed + 47))[:, None], poster)
    ca, cz = np.floor(a / pitch_a), np.floor(z / floor_h)
    la, lz = a - ca * pitch_a, z - cz * floor_h
    a0 = (pitch_a - win_w) / 2
    z0 = (floor_h - win_h) * 0.6
    inwin = rect_coverage(la, lz, a0, a0 + win_w, z0, z0 + win_h, fp) * (cz >= 0)
    frame = rect_coverage(la, lz, a0 - 0.12, a0 + win_w + 0.12, z0 - 0.12, z0 + win_h + 0.12, fp) * (cz >= 0)
    shade = 0.25 + 0.5 * cell_random(ca, cz, seed + 5)
    glass = np.array([0.2, 0.26, 0.32])[None, :] * shade[:, None] * (1.0 + 0.2 * n[:, None])
    # vertical glazing bar in each window
    bar = box_coverage(0.04 - np.abs(la - pitch_a / 2), fp) * inwin
    out = mix(wall, np.array([0.85, 0.85, 0.82]), frame)
    out = mix(out, glass, inwin)
    out = mix(out, np.array([0.8, 0.8, 0.78]), bar)
    top = face == 5
    if np.any(top):
        out[top] = np.array([0.3, 0.28, 0.27]) * (1.0 + 0.3 * n[top, None])
    return out


def car(pl: np.ndarray, face: np.ndarray, fp: np.ndarray, seed: int, params: tuple) -> np.ndarray:
    """Vehicle body or cabin; pl local (x forward along the car, z from the box bottom)."""
    paint, part, half = params
    hx, hy, hz = half
    n = fbm(pl[:, 0], pl[:, 2] + pl[:, 1], seed, 1.5, 6, fp)
    dirt = spots(pl[:, 0] + pl[:, 1], pl[:, 2], 0.18, 0.18, seed + 5, fp, 0.35)
    out = np.asarray(paint)[None, :] * (1.0 + 0.15 * n + 0.25 * dirt)[:, None]
    side = (face == 1) | (face == 4)
    rear = face == 0
    front = face == 3
    dark = np.array([0.06, 0.06, 0.07])
    if part == "body":
        # wheels on the sides, a bumper strip, lights and a plate front and rear
        for wx in (-hx * 0.62, hx * 0.62):
            d = 0.33 - np.hypot(pl[:, 0] - wx, pl[:, 2] - 0.12)
            out = mix(out, dark, box_coverage(d, fp) * side)
            hub = 0.12 - np.hypot(pl[:, 0] - wx, pl[:, 2] - 0.12)
            out = mix(out, np.array([0.6, 0.6, 0.62]), box_coverage(hub, fp) * side)
        out = mix(out, dark * 2, box_coverage(0.09 - np.abs(pl[:, 2] - 0.1), fp) * (rear | front))
        for sgn in (-1, 1):
            light = rect_coverage(pl[:, 1] * sgn, pl[:, 2], hy - 0.38, hy - 0.08, 0.45, 0.65, fp)
            out = mix(out, np.array([0.75, 0.05, 0.05]), light * rear)
            out = mix(out, np.array([0.92, 0.92, 0.85]), light * front)
        plate = rect_coverage(pl[:, 1], pl[:, 2], -0.26, 0.26, 0.22, 0.34, fp)
        out = mix(out, np.array([0.9, 0.9, 0.88]), plate * (rear | front))
        chars = (cell_random(np.floor(pl[:, 1] / 0.06), np.zeros(len(pl)), seed + 3) > 0.5)
        out = mix(out, dark, plate * rear * chars * rect_coverage(pl[:, 1], pl[:, 2], -0.22, 0.22, 0.24, 0.32, fp))
    else:
        # cabin: glass all round but for pillars, roof painted
        pillar_side = box_coverage(0.08 - np.abs(pl[:, 0]), fp)
        window = (1.0 - pillar_side * side) * box_coverage(np.minimum(pl[:, 2] - 0.05, 2 * hz - 0.05 - pl[:, 2]), fp)
        window = window * (face != 5)
        out = mix(out, np.array([0.12, 0.15, 0.18]) * (1 + 0.3 * n[:, None]), window)
    return out


def pole(pl: np.ndarray, fp: np.ndarray, seed: int) -> np.ndarray:
    n = fbm(pl[:, 0], pl[:, 2], seed, 3.0, 4, fp)
    band = box_coverage(0.1 - np.abs(pl[:, 2] - 2.5), fp)
    out = np.array([0.42, 0.43, 0.45])[None, :] * (1.0 + 0.2 * n[:, None])
    return mix(out, np.array([0.85, 0.85, 0.2]), band)


def sky(d_unit: np.ndarray) -> np.ndarray:
    """Sky colour by elevation only (it is infinitely far: the same from every position)."""
    e = np.clip(d_unit[:, 2], 0.0, 1.0) ** 0.6
    horizon = np.array([0.80, 0.85, 0.90])
    zenith = np.array([0.36, 0.55, 0.85])
    return horizon[None, :] + (zenith - horizon)[None, :] * e[:, None]


SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])


def lambert(normals: np.ndarray) -> np.ndarray:
    """Constant lighting: ambient plus a fixed sun, a function of the surface normal only."""
    return 0.62 + 0.38 * np.clip(normals @ SUN, 0.0, 1.0)
