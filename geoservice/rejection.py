"""Translation-median outlier rejection (paper appendix), per drive.

The paper removes relative poses "for which the translation magnitude is too large", comparing each
to the median translation magnitude. Here the median is taken over the successful poses of the same
frame offset (|t| grows with it), either over the whole drive (``window`` = 0, the paper's choice) or
over a centred window of target frames (the default), so that a drive that slows down or stops is not
rejected wholesale. A pose is rejected when

    | |t| - median | > max(band_rel * median, band_abs)

i.e. by default when its step is more than 30 % (or 0.1 m, whichever is larger) off the local median.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geoservice.types import PoseStatus, RelativePose


@dataclass(frozen=True)
class RejectionParams:
    band_rel: float = 0.3
    band_abs: float = 0.1
    window: int = 21


def reject_by_translation_median(poses: list[RelativePose], params: RejectionParams = RejectionParams()
                                 ) -> list[RelativePose]:
    """The same poses with method "filtered"; successful poses too far from the median translation
    magnitude get status rejected_by_median (their T is kept for inspection); failures stay failures."""
    out = [replace(p, method="filtered") for p in poses]
    by_offset: dict[int, list[int]] = {}
    for i, p in enumerate(out):
        if p.status == PoseStatus.OK and p.T is not None:
            by_offset.setdefault(abs(p.source - p.target), []).append(i)
    for idx in by_offset.values():
        targets = np.array([out[i].target for i in idx])
        norms = np.array([out[i].translation_norm for i in idx])
        for i, t in zip(idx, targets, strict=True):
            if params.window > 0:
                near = np.abs(targets - t) <= params.window // 2
                med = float(np.median(norms[near]))
            else:
                med = float(np.median(norms))
            dev = abs(out[i].translation_norm - med)
            if dev > max(params.band_rel * med, params.band_abs):
                out[i] = replace(out[i], status=PoseStatus.REJECTED_BY_MEDIAN,
                                 reason=f"|t| = {out[i].translation_norm:.3f} m, median {med:.3f} m")
    return out
