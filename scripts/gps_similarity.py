"""How much of a map's error a GPS can put in its heading and scale (evaluation only: reads the truth).

    python scripts/gps_similarity.py WORLD

For each drive of a synthetic world (day1 and the drives of its fleet.csv), the 2D similarity that takes
the true camera centres onto the drive's GPS at the frame times, as reconstruct's alignment does with a
perfect model: its scale and heading errors, and how far it moves the street beside its offset (median and
most). Then one similarity fitted to every drive's GPS at once, each drive weighing the same, as
georegister does.
"""

import csv
import datetime as dt
import sys
from pathlib import Path

import numpy as np

from mapstore.evaluation import truth as truth_mod
from mapstore.geo import LocalFrame
from mapstore.io.gps import read_gpx, read_nmea
from mapstore.stages.georegister import fit_similarity


def drive_pairs(world, drive, track, frame):
    poses = truth_mod.poses(world, drive)
    ts = np.array([dt.datetime.fromisoformat(r["time"].replace("Z", "+00:00")).timestamp() for r in poses])
    C = np.column_stack(frame.to_local([float(r["lon"]) for r in poses], [float(r["lat"]) for r in poses]))
    tr = read_gpx(track) if track.suffix == ".gpx" else read_nmea(track)
    G = np.column_stack(frame.to_local(np.interp(ts, tr.t, tr.lon), np.interp(ts, tr.t, tr.lat)))
    return C[::10], G[::10]


def shape_displacement(A, t, C):
    d = (C @ A.T + t - C)[:, :2]
    e = np.linalg.norm(d - d.mean(0), axis=1)
    return float(np.median(e)), float(e.max())


def main():
    world = Path(sys.argv[1])
    drives = [("day1", next(p for p in (world / "day1" / "track.gpx", world / "day1" / "track.nmea") if p.exists()))]
    if (world / "fleet.csv").exists():
        drives += [(r["drive"], world / r["gps"]) for r in csv.DictReader(open(world / "fleet.csv"))]
    first = truth_mod.poses(world, "day1")[0]
    frame = LocalFrame(float(first["lon"]), float(first["lat"]))
    pairs = {d: drive_pairs(world, d, track, frame) for d, track in drives}
    for d, (C, G) in pairs.items():
        A, t, _ = fit_similarity({d: (C, G)})
        med, most = shape_displacement(A, t, C)
        print(f"{d}: scale {A[2, 2] - 1:+.4f}, heading {np.degrees(np.arctan2(A[1, 0], A[0, 0])):+.3f} deg; "
              f"the street moved beside the offset {med:.2f} m median, {most:.2f} m most")
    A, t, _ = fit_similarity(pairs)
    med, most = shape_displacement(A, t, pairs["day1"][0])
    print(f"every drive ({len(pairs)}): scale {A[2, 2] - 1:+.4f}, heading "
          f"{np.degrees(np.arctan2(A[1, 0], A[0, 0])):+.3f} "
          f"deg; {med:.2f} m median, {most:.2f} m most")


if __name__ == "__main__":
    main()
