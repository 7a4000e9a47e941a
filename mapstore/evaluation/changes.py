"""Change detection against a world's truth/changes.geojson.
"""

from collections import defaultdict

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
    used = set()
    conf = defaultdict(int)   # (truth type or none, found type or none)
    pairs = []
    for t in tr:
        tp = t["properties"]
        lon, lat = t["geometry"]["coordinates"][:2]
        best = None
        for k, r in ch.iterrows():
            if k in used or r["sign_class"] != tp["sign_class"]:
                continue
            d = float(distance_m(lon, lat, r.geometry.x, r.geometry.y))
            if d <= match_radius and (best is None or d < best[1]):
                best = (k, d)
        if best is None:
            conf[(tp["change_type"], "none")] += 1
        else:
            used.add(best[0])
            conf[(tp["change_type"], ch.loc[best[0], "change_type"])] += 1
            pairs.append(dict(change_type=tp["change_type"], found=ch.loc[best[0], "change_type"], error_m=best[1],
                              truth_id=t.get("id"), change_feature_id=int(ch.loc[best[0], "feature_id"])))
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
