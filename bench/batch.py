"""A night's batch on Dask worker processes: drives an hour with 1 worker and with 2, and the writer's share.

    python bench/batch.py [--workers 1,2] [--drives 8] [--width 1280 --height 720] [--length-m 100]

A fleet world (``mapstore synth --vehicles``): day 1 builds the map once (``update``, kept in ``--out``
for the next run), then its later drives go through ``update --manifest --engine dask`` on a local
cluster of N single-threaded worker processes, for each N of ``--workers``, each on a fresh copy of the
mapped store. Prints each run's wall time, drives an hour, the speedup over the first N, every
worker's peak resident memory (from the tasks' own reports) and the writer's seconds a drive (its
commits, detect-changes and promote: the serial part), then the nodes a fleet would need. Run it
alone: on shared cores every number is larger.
Ends with ``result: speedup=X drives_per_hour_1=A drives_per_hour_2=B worker_peak_mb=M``.
"""

import argparse
import contextlib
import functools
import json
import math
import os
import shutil
import time
from pathlib import Path

from drive import video_seconds  # bench/drive.py, beside this script

from mapstore.stages import update
from mapstore.store.store import Store
from mapstore.synth.fleet import FleetPlan, Video, fleet

FLEET_DRIVES, FLEET_DRIVE_S, NIGHT_H = 1000, 600.0, 8.0   # the estimate's fleet: 1,000 ten-minute drives in 8 hours


class WriterClock:
    """Seconds the writer spends on each drive: wraps the writer's two calls (its versions of the perceived
    steps, and ``update.run`` of detect-changes with promote) while a run is measured."""

    def __init__(self):
        self.seconds = 0.0

    @contextlib.contextmanager
    def installed(self):
        saved = update._write_perceived, update.run

        def timed(fn):
            @functools.wraps(fn)
            def call(*a, **k):
                t = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    self.seconds += time.perf_counter() - t
            return call

        update._write_perceived, update.run = timed(saved[0]), timed(saved[1])
        try:
            yield self
        finally:
            update._write_perceived, update.run = saved


def world_and_map(out, a):
    """The fleet world and its mapped store (day 1 through update), made once for these options."""
    key = dict(seed=a.seed, length_m=a.length_m, width=a.width, height=a.height, drives=a.drives)
    stamp = out / "made.json"
    world, mapped = out / "world", out / "mapped" / "map.gpkg"
    if stamp.exists() and json.loads(stamp.read_text()) == key and mapped.exists():
        return world, mapped
    shutil.rmtree(out, ignore_errors=True)
    days = 1 + math.ceil(a.drives / 2)
    t = time.perf_counter()
    fleet(world, seed=a.seed, length_m=a.length_m, video=Video(width=a.width, height=a.height, fps=10),
          plan=FleetPlan(days=days, vehicles=2, drives_per_day=2, change_days=(3,), occlusions=0, knockdown=False))
    print(f"fleet world: {a.drives} later drives of {a.width}x{a.height}, {time.perf_counter() - t:.0f} s")
    mapped.parent.mkdir(parents=True)
    t = time.perf_counter()
    with Store.create(mapped) as s:
        update.run(s, update.Drive(world / "day1" / "video.mp4", "day1", "vehicle-0", gps=world / "day1" / "track.gpx"),
                   update.UpdateOptions(localizer_epochs=a.localizer_epochs))
    print(f"the map from day 1: {time.perf_counter() - t:.0f} s")
    stamp.write_text(json.dumps(key))
    return world, mapped


def manifest_of(world, n, path):
    """The first ``n`` rows of the world's fleet.csv, with absolute paths."""
    rows = update.read_manifest(world / "fleet.csv")[:n]
    lines = ["source,gps,drive,vehicle,date,fps"]
    lines += [",".join([str(Path(r["source"]).resolve()), str(Path(r["gps"]).resolve()), r["drive"], r["vehicle"],
                        r["date"] or "", f"{r['fps']:g}"]) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--drives", type=int, default=8)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--length-m", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=46)
    ap.add_argument("--localizer-epochs", type=int, default=12)
    ap.add_argument("--out", default="out/bench-batch")
    a = ap.parse_args()
    counts = [int(x) for x in a.workers.split(",")]
    out = Path(a.out)
    print(f"bench/batch.py: {os.cpu_count()} cores, workers {counts}, {a.drives} drives")
    world, mapped = world_and_map(out, a)
    rows = manifest_of(world, a.drives, out / "night.csv")
    video_s = sum(video_seconds(r["source"]) for r in rows)
    runs = []
    for n in counts:
        store = out / f"run{n}" / "map.gpkg"
        shutil.rmtree(store.parent, ignore_errors=True)
        store.parent.mkdir(parents=True)
        shutil.copy(mapped, store)
        shutil.copytree(mapped.with_name("map_frames"), store.with_name("map_frames"))
        clock = WriterClock()
        with Store.open(store, write=True) as s, clock.installed():
            t = time.perf_counter()
            done = update.run_manifest(s, out / "night.csv", engine="dask", workers=n)
            wall = time.perf_counter() - t
        peaks, task_s = {}, 0.0
        for _, rep in done:
            task_s += rep["observe"]["worker_s"]
            w = rep["observe"]["worker"]
            peaks[w] = max(peaks.get(w, 0.0), rep["observe"]["worker_peak_mb"])
        runs.append(dict(workers=n, wall_s=wall, drives=len(done), per_hour=3600 * len(done) / wall,
                         writer_s=clock.seconds / len(done), task_s=task_s, peak_mb=max(peaks.values()),
                         peaks=peaks))
    base = runs[0]
    print(f"\n{len(rows)} drives, {video_s:.0f} s of {a.width}x{a.height} video in all\n")
    print("| workers | wall s | drives/hour | speedup | writer s/drive | worker peak MB |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in runs:
        print(f"| {r['workers']} | {r['wall_s']:.1f} | {r['per_hour']:.0f} | {r['per_hour'] / base['per_hour']:.2f}x | "
              f"{r['writer_s']:.2f} | {r['peak_mb']:.0f} |")
    # the fleet: the tasks' own seconds and the writer's, a second of video, from the one-worker run
    work_per_video_s = base["task_s"] / video_s
    writer_per_video_s = base["writer_s"] * base["drives"] / video_s
    need = FLEET_DRIVES * FLEET_DRIVE_S * work_per_video_s / (NIGHT_H * 3600)
    writer_h = FLEET_DRIVES * FLEET_DRIVE_S * writer_per_video_s / 3600
    limit = NIGHT_H * 3600 / (FLEET_DRIVE_S * writer_per_video_s)
    print(f"\nfleet estimate: {work_per_video_s:.2f} worker-seconds and {writer_per_video_s:.3f} writer-seconds a "
          f"second of video; {FLEET_DRIVES} drives of {FLEET_DRIVE_S / 60:.0f} min in {NIGHT_H:.0f} h need "
          f"{need:.0f} single-threaded workers, the writer {writer_h:.1f} h; one writer keeps up with "
          f"{limit:.0f} ten-minute drives a night")
    two = next((r for r in runs if r["workers"] == 2), runs[-1])
    print(f"\nresult: speedup={two['per_hour'] / base['per_hour']:.2f} drives_per_hour_1={base['per_hour']:.0f} "
          f"drives_per_hour_2={two['per_hour']:.0f} worker_peak_mb={max(r['peak_mb'] for r in runs):.0f}")


if __name__ == "__main__":
    main()
