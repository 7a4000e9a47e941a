"""The only reader of a synthetic world's ``truth/``: signs, poses, boxes and changes.
"""

import csv
import json
from collections import defaultdict
from pathlib import Path

from mapstore.errors import BadInput
from mapstore.synth.writers import in_sight


def read_signs(path):
    """The true signs of a ``signs_dayN.geojson`` that ``signs_geojson`` wrote (evaluation only):
    dicts of id, sign_class, lon, lat, h."""
    feats = json.loads(Path(path).read_text())["features"]
    return [dict(id=f.get("id"), sign_class=f["properties"]["sign_class"], lon=f["geometry"]["coordinates"][0],
                 lat=f["geometry"]["coordinates"][1], h=(list(f["geometry"]["coordinates"]) + [0.0])[2])
            for f in feats]


def poses(world, drive):
    """The true camera poses of one day (``poses_<drive>.csv``): dicts of time, lat, lon, height, qw, qx, qy, qz
    (strings, as written); [] when the world has none for that drive."""
    for p in (Path(world) / "truth" / f"poses_{drive}.csv", Path(world) / f"poses_{drive}.csv"):
        if p.exists():
            with open(p) as f:
                return list(csv.DictReader(f))
    return []


def all_poses(world):
    """Every day's true poses of a world, by frame time: {time: row} (see :func:`poses`)."""
    out = {}
    world = Path(world)
    for p in sorted(world.glob("truth/poses_*.csv")) + sorted(world.glob("poses_*.csv")):
        out.update({r["time"]: r for r in poses(world, p.stem[len("poses_"):])})
    return out


def pose_days(world):
    """The drives of a world that have true poses, in order (day1, day2, ...)."""
    return sorted(p.stem[len("poses_"):] for p in Path(world).glob("truth/poses_*.csv"))


def changes(world):
    """The world's true change events: the features of ``truth/changes.geojson`` ([] when it has none)."""
    p = Path(world) / "truth" / "changes.geojson"
    return json.loads(p.read_text())["features"] if p.exists() else []


def has_changes(world):
    return (Path(world) / "truth" / "changes.geojson").exists()


def truth_signs(truth, drives=("day1",)):
    """A synthetic world's true signs for the drives of the map (evaluation only): a GeoJSON file or a world folder."""
    p = Path(truth)
    if p.is_dir():
        for d in list(drives) + ["day1"]:
            for cand in (p / "truth" / f"signs_{d}.geojson", p / f"signs_{d}.geojson"):
                if cand.exists():
                    p = cand
                    break
            if p.is_file():
                break
    if not p.is_file():
        raise BadInput(f"no truth signs in {truth}: give a GeoJSON of signs or a world folder with "
                       "truth/signs_day1.geojson")
    return read_signs(p)


def signs_in_view(truth, drive, max_distance=40.0, min_px=10, min_frames=3):
    """A synthetic world's true signs that the drive's camera saw (evaluation only).

    In view: at least ``min_frames`` frames with a box of ``min_px`` or more, within ``max_distance``, and
    the plate mostly in sight (not behind a facade, a tree or a truck).
    """
    truth = Path(truth)
    signs_file = truth / "truth" / f"signs_{drive}.geojson"
    boxes_file = truth / "truth" / f"boxes_{drive}.json"
    if not signs_file.exists():
        return None
    signs = read_signs(signs_file)
    in_view = None
    if boxes_file.exists():
        seen = defaultdict(int)
        for b in json.loads(boxes_file.read_text()):
            if b["box"][2] - b["box"][0] >= min_px and b["distance_m"] <= max_distance and in_sight(b):
                seen[b["sign_id"]] += 1
        in_view = {i for i, c in seen.items() if c >= min_frames}
    return [t for t in signs if in_view is None or t["id"] in in_view]
