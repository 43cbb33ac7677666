"""What a dataset reads relative poses from, when not a cache file it opens itself: a pose cache
(:class:`geoservice.poses.cache.PoseCache`) or a server (:class:`api.client.poses.HttpPoseSource`)."""

from __future__ import annotations

from typing import Protocol

from geoservice.types import RelativePose


class PoseSource(Protocol):
    """``get``: the pose T (target camera -> source camera) of a pair by ``method`` ("pnp", "filtered",
    "smoothed"), None when it has none. ``expect``: the pairs of a drive
    that will be asked for, announced once (a server fetches them in blocks; a cache has them all)."""

    def get(self, drive: str, target: int, source: int, method: str) -> RelativePose | None: ...

    def expect(self, drive: str, pairs: list[tuple[int, int]]) -> None: ...
