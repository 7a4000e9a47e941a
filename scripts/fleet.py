"""A fleet world end to end: the map from day 1, every later drive through `mapstore update`, the map
judged after each day (issue 16's fleet figures).

    mapstore synth W --vehicles 3 --days 10 --drives-per-day 2 --change-days 3,6 --width 640 --height 360
    python scripts/fleet.py W OUT [--min-vehicles 2] [--min-days 2] [--engine local|dask] [--georegister-daily]

Prints the day table of `mapstore evaluate` (permanent-change F1, pending changes, semantic median
error, wrong permanent removals) and each change's latency; writes OUT/map.gpkg, OUT/fleet.json and
OUT/fleet.png. The stages never read the truth; the evaluation reads it after them.
"""

import argparse
import json
import time
from pathlib import Path

from mapstore.evaluation import fleet as fleet_eval
from mapstore.stages import build_map, detect, georegister, ingest, reconstruct, train_localizer, update
from mapstore.store.store import Store


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("world", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--min-vehicles", type=int, default=2)
    ap.add_argument("--min-days", type=int, default=2)
    ap.add_argument("--engine", default="local", choices=["local", "dask"])
    ap.add_argument("--georegister-daily", action="store_true",
                    help="after each day's drives, georegister --with-map with them")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "map.gpkg"
    t0 = time.time()
    times = []
    with (Store.open(path, write=True) if path.exists() else Store.create(path)) as s:
        if not s.count("semantic_signs"):
            d1 = args.world / "day1"
            ingest.run(s, d1 / "video.mp4", "day1", "v1", gps=d1 / "track.gpx")
            r = reconstruct.run(s, ["day1"])
            print(f"reconstruct day1: {r['frames_registered']}/{r['frames_total']} frames", flush=True)
            detect.run(s, "day1")
            m = build_map.run(s)
            train_localizer.run(s, epochs=20)
            print(f"build-map: {m['signs']} signs; {time.time() - t0:.0f} s", flush=True)
        last = [time.time()]

        def said(row, reports):
            dc = reports["detect-changes"]
            ev = ", ".join(f"{n} {k}" for k, n in sorted((dc.get("events") or {}).items())) or "no changes"
            pr = reports["promote"]
            times.append(time.time() - last[0])
            last[0] = time.time()
            print(f"{row['drive']} ({row['date']}): {dc.get('confirmed', '-')} confirmed, {ev}; promoted "
                  f"{pr.get('promoted', '-')}; {times[-1]:.0f} s", flush=True)

        if not args.georegister_daily:
            options = update.UpdateOptions(min_vehicles=args.min_vehicles, min_days=args.min_days)
            update.run_manifest(s, args.world / "fleet.csv", options, engine=args.engine, on_drive=said)
        else:   # each day's drives, then georegister --with-map with them (the map moves with the model)
            rows = update.read_manifest(args.world / "fleet.csv")
            for day in sorted({r["date"] for r in rows}):
                todo = [r for r in rows if r["date"] == day]
                for r in todo:
                    options = update.UpdateOptions(min_vehicles=args.min_vehicles, min_days=args.min_days)
                    said(r, update.run(s, update.Drive.of_row(r), options))
                g = georegister.run(s, [r["drive"] for r in todo], with_map=True)
                print(f"georegister {day}: moved the map by {g['correction_enu_m']} m, turned it "
                      f"{g.get('correction_heading_deg', 0):+.3f} degrees (fit to {g['drives_used']} drives)",
                      flush=True)
        h = fleet_eval.history(s, args.world)
    print(fleet_eval.to_text(h))
    fleet_eval.plot(h, args.out / "fleet.png")
    h["seconds_per_drive"] = times
    (args.out / "fleet.json").write_text(json.dumps(h, indent=1, default=float))
    print(f"picture: {args.out / 'fleet.png'}; {time.time() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
