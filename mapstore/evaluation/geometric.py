"""The geometric layer against a world's true camera poses.
"""

import math

import numpy as np

from mapstore.evaluation.truth import all_poses
from mapstore.geo import distance_m


def cameras(store, world, at=None):
    """The geometric layer's cameras (at version ``at``, current by default) against the world's true poses."""
    return evaluate_cameras(store.rows("geometric_cameras", at=at), world)


def evaluate_cameras(cam_rows, truth_dir):
    """Camera position error against a synthetic world's true poses, matched by frame time (evaluation only)."""
    truth = {t: (float(r["lon"]), float(r["lat"]), float(r["height"])) for t, r in all_poses(truth_dir).items()}
    errs, herrs = [], []
    for c in cam_rows:
        t = truth.get(c["frame_time"])
        if t is None:
            continue
        g = c["geometry"]
        dh = distance_m(g.x, g.y, t[0], t[1])
        herrs.append(dh)
        errs.append(math.hypot(dh, g.z - t[2]))
    if not errs:
        return dict(matched=0)
    return dict(matched=len(errs), position_error_median_m=float(np.median(errs)),
                position_error_p90_m=float(np.percentile(errs, 90)),
                horizontal_error_median_m=float(np.median(herrs)))
