"""Point-cloud scene pieces shared by the planner's safety tests."""

from __future__ import annotations

import numpy as np


def box_surface(lo, hi, spacing, rng):
    """Random points (M, 3) on the six faces of the box [lo, hi], about ``spacing`` apart."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = []
    for ax in range(3):
        o = [a for a in range(3) if a != ax]
        n = int((hi[o[0]] - lo[o[0]]) * (hi[o[1]] - lo[o[1]]) / spacing**2) + 1
        for side in (lo[ax], hi[ax]):
            p = rng.uniform(lo, hi, (n, 3))
            p[:, ax] = side
            pts.append(p)
    return np.concatenate(pts)
