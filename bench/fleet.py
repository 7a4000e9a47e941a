"""Time per drive as a fleet's store grows: detect-changes and promote of drive k, k = 1..N.

    python bench/fleet.py [--drives 100] [--signs 200] [--street-m 2000]

A street of ``--signs`` map signs; every drive passes all of them and observes each with a small
error (simulated observations written as observe writes them: the perception steps' cost does not
depend on the store, the map update's might). Every tenth drive misses a sign and sees one that is
not on the map, so changes, evidence and promotions pile up as on a real fleet. Prints the seconds
of each decade of drives and the ratio of the last decade's mean to the first's: a flat store keeps
it near 1.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from shapely.geometry import Point

from mapstore.geo import LocalFrame
from mapstore.stages import detect_changes, promote
from mapstore.store.store import Store

F = LocalFrame(13.4, 52.5, 40.0)
CLASSES = ["regulatory--stop--g1", "regulatory--yield--g1", "warning--children--g2", "information--parking--g1"]


def _p(e, n, u=2.0):
    lon, lat, h = F.to_wgs84(e, n, u)
    return Point(float(lon), float(lat), float(h))


def street(path, n_signs, length):
    s = Store.create(path)
    north = np.linspace(20, length - 20, n_signs)
    with s.stage("build-map", {}) as w:
        rows = [dict(geometry=_p(4.0, float(n)), sign_class=CLASSES[k % len(CLASSES)], color="red",
                     date_detected="2026-01-01", source="build-map", method="points") for k, n in enumerate(north)]
        ids = w.add("semantic_signs", rows)
        w.add("temporary_signs", [dict(geometry=r["geometry"], sign_class=r["sign_class"], status="confirmed",
                                       semantic_feature_id=i, evidence_count=3, n_vehicles=1, n_days=1)
                                  for r, i in zip(rows, ids)])
    return s, north


def drive(s, k, north, length, rng):
    name, vehicle, day = f"d{k:03d}", f"v{k % 3}", f"2026-02-{1 + k // 2 % 28:02d}"
    with s.stage("ingest", {"drive": name}) as w:
        w.add("drives", [dict(drive=name, vehicle=vehicle, start_time=f"{day}T10:00:00.000Z")])
        w.add("frames", [dict(geometry=_p(0, float(n), 1.4), drive=name, frame_index=j, time=f"{day}T10:00:00.000Z",
                              image=f"x/{j}.jpg", heading_deg=0.0) for j, n in enumerate(np.arange(0, length, 2.0))])
    seen = list(enumerate(north))
    obs = []
    for j, n in seen:
        if k % 10 == 0 and j == k // 10 % len(north):
            continue   # a miss
        obs.append((4.0 + rng.normal(0, 0.5), n + rng.normal(0, 0.5), CLASSES[j % len(CLASSES)]))
    if k % 10 == 5:
        obs.append((-4.0, float(north[k // 10 % len(north)]) + 5, "warning--roadworks--g1"))   # not on the map
    with s.stage("observe", {"drive": name, "model": None}) as w:
        w.add("realtime_observations", [dict(geometry=_p(e, n), drive=name, vehicle=vehicle, time=f"{day}T10:00:05Z",
                                             sign_class=c, n_frames=20, method="triangulated", distance_min=2.0,
                                             distance_max=25.0, expected_error_m=0.8) for e, n, c in obs])
    return name


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=100)
    ap.add_argument("--signs", type=int, default=200)
    ap.add_argument("--street-m", type=float, default=2000.0)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    times = []
    with tempfile.TemporaryDirectory() as d:
        s, north = street(Path(d) / "fleet.gpkg", args.signs, args.street_m)
        for k in range(1, args.drives + 1):
            name = drive(s, k, north, args.street_m, rng)
            t = time.perf_counter()
            detect_changes.run(s, name)
            promote.run(s, after_drive=name)
            times.append(time.perf_counter() - t)
            if k % 10 == 0:
                print(f"drives {k - 9:>3}-{k:<3} {np.mean(times[-10:]):6.2f} s a drive  (store: {s.head()} versions, "
                      f"{s.count('changes')} changes, {s.count('sign_observations')} sign observations)", flush=True)
        s.close()
    first, last = float(np.mean(times[:10])), float(np.mean(times[-10:]))
    print(f"result: drives={args.drives} signs={args.signs} first_s={first:.2f} last_s={last:.2f} "
          f"growth={last / first:.2f}")


if __name__ == "__main__":
    main()
