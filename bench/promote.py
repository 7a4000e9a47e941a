"""promote on a store with many pending changes: set-based evidence against per-change scans.

    python bench/promote.py [--n 1000 10000 100000] [--baseline-max 10000]

Builds a store with N pending additions (a pending temporary sign and a cautionary area each) and
their evidence: a third supported by two vehicles on two days (promoted), a third by one drive
(waiting), a third supported once and contradicted once (rejected). Times ``promote`` (one GROUP BY
over the evidence, batched writes) and, up to ``--baseline-max``, the per-change reading that
promote did before (a pandas filter of the evidence and of the temporary signs, and one cautionary
area query, per change; decisions only, no writes), and checks both decide the same.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from shapely.geometry import Point

from mapstore.stages import promote
from mapstore.store.store import Store


def build(path, n, seed=0):
    rng = np.random.default_rng(seed)
    lon, lat = 13.0 + rng.random(n) * 0.3, 52.0 + rng.random(n) * 0.3
    s = Store.create(path)
    with s.stage("bench-changes") as w:
        pts = [Point(float(a), float(b), 40.0) for a, b in zip(lon, lat)]
        cids = w.add("changes", [dict(geometry=p, change_type="added", status="pending",
                                      sign_class="regulatory--stop--g1", drive="d0", vehicle="a", day="2026-01-01",
                                      first_seen="2026-01-01", last_seen="2026-01-01") for p in pts])
        w.add("temporary_signs", [dict(geometry=p, sign_class="regulatory--stop--g1", status="pending_added",
                                       change_feature_id=c, evidence_count=1, n_vehicles=1, n_days=1)
                                  for p, c in zip(pts, cids)])
        w.add("cautionary_areas", [dict(geometry=p.buffer(3e-5), change_feature_id=c, change_type="added",
                                        status="pending", sign_class="regulatory--stop--g1", radius_m=3.0)
                                   for p, c in zip(pts, cids)])
        ev = []
        for k, c in enumerate(cids):
            ev.append(dict(change_feature_id=c, drive="d0", vehicle="a", day="2026-01-01", verdict="supports"))
            if k % 3 == 0:
                ev.append(dict(change_feature_id=c, drive="d1", vehicle="b", day="2026-01-02", verdict="supports"))
            elif k % 3 == 2:
                ev.append(dict(change_feature_id=c, drive="d1", vehicle="b", day="2026-01-02", verdict="contradicts"))
        w.add("change_evidence", ev)
    return s


def per_change(store, min_vehicles=2, min_days=2):
    """The reading promote did before: for each change a pandas filter of the evidence and of the temporary
    signs, and a query of its cautionary area. Returns {change id: decision}."""
    ch = store.read("changes", where="status = 'pending'")
    ev = store.read("change_evidence")
    temp = store.read("temporary_signs")
    out = {}
    for r in ch.itertuples():
        e = ev[ev["change_feature_id"] == r.feature_id]
        sup, con = e[e["verdict"] == "supports"], e[e["verdict"] == "contradicts"]
        temp[temp["change_feature_id"] == r.feature_id]
        store.read("cautionary_areas", where="change_feature_id = ?", args=(int(r.feature_id),))
        if len(con) >= len(sup):
            out[int(r.feature_id)] = "rejected"
        elif sup["vehicle"].nunique() >= min_vehicles and sup["day"].nunique() >= min_days:
            out[int(r.feature_id)] = "permanent"
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10_000, 100_000])
    ap.add_argument("--baseline-max", type=int, default=10_000)
    args = ap.parse_args()
    print(f"{'pending':>8} {'promote s':>10} {'per change ms':>14} {'baseline s':>11} {'ratio':>7}")
    last = {}
    for n in args.n:
        with tempfile.TemporaryDirectory() as d:
            s = build(Path(d) / "p.gpkg", n)
            t_base = None
            if n <= args.baseline_max:
                t = time.perf_counter()
                want = per_change(s)
                t_base = time.perf_counter() - t
            t = time.perf_counter()
            r = promote.run(s)
            t_new = time.perf_counter() - t
            got = {int(c.feature_id): c.status for c in s.read("changes").itertuples() if c.status != "pending"}
            assert r["rejected"] == sum(v == "rejected" for v in got.values()) and r["waiting"] == n - len(got)
            if t_base is not None:
                assert got == want, "the set-based promote decided differently from the per-change reading"
            s.close()
        ratio = f"{t_base / t_new:.1f}x" if t_base else "-"
        print(f"{n:>8} {t_new:>10.2f} {1000 * t_new / n:>14.3f} {t_base if t_base else float('nan'):>11.2f} {ratio:>7}")
        last = dict(pending=n, seconds=round(t_new, 2), ms_per_change=round(1000 * t_new / n, 3),
                    promoted=sum(r["promoted"].values()), rejected=r["rejected"], waiting=r["waiting"])
    print("result: " + " ".join(f"{k}={v}" for k, v in last.items()))


if __name__ == "__main__":
    main()
