"""A procedural street: road and sidewalks, facades, parked cars, poles; lead vehicles on the ego path."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geoservice.synth.raycast import Box, Cylinder
from geoservice.synth.rig import Trajectory

CAR_HALF = np.array([2.15, 0.9, 0.4])         # body: 4.3 x 1.8 x 0.8 m, bottom 0.2 m above the road
CABIN_HALF = np.array([1.15, 0.82, 0.26])     # cabin on top, shifted back
PARKED_Y = 4.45
POLE_Y = 6.1
LEAD_FIRST_M, LEAD_SPACING_M = 12.0, 7.5      # from the ego IMU, along the path


def vehicle_boxes(center_xy: np.ndarray, yaw: float, paint: np.ndarray, instance: int, seed: int) -> list[Box]:
    """Body and cabin boxes of one vehicle (one instance id) standing on the road at ``center_xy``."""
    c, s = np.cos(yaw), np.sin(yaw)
    body_c = np.array([center_xy[0], center_xy[1], 0.2 + CAR_HALF[2]])
    back = -0.35
    cabin_c = np.array([center_xy[0] + c * back, center_xy[1] + s * back, 0.2 + 2 * CAR_HALF[2] + CABIN_HALF[2]])
    return [
        Box(body_c, CAR_HALF.copy(), yaw, "car", instance, seed, (tuple(paint), "body", tuple(CAR_HALF))),
        Box(cabin_c, CABIN_HALF.copy(), yaw, "car", instance, seed + 1, (tuple(paint), "cabin", tuple(CABIN_HALF))),
    ]


@dataclass
class Street:
    """Static objects of the street (world frame) and the ego trajectory with its lead vehicles."""

    static: list = field(default_factory=list)
    traj: Trajectory | None = None
    lead_vehicles: int = 0
    lead_paints: list = field(default_factory=list)
    seed: int = 0

    def lead_boxes(self, t: float) -> list[Box]:
        """Boxes of the lead vehicles at time t: they drive at the ego speed ahead of it, ids 1..K,
        alternately in the ego lane and the lane to its left."""
        out = []
        s_ego = self.traj.speed * t
        for k in range(self.lead_vehicles):
            s = s_ego + LEAD_FIRST_M + LEAD_SPACING_M * k
            x, y, yaw = self.traj.path(s)
            y = float(y) + (3.5 if k % 2 else 0.0)
            seed = self.seed + 9000 + 17 * k
            out += vehicle_boxes(np.array([float(x), y]), float(yaw), self.lead_paints[k], k + 1, seed)
        return out

    def objects_near(self, x: float, behind: float, ahead: float, t: float) -> list:
        """Static objects overlapping [x - behind, x + ahead] along the street, plus the lead vehicles."""
        near = [o for o in self.static if _x_range(o)[1] >= x - behind and _x_range(o)[0] <= x + ahead]
        return near + self.lead_boxes(t)


def _x_range(ob) -> tuple[float, float]:
    if isinstance(ob, Cylinder):
        return ob.x - ob.radius, ob.x + ob.radius
    r = float(np.hypot(ob.half[0], ob.half[1]))
    return float(ob.center[0]) - r, float(ob.center[0]) + r


def _paint(rng: np.random.Generator) -> np.ndarray:
    palette = np.array([[0.7, 0.1, 0.1], [0.1, 0.2, 0.55], [0.85, 0.85, 0.85], [0.15, 0.15, 0.16],
                        [0.55, 0.55, 0.58], [0.1, 0.4, 0.2], [0.8, 0.6, 0.1], [0.35, 0.2, 0.1]])
    return np.clip(palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15), 0, 1)


def build_street(seed: int, x_min: float, x_max: float, traj: Trajectory, lead_vehicles: int) -> Street:
    """Deterministic street for ``seed`` covering x in [x_min, x_max] metres."""
    rng = np.random.default_rng(seed)
    static: list = []
    next_instance = 101
    for side in (-1.0, 1.0):
        # front row of buildings
        x = x_min - rng.uniform(0, 10)
        while x < x_max:
            length = rng.uniform(10, 28)
            setback = 8.5 + rng.uniform(0, 2.5)
            height = rng.uniform(6, 18)
            base = np.clip(rng.uniform(0.35, 0.85, 3) * np.array([1.0, 0.95, 0.85]), 0, 1)
            params = (tuple(base), rng.uniform(1.0, 1.6), rng.uniform(1.2, 1.8), rng.uniform(2.4, 3.6),
                      rng.uniform(3.0, 3.6))
            depth = 10.0
            center = np.array([x + length / 2, side * (setback + depth / 2), height / 2])
            static.append(Box(center, np.array([length / 2, depth / 2, height / 2]), 0.0, "facade",
                              0, int(rng.integers(1 << 30)), params))
            x += length + (0.0 if rng.random() < 0.7 else rng.uniform(2, 6))
        # back row, seen through the gaps
        x = x_min - rng.uniform(0, 20)
        while x < x_max:
            length = rng.uniform(15, 40)
            height = rng.uniform(10, 28)
            base = np.clip(rng.uniform(0.3, 0.8, 3), 0, 1)
            params = (tuple(base), 1.2, 1.5, 3.0, 3.3)
            center = np.array([x + length / 2, side * (26.0 + 5.0), height / 2])
            static.append(Box(center, np.array([length / 2, 5.0, height / 2]), 0.0, "facade", 0,
                              int(rng.integers(1 << 30)), params))
            x += length + rng.uniform(0, 4)
        # parked cars along the curb
        x = x_min + rng.uniform(0, 5)
        while x < x_max:
            if rng.random() < 0.75:
                yaw = float(rng.normal(0, 0.02)) + (np.pi if rng.random() < 0.3 else 0.0)
                cy = side * (PARKED_Y + rng.uniform(-0.15, 0.15))
                static += vehicle_boxes(np.array([x + 2.15, cy]), yaw, _paint(rng), next_instance,
                                        int(rng.integers(1 << 30)))
                next_instance += 1
            x += 4.3 + (rng.uniform(0.8, 3.0) if rng.random() < 0.8 else rng.uniform(6, 15))
        # poles on the sidewalk
        x = x_min + rng.uniform(0, 10)
        while x < x_max:
            static.append(Cylinder(x, side * POLE_Y, 0.12, 6.5, "pole", 0, int(rng.integers(1 << 30))))
            x += rng.uniform(16, 26)
    paints = [_paint(rng) for _ in range(lead_vehicles)]
    return Street(static=static, traj=traj, lead_vehicles=lead_vehicles, lead_paints=paints, seed=seed)
