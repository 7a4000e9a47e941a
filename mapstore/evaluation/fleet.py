"""A fleet world's map day by day against its truth (evaluation only, after the stages).

After each day: the permanent changes against the true changes that started by that day (F1), the
semantic layer against the signs standing that day (median error), and the permanent removals of a
sign that still stood (an occlusion or a missed detection made permanent: there must be none).
"""

import json
from pathlib import Path

import numpy as np

from mapstore.evaluation import changes as eval_changes
from mapstore.evaluation import truth as truth_mod
from mapstore.evaluation.signs import evaluate_signs
from mapstore.geo import LocalFrame, distance_m
from mapstore.stages.georegister import registered_drives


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
    floor = gps_floor(store, world, at=at)
    return dict(day=day, f1=c["f1"], precision=c["precision"], recall=c["recall"], true_changes=c["true_changes"],
                permanent=c["found_changes"], correct=c["correct"], pairs=c["pairs"],
                pending=store.count("changes", at=at, where="status = 'pending'"), version=at,
                signs_found=s.get("found"), signs_true=s.get("true"), signs_false=s.get("false"),
                error_median_m=s.get("error_median_m"), wrong_removals=wrong,
                common_offset_enu_m=s.get("common_offset_enu_m"),
                error_median_offset_removed_m=s.get("error_median_offset_removed_m"),
                gps_floor_m=floor.get("floor_m"), gps_drives=floor.get("drives"))


def gps_floor(store, world, at=None, every=10):
    """What the GPS lets the map reach: each drive the geo-registration used by version ``at`` (the
    reconstruction's and those ``georegister`` averaged in) has a bias, the median over every ``every``-th
    frame of its GPS minus the true camera centre (east, north); their mean is the offset a map registered to
    those drives' GPS keeps, however well each sign is placed. Returns dict(floor_m, offset_enu_m, drives)."""
    models = store.read("geometric_models", at=at)
    if not len(models):
        return {}
    used = registered_drives(models.iloc[-1])
    truth = truth_mod.all_poses(world)
    frames = store.read("frames", at=at)
    frames = frames[frames["drive"].isin(used)]
    if not truth or not len(frames):
        return {}
    t0 = next(iter(truth.values()))
    f0 = LocalFrame(float(t0["lon"]), float(t0["lat"]))
    biases = []
    for _, fr in frames.sort_values(["drive", "frame_index"]).groupby("drive"):
        rows = [(g, truth[t]) for g, t in zip(fr.geometry.iloc[::every], fr["time"].iloc[::every]) if t in truth]
        if not rows:
            continue
        gps = np.column_stack(f0.to_local([g.x for g, _ in rows], [g.y for g, _ in rows]))[:, :2]
        true = np.column_stack(f0.to_local([float(r["lon"]) for _, r in rows], [float(r["lat"]) for _, r in rows]))[:,
                                                                                                                    :2]
        biases.append(np.median(gps - true, axis=0))
    if not biases:
        return {}
    mean = np.mean(biases, axis=0)
    return dict(floor_m=float(np.linalg.norm(mean)), offset_enu_m=[round(float(v), 3) for v in mean],
                drives=len(biases))


def to_text(h):
    lines = [f"{'day':>4} {'version':>7} {'permanent F1':>12} {'correct/true':>12} {'pending':>7} "
             f"{'signs found':>11} {'false':>5} {'median error':>12} {'offset removed':>14} {'GPS floor':>9} "
             f"{'wrong removals':>14}"]

    def m(v):
        return f"{v:.2f} m" if v is not None else "-"

    for d in h["days"]:
        lines.append(f"{d['day']:>4} {d['version'] or '':>7} {d['f1']:>12.1%} {d['correct']:>5}/{d['true_changes']:<6} "
                     f"{d['pending']:>7} {d['signs_found']:>5}/{d['signs_true']:<5} {d['signs_false']:>5} "
                     f"{m(d.get('error_median_m')):>12} {m(d.get('error_median_offset_removed_m')):>14} "
                     f"{m(d.get('gps_floor_m')):>9} {len(d['wrong_removals']):>14}")
    lines.append("offset removed: the median error once the signs' mean error (an offset they share) is taken out; "
                 "GPS floor: the mean GPS bias of the drives the model is registered to, which no sign position "
                 "can beat")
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
    if any(d.get("gps_floor_m") is not None for d in h["days"]):
        ax.plot(days, [d.get("gps_floor_m") for d in h["days"]], ":", color="#1f77b4",
                label="GPS floor: the registered drives' mean bias (m)")
        ax.plot(days, [d.get("error_median_offset_removed_m") for d in h["days"]], "^-", color="#9ecae1",
                label="median error, common offset removed (m)")
        ax.legend(loc="upper right", fontsize=7)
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
