"""Signs found against a world's true signs: the semantic and the real-time layers, and day-2 poses.
"""

import json
from collections import defaultdict

import numpy as np
import pycolmap
from shapely.geometry import Point

from mapstore.evaluation.truth import poses as truth_poses
from mapstore.evaluation.truth import signs_in_view, truth_signs
from mapstore.geo import LocalFrame


def evaluate_signs(found, truth, match_radius=5.0):
    """Found / true signs, false signs and localization error (metres), one-to-one by class within ``match_radius``.

    ``found``: dicts with ``geometry`` (lon, lat, h) and ``sign_class``.
    """
    from scipy.optimize import linear_sum_assignment


    if not truth:
        return dict(true=0, found=len(found))
    f0 = LocalFrame(truth[0]["lon"], truth[0]["lat"], 0.0)
    T = np.column_stack(f0.to_local([t["lon"] for t in truth], [t["lat"] for t in truth], [t["h"] for t in truth]))
    if found:
        F = np.column_stack(f0.to_local([r["geometry"].x for r in found], [r["geometry"].y for r in found],
                                        [r["geometry"].z if r["geometry"].has_z else 0.0 for r in found]))
        d = np.linalg.norm(F[:, None, :2] - T[None, :, :2], axis=2)
        d3 = np.linalg.norm(F[:, None, :] - T[None, :, :], axis=2)
        same = np.array([[a["sign_class"] == b["sign_class"] for b in truth] for a in found])
        cost = np.where(same & (d <= match_radius), d, 1e6)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < 1e6
        rows, cols = rows[ok], cols[ok]
    else:
        rows = cols = np.zeros(0, int)
        d = d3 = np.zeros((0, len(truth)))
    errs = d[rows, cols]
    matched_t = set(cols.tolist())
    matched_f = set(rows.tolist())
    out = dict(true=len(truth), found=len(matched_t), false=len(found) - len(matched_f), match_radius_m=match_radius,
               recall=len(matched_t) / len(truth),
               missed=[truth[j]["sign_class"] for j in range(len(truth)) if j not in matched_t],
               false_signs=[found[i]["sign_class"] for i in range(len(found)) if i not in matched_f])
    if len(errs):
        out.update(error_median_m=float(np.median(errs)), error_std_m=float(np.std(errs)),
                   error_max_m=float(np.max(errs)), error_3d_median_m=float(np.median(d3[rows, cols])))
        # the map's absolute error against its relative one: the mean error vector is an offset every sign
        # shares (the GPS the model was registered to), what is left is each sign's own
        e = F[rows, :2] - T[cols, :2]
        offset = e.mean(0)
        out.update(common_offset_enu_m=[round(float(v), 3) for v in offset],
                   error_median_offset_removed_m=float(np.median(np.linalg.norm(e - offset, axis=1))))
    out["pairs"] = [dict(sign_class=truth[j]["sign_class"], error_m=float(d[i, j]),
                         **{k: found[i][k] for k in ("method", "expected_error_m") if found[i].get(k) is not None})
                    for i, j in zip(rows, cols)]
    # how well each method's expected error predicts its true error: the share its found signs erred by
    ratios = defaultdict(list)
    for p in out["pairs"]:
        if p.get("expected_error_m") and np.isfinite(p["expected_error_m"]):
            ratios[p.get("method", "")].append(p["error_m"] / p["expected_error_m"])
    if ratios:
        out["error_over_expected"] = {m: dict(n=len(v), median=float(np.median(v))) for m, v in sorted(ratios.items())}
    return out


def semantic_layer(store, world):
    """The semantic layer's signs against the world's true signs of the drives its model was built from."""
    model = store.read("geometric_models")
    drives = json.loads(model["drives"].iloc[-1]) if len(model) else ["day1"]
    return evaluate_signs(store.rows("semantic_signs"), truth_signs(world, drives))


def observed(products, world, drive):
    """An ``observe`` run (the ``products`` it filled) against the world: poses per method and signs in view."""
    p = products
    return evaluate(p["frame"], p["frames"], p["poses"], p["obs"], world, drive)


def evaluate(frame, frames, poses, obs, truth, drive):
    """Pose errors per method and signs found / true / false against a synthetic world (evaluation only)."""
    out = {}
    tp = {r["time"]: r for r in truth_poses(truth, drive)}
    if tp:
        errs = defaultdict(lambda: ([], []))
        for r in frames.itertuples():
            p = poses.get(int(r.frame_index))
            t = tp.get(r.time)
            if p is None or t is None:
                continue
            R, C, method = p
            Ct = np.array(frame.to_local(float(t["lon"]), float(t["lat"]), float(t["height"]))).ravel()
            Rt = pycolmap.Rotation3d(np.array([float(t["qx"]), float(t["qy"]), float(t["qz"]),
                                               float(t["qw"])])).matrix().T
            ang = np.degrees(np.arccos(np.clip((np.trace(R @ Rt.T) - 1) / 2, -1, 1)))
            errs[method][0].append(float(np.linalg.norm(C - Ct)))
            errs[method][1].append(float(ang))
        out["pose"] = {m: dict(frames=len(e[0]), position_error_median_m=float(np.median(e[0])),
                               orientation_error_median_deg=float(np.median(e[1])))
                       for m, e in errs.items() if e[0]}
    found = []
    for o in obs:
        lon_, lat_, h_ = frame.to_wgs84(*o["P"])
        found.append(dict(geometry=Point(float(lon_), float(lat_), float(h_)), sign_class=o["sign_class"]))
    signs = evaluate_observations(found, truth, drive)
    if signs is not None:
        out["signs"] = signs
    return out


def evaluate_observations(found, truth, drive):
    """Signs found / in view, false observations and localization error; ``found``: dicts with geometry, sign_class."""

    tr = signs_in_view(truth, drive)
    if tr is None:
        return None
    out = evaluate_signs(found, tr)
    out["in_view"] = len(tr)
    return out
