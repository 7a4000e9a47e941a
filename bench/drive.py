"""A drive against the speed of its video: the sample world's first and later drive, step by step.

    python bench/drive.py [--world sample_data/world] [--out out/bench-drive] [--localizer-epochs 20]

Runs what a user runs, ``mapstore update`` on a new store with day 1 (ingest, reconstruct, detect,
build-map, train localizer: the map is built from it) and then ``update`` with day 2 (ingest, detect,
observe, detect-changes, promote), in one process. Promote takes one vehicle on one day, as the demo does
(the world has one of each). For every step: wall time, CPU time (this process and the programs it waited
for, such as ffmpeg and ExifTool) and peak memory (this process's resident set, its high-water mark reset
before the step). Each drive's wall time is then divided by its video's duration: 1.0x is a drive done in
the time it took to drive it.

After the timing, outside it, the map is compared with the world's truth (the demo's figures), so a run
that is fast because it found less shows it. Run it alone: on shared cores every number is larger.
Ends with ``result: first_drive_x=A later_drive_x=B``.
"""

import argparse
import contextlib
import json
import os
import resource
import shutil
import time
from pathlib import Path

import cv2

from mapstore.evaluation import report as eval_report
from mapstore.stages import update
from mapstore.store.store import Store


def video_seconds(path):
    cap = cv2.VideoCapture(str(path))
    try:
        return cap.get(cv2.CAP_PROP_FRAME_COUNT) / cap.get(cv2.CAP_PROP_FPS)
    finally:
        cap.release()


def _cpu_s():
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _reset_peak():
    """Reset this process's resident high-water mark (Linux: /proc/self/clear_refs, 5); False where it cannot."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _peak_mb():
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # the whole run's peak, not the step's


class Steps:
    """``around`` for :func:`mapstore.stages.update.run`: records each step's wall, CPU and peak memory."""

    def __init__(self):
        self.rows = []
        self.drive = None

    @contextlib.contextmanager
    def __call__(self, step):
        reset = _reset_peak()
        wall, cpu = time.perf_counter(), _cpu_s()
        yield
        self.rows.append(dict(drive=self.drive, step=step, wall_s=time.perf_counter() - wall, cpu_s=_cpu_s() - cpu,
                              peak_mb=_peak_mb(), peak_of="step" if reset else "run"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="sample_data/world")
    ap.add_argument("--out", default="out/bench-drive")
    ap.add_argument("--localizer-epochs", type=int, default=20, help="as update --localizer-epochs (the demo's 20)")
    a = ap.parse_args()
    world, out = Path(a.world), Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    drives = [update.Drive(world / "day1" / "video.mp4", "day1", "vehicle-1", gps=world / "day1" / "track.gpx"),
              update.Drive(world / "day2" / "video.mp4", "day2", "vehicle-2", gps=world / "day2" / "track.nmea")]
    options = update.UpdateOptions(min_vehicles=1, min_days=1, localizer_epochs=a.localizer_epochs)
    steps = Steps()
    print(f"bench/drive.py: {world}, {os.cpu_count()} cores, torch threads {_torch_threads()}")
    totals, reports = {}, {}
    with Store.create(out / "map.gpkg") as store:
        for d in drives:
            steps.drive = d.drive
            t0 = time.perf_counter()
            reports[d.drive] = update.run(store, d, options, around=steps)
            totals[d.drive] = time.perf_counter() - t0
        r = eval_report.evaluate(store, world)   # after the clock: the stages never see the truth
    video = {d.drive: video_seconds(d.source) for d in drives}
    kind = {"day1": "first", "day2": "later"}
    print("\n| drive | step | wall s | CPU s | CPU/wall | peak MB |\n|---|---|---:|---:|---:|---:|")
    for row in steps.rows:
        print(f"| {row['drive']} | {row['step']} | {row['wall_s']:.1f} | {row['cpu_s']:.1f} | "
              f"{row['cpu_s'] / max(row['wall_s'], 1e-9):.2f} | {row['peak_mb']:.0f} |")
    for name, s in totals.items():
        print(f"| {name} ({kind[name]} drive) | all, {video[name]:.1f} s of video | {s:.1f} | | | |")
    rec = reports["day1"].get("reconstruct") or {}
    if rec.get("timings"):   # reconstruct's own parts
        print("\nreconstruct: " + ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in rec["timings"].items()) +
              f"; {len(rec.get('mapping_attempts', []))} mapping attempt(s), {len(rec.get('chunks', []))} chunk(s), "
              f"{rec.get('frames_total')} key frames of {rec.get('frames_ingested')}")
    print("\n" + eval_report.to_text(r))
    ratios = {name: totals[name] / video[name] for name in totals}
    (out / "bench-drive.json").write_text(json.dumps(dict(steps=steps.rows, totals_s=totals, video_s=video,
                                                          ratios=ratios), indent=1))
    print(f"\nresult: first_drive_x={ratios['day1']:.2f} later_drive_x={ratios['day2']:.2f}")


def _torch_threads():
    import torch
    return torch.get_num_threads()


if __name__ == "__main__":
    main()
