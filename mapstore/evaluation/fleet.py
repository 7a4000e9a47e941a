"""A fleet world's map day by day against its truth (evaluation only, after the stages).

After each day: the permanent changes against the true changes that started by that day (F1), the
semantic layer against the signs standing that day (median error), and the permanent removals of a
sign that still stood (an occlusion or a missed detection made permanent: there must be none).
"""

import json
from pathlib import Path

from mapstore.evaluation import changes as eval_changes
from mapstore.evaluation import truth as truth_mod
from mapstore.evaluation.signs import evaluate_signs
from mapstore.geo import distance_m


def fleet_truth(world):
    p = Path(world) / "truth" / "fleet.json"
    return json.loads(p.read_text()) if p.exists() else None


def day_versions(store, world):
    """{day: the store's version after that day's drives}: day 1's map (build-map), then for each later day
    the promote that ended the last of its drives' updates (``mapstore update``), or the georegister
    ``--with-map`` with that day's drives after it."""
    ft = fleet_truth(world)
    day_of = {d["drive"]: d["day"] for d in ft["drives"]}
    out = {}
    for v in store.versions():
        p = v.get("params") or {}
        if v["command"] == "build-map":
            out = {1: v["id"]}
        elif v["command"] == "promote" and p.get("after_drive") in day_of and out:
            out[day_of[p["after_drive"]]] = v["id"]
        elif v["command"] == "georegister" and p.get("with_map") and out and p.get("drives"):
            # a georegister --with-map that ends a day moves that day's map
            days = {day_of.get(d) for d in p["drives"]}
            if len(days) == 1 and None not in days:
                out[days.pop()] = v["id"]
    return dict(sorted(out.items()))


def history(store, world):
    """The map after each day of a fleet world: [day_report], and the latency of each true change."""
    days = [day_report(store, world, d, at=v) for d, v in day_versions(store, world).items()]
    return dict(days=days, latencies=latencies(world, days))


def day_report(store, world, day, at=None):
    """The map after ``day``'s drives (the store at version ``at``): dict of day, permanent-change F1 and its
    counts, the semantic layer's median error against the signs standing that day."""
    world = Path(world)
    c = eval_changes.evaluate(store, world, statuses=("permanent",), until_day=day, at=at)
    standing = truth_mod.read_signs(world / "truth" / f"signs_day{day}.geojson")
    s = evaluate_signs(store.rows("semantic_signs", at=at), standing)
    # a permanent removal of a sign that stands: an occlusion or a miss became the map
    perm = store.read("changes", at=at)
    perm = perm[(perm["status"] == "permanent") & (perm["change_type"] == "removed")]
    wrong = [int(r.feature_id) for r in perm.itertuples()
             if any(t["sign_class"] == r.sign_class and distance_m(t["lon"], t["lat"], r.geometry.x, r.geometry.y) < 5
                    for t in standing)]
    return dict(day=day, f1=c["f1"], precision=c["precision"], recall=c["recall"], true_changes=c["true_changes"],
                permanent=c["found_changes"], correct=c["correct"], pairs=c["pairs"],
                pending=store.count("changes", at=at, where="status = 'pending'"), version=at,
                signs_found=s.get("found"), signs_true=s.get("true"), signs_false=s.get("false"),
                error_median_m=s.get("error_median_m"), wrong_removals=wrong)


def to_text(h):
    lines = [f"{'day':>4} {'version':>7} {'permanent F1':>12} {'correct/true':>12} {'pending':>7} "
             f"{'signs found':>11} {'false':>5} {'median error':>12} {'wrong removals':>14}"]
    for d in h["days"]:
        err = f"{d['error_median_m']:.2f} m" if d.get("error_median_m") is not None else "-"
        lines.append(f"{d['day']:>4} {d['version'] or '':>7} {d['f1']:>12.1%} {d['correct']:>5}/{d['true_changes']:<6} "
                     f"{d['pending']:>7} {d['signs_found']:>5}/{d['signs_true']:<5} {d['signs_false']:>5} {err:>12} "
                     f"{len(d['wrong_removals']):>14}")
    lat = [x for x in h["latencies"]]
    if lat:
        lines.append("latency from a change's first day to its promotion:")
        for x in lat:
            when = f"day {x['promoted_day']} ({x['latency_days']} days)" if x["promoted_day"] else "not promoted"
            lines.append(f"  {x['change_type']:<8} {x['sign_class']:<45} day {x['day']}: {when}")
    return "\n".join(lines)


def plot(h, png):
    """Median sign error and permanent-change F1 against days (a PNG beside the numbers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    days = [d["day"] for d in h["days"]]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ax.plot(days, [d["error_median_m"] for d in h["days"]], "o-", color="#1f77b4", label="median sign error (m)")
    ax.set_xlabel("day")
    ax.set_ylabel("median sign error (m)", color="#1f77b4")
    ax2 = ax.twinx()
    ax2.plot(days, [d["f1"] for d in h["days"]], "s--", color="#d62728", label="permanent changes F1")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("permanent changes F1", color="#d62728")
    ax.set_title("the map as the fleet drives")
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def latencies(world, days):
    """Per true change: the day it started, the first day a permanent change of its type matched it, and
    the days between (``days``: the day reports in order)."""
    out = []
    for t in truth_mod.changes(world):
        p = t["properties"]
        first = next((d["day"] for d in days for q in d["pairs"]
                      if q["truth_id"] == t.get("id") and q["found"] == p["change_type"]), None)
        out.append(dict(truth_id=t.get("id"), change_type=p["change_type"], sign_class=p["sign_class"],
                        day=p.get("day"), promoted_day=first,
                        latency_days=None if first is None else first - p.get("day", 2)))
    return out
