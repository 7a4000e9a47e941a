"""Change detection against a world's truth/changes.geojson.
"""

from collections import defaultdict

import numpy as np
from scipy.optimize import linear_sum_assignment

from mapstore.errors import BadInput
from mapstore.evaluation import truth as truth_mod
from mapstore.geo import distance_m


def evaluate(store, truth, match_radius=None, statuses=("pending", "permanent"), until_day=None, at=None):
    """Change detection against a synthetic world's truth/changes.geojson: confusion matrix, accuracy, P/R/F1.

    ``statuses``: the store's changes that count (a fleet's map is judged by its permanent ones);
    ``until_day``: the true changes that started by that day of a fleet world (``day`` of each change);
    ``at``: the store's version to judge (default its current one)."""
    if not truth_mod.has_changes(truth):
        raise BadInput(f"no truth/changes.geojson in {truth}")
    tr = truth_mod.changes(truth)
    if until_day is not None:
        tr = [t for t in tr if t["properties"].get("day", 2) <= until_day]
    ch = store.read("changes", at=at)
    ch = ch[ch["status"].isin(list(statuses))].reset_index(drop=True)
    match_radius = match_radius or 10.0
    types = ["added", "removed", "replaced", "moved"]
    conf = defaultdict(int)   # (truth type or none, found type or none)
    pairs = []
    # one-to-one: of the store's changes of the same class within the radius, the assignment with the most
    # of the same type, then the least distance (a place can change twice: a sign replaced on day 3 and
    # removed on day 6; nearest-first could pair each with the other's record)
    NO, OTHER_TYPE = 1e9, 1e6
    cost, dist = np.full((len(tr), len(ch)), NO), np.zeros((len(tr), len(ch)))
    for i, t in enumerate(tr):
        tp = t["properties"]
        lon, lat = t["geometry"]["coordinates"][:2]
        for k, r in ch.iterrows():
            if r["sign_class"] != tp["sign_class"]:
                continue
            d = dist[i, k] = float(distance_m(lon, lat, r.geometry.x, r.geometry.y))
            if d <= match_radius:
                cost[i, k] = d + (0.0 if r["change_type"] == tp["change_type"] else OTHER_TYPE)
    rows, cols = linear_sum_assignment(cost) if cost.size else (np.zeros(0, int), np.zeros(0, int))
    match = {int(i): int(k) for i, k in zip(rows, cols) if cost[i, k] < NO}
    for i, t in enumerate(tr):
        tp = t["properties"]
        if i not in match:
            conf[(tp["change_type"], "none")] += 1
            continue
        k = match[i]
        conf[(tp["change_type"], ch.loc[k, "change_type"])] += 1
        pairs.append(dict(change_type=tp["change_type"], found=ch.loc[k, "change_type"],
                          error_m=float(dist[i, k]), truth_id=t.get("id"),
                          change_feature_id=int(ch.loc[k, "feature_id"])))
    used = set(match.values())
    for k, r in ch.iterrows():
        if k not in used:
            conf[("none", r["change_type"])] += 1
    per = {}
    for c in types:
        tp_ = conf[(c, c)]
        fp = sum(v for (a, b), v in conf.items() if b == c and a != c)
        fn = sum(v for (a, b), v in conf.items() if a == c and b != c)
        p_ = tp_ / (tp_ + fp) if tp_ + fp else None
        r_ = tp_ / (tp_ + fn) if tp_ + fn else None
        f1 = 2 * p_ * r_ / (p_ + r_) if p_ and r_ else (0.0 if (tp_ + fp + fn) else None)
        per[c] = dict(precision=p_, recall=r_, f1=f1, true=tp_ + fn, found=tp_ + fp)
    total_tp = sum(conf[(c, c)] for c in types)
    total_fp = sum(v for (a, b), v in conf.items() if b != "none" and a != b)
    total_fn = sum(v for (a, b), v in conf.items() if a != "none" and a != b)
    prec = total_tp / (total_tp + total_fp) if total_tp + total_fp else 1.0
    rec = total_tp / (total_tp + total_fn) if total_tp + total_fn else 1.0
    return dict(true_changes=len(tr), found_changes=len(ch), correct=total_tp,
                accuracy=total_tp / max(len(tr) + total_fp, 1), precision=prec, recall=rec,
                f1=2 * prec * rec / (prec + rec) if prec + rec else 0.0, per_type=per,
                confusion={f"{a}->{b}": v for (a, b), v in sorted(conf.items())}, pairs=pairs,
                match_radius_m=match_radius)
