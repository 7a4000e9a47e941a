"""``mapstore synth --vehicles V``: a fleet's drives over many days, with changes on given days.

Layout (beside a two-day world's ``day1/``, which stays the first drive, the one the map is built from)::

    day1/video.mp4, track.gpx, track.nmea    the reference drive (vehicle v1, day 1)
    drives/dDD-vK/video.mp4, track.gpx       every later drive: day DD, vehicle K
    fleet.csv                                the later drives as a ``mapstore update --manifest``
    truth/fleet.json                         drives (day, vehicle, camera), changes, occlusions, knock-downs
    truth/signs_dayN.geojson                 the signs standing on day N
    truth/changes.geojson                    every change, with the day it starts (``day``)
    truth/poses_<drive>.csv, boxes_<drive>.json

Each vehicle has its own camera (focal, mount pitch, yaw and height, colour) and each drive its own
speed, time of day and GPS error. On each of ``change_days`` the street changes as a two-day world's
second day does (two signs removed, two added, one replaced, one moved). ``occlusions``: drives where a
parked truck stands in front of a sign that has not changed (the sign is there, the drive cannot see
it). ``knockdown``: a sign missing on one day and put back the next.
"""

import csv
import datetime as dt
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapstore.errors import BadInput
from mapstore.synth.drive import DayConfig, day_configs, drive_poses, gps_track
from mapstore.synth.scene import (
    LANE_OFFSET,
    ROAD_HALF_WIDTH,
    ROUTES,
    make_changes,
    pole_quads,
    sign_quads,
    tangent,
    vertical_quad,
)
from mapstore.synth.textures import solid_texture
from mapstore.synth.world import Camera, Street, render_drive, street
from mapstore.synth.writers import changes_geojson, signs_geojson, write_gpx, write_nmea
from mapstore.taxonomy import SEG_CLASSES

TRUCK_LENGTH_M, TRUCK_HEIGHT_M = 10.0, 3.4


def drive_name(day, vehicle):
    return f"d{day:02d}-v{vehicle}"


@dataclass(frozen=True)
class FleetPlan:
    """Who drives when: ``days`` (day 1 builds the map), ``vehicles``, ``drives_per_day`` after day 1, the
    days the street changes (``change_days``), the drives that pass a truck parked in front of a sign
    (``occlusions``), and whether a sign is knocked down for a day (``knockdown``)."""

    days: int = 10
    vehicles: int = 3
    drives_per_day: int = 2
    change_days: tuple = (3, 6)
    occlusions: int = 1
    knockdown: bool = True


@dataclass(frozen=True)
class Video:
    """Every drive's video: frame size, frames a second, and every ``labels_every``-th class map (0: none)."""

    width: int = 640
    height: int = 360
    fps: float = 10
    labels_every: int = 0


def fleet(outdir, seed=0, length_m=300.0, plan=FleetPlan(), video=Video(), route="loop", progress=None,
          overwrite=False):
    """Write a fleet world (layout in the module docstring). Returns ``truth/fleet.json``'s dict."""
    days, vehicles, drives_per_day, change_days = plan.days, plan.vehicles, plan.drives_per_day, plan.change_days
    occlusions, knockdown = plan.occlusions, plan.knockdown
    width, height, fps, labels_every = video.width, video.height, video.fps, video.labels_every
    outdir = Path(outdir)
    if outdir.exists() and any(outdir.iterdir()) and not overwrite:
        raise BadInput(f"{outdir} exists and is not empty; choose another folder or pass --overwrite")
    change_days = sorted({int(d) for d in change_days})
    if days < 2:
        raise BadInput("a fleet needs --days of at least 2 (day 1 builds the map)")
    if vehicles < 1 or not 1 <= drives_per_day <= vehicles:
        raise BadInput("--drives-per-day must be between 1 and --vehicles")
    if any(not 2 <= d <= days for d in change_days):
        raise BadInput(f"--change-days must lie between 2 and {days}")
    if route not in ROUTES:
        raise BadInput(f"unknown --route {route!r}; use one of: {', '.join(ROUTES)}")
    rng = np.random.default_rng([seed, 7])
    frame, xy, s, scene, first = street(rng, seed, length_m, route)
    signs = {1: first}
    changes = []
    for d in range(2, days + 1):
        if d in change_days:
            signs[d], ch = make_changes(rng, signs[d - 1], xy, s)
            changes += [dict(c, day=d) for c in ch]
        else:
            signs[d] = [dict(c) for c in signs[d - 1]]
    changed = {(round(c["e"], 1), round(c["n"], 1)) for c in changes} | \
        {(round(c["from_e"], 1), round(c["from_n"], 1)) for c in changes if "from_e" in c}
    steady = [c["id"] for c in signs[1] if all(c["id"] in {x["id"] for x in signs[d]} for d in signs)
              and (round(c["e"], 1), round(c["n"], 1)) not in changed]
    pick = list(rng.permutation(steady))
    cams = day_configs(rng, vehicles, width)          # one camera a vehicle
    plan = [(1, 1)]
    for d in range(2, days + 1):
        first = (d * drives_per_day) % vehicles
        plan += [(d, (first + k) % vehicles + 1) for k in range(drives_per_day)]
    knocked = {}
    if knockdown and pick and days >= 4:
        day = int(rng.integers(2, days - 1))
        knocked = {"sign_id": int(pick.pop()), "day": day}
    occluded = {}
    later = [p for p in plan if p[0] >= 2]
    for _ in range(min(occlusions, len(pick), len(later))):
        d, v = later[int(rng.integers(0, len(later)))]
        occluded[drive_name(d, v)] = int(pick.pop())
    back_tex = scene.add_texture(solid_texture((140, 140, 140), 16, 16))
    pole_tex = scene.add_texture(solid_texture((150, 150, 150)))
    truck_tex = scene.add_texture(solid_texture((40, 60, 150), 16, 16))
    truth = outdir / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    base = dt.datetime(2026, 5, 4, 6, 0, 0, tzinfo=dt.UTC)
    drives, totals = [], []
    for d, v in plan:
        cam = cams[v - 1]
        cfg = DayConfig(day=d, start=base + dt.timedelta(days=d - 1, hours=int(rng.integers(0, 12)),
                                                         minutes=int(rng.integers(0, 59))),
                        focal=cam.focal, pitch_deg=cam.pitch_deg, yaw_deg=cam.yaw_deg, cam_height=cam.cam_height,
                        brightness=float(cam.brightness * rng.uniform(0.92, 1.08)), tint=cam.tint,
                        speed=float(rng.uniform(6.0, 8.0)), phase=float(rng.uniform(0, 2 * math.pi)))
        times, C, Rs, _ = drive_poses(xy, s, cfg, fps)
        drives.append((d, v, cfg, times, C, Rs))
        totals.append(len(times))
    total, done = sum(totals), 0
    rows, listing = [], []
    for d, v, cfg, times, C, Rs in drives:
        name = "day1" if (d, v) == (1, 1) else drive_name(d, v)
        standing = [c for c in signs[d] if not (knocked and c["id"] == knocked["sign_id"] and d == knocked["day"])]
        extra = []
        tex_cache = {}
        for c in standing:
            extra += sign_quads(scene, c, tex_cache, back_tex)
            extra += pole_quads(np.array([c["e"], c["n"]]) - np.array(c["facing"]) * 0.08,
                                c["z"] - c["size"] / 2 + 0.05, 0.04, pole_tex)
        if name in occluded:
            extra += _truck(xy, s, next(c for c in standing if c["id"] == occluded[name]), truck_tex)
        K = np.array([[cfg.focal, 0, width / 2], [0, cfg.focal, height / 2], [0, 0, 1.0]])
        where = outdir / ("day1" if name == "day1" else f"drives/{name}")
        where.mkdir(parents=True, exist_ok=True)
        poses_rows, boxes, done = render_drive(outdir, Camera(cfg, times, C, Rs, K, (width, height)),
                                               Street(scene, extra, standing, frame), fps, labels_every, seed,
                                               (done, total, progress), drive=None if name == "day1" else name,
                                               noise_seed=seed * 1000 + d * 10 + v)
        _poses_and_boxes(truth, name, poses_rows, boxes)
        track = gps_track(rng, times, C, frame, cfg.start)
        write_gpx(track, where / "track.gpx")
        if name == "day1":
            write_nmea(track, where / "track.nmea")
        else:
            rows.append(dict(source=f"drives/{name}/video.mp4", gps=f"drives/{name}/track.gpx", drive=name,
                             vehicle=f"v{v}", date=cfg.start.date().isoformat()))
        listing.append(dict(drive=name, day=d, vehicle=f"v{v}", date=cfg.start.date().isoformat(),
                            start_time=cfg.start.isoformat().replace("+00:00", "Z"), frames=len(times),
                            fx=float(cfg.focal), mount_pitch_deg=cfg.pitch_deg, mount_height_m=cfg.cam_height,
                            occluded_sign=occluded.get(name)))
    for d in signs:
        standing = [c for c in signs[d] if not (knocked and c["id"] == knocked["sign_id"] and d == knocked["day"])]
        (truth / f"signs_day{d}.geojson").write_text(json.dumps(signs_geojson(standing, frame), indent=1))
    (truth / "changes.geojson").write_text(json.dumps(changes_geojson(changes, frame), indent=1))
    with open(outdir / "fleet.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["source", "gps", "drive", "vehicle", "date"])
        w.writeheader()
        w.writerows(rows)
    world = dict(seed=seed, length_m=length_m, route=route, route_length_m=float(s[-1]), days=days, fps=fps,
                 width=width, height=height, origin=frame.as_dict(), seg_classes=SEG_CLASSES,
                 labels_every=labels_every, fleet=True, vehicles=vehicles, drives_per_day=drives_per_day,
                 change_days=change_days, cameras={x["drive"]: x for x in listing})
    (outdir / "world.json").write_text(json.dumps(world, indent=1))
    out = dict(drives=listing, change_days=change_days, changes=len(changes), knocked_down=knocked or None,
               occluded={k: v for k, v in occluded.items()})
    (truth / "fleet.json").write_text(json.dumps(out, indent=1))
    return dict(world, **out)


def _truck(xy, s, sign, tex):
    """A parked truck (a box of vertical quads, the segmenter's vehicle class) on the kerb just before
    ``sign``, between the lane and the sign, so a passing car cannot see the sign."""
    k = sign["k"]
    t = tangent(xy)[k]
    nrm = np.array([t[1], -t[0]])
    step = s[1] - s[0]
    a = xy[max(0, k - int(TRUCK_LENGTH_M / step))]
    b = xy[min(len(xy) - 1, k + int(1.0 / step))]
    lat0, lat1 = LANE_OFFSET + 1.1, ROAD_HALF_WIDTH + 0.3
    corners = [a + nrm * lat0, b + nrm * lat0, b + nrm * lat1, a + nrm * lat1]
    quads = []
    for p, q in zip(corners, corners[1:] + corners[:1]):
        quads.append(vertical_quad(p, q, 0.3, TRUCK_HEIGHT_M, tex, "vehicle"))
    return quads


def _poses_and_boxes(truth, name, poses_rows, boxes):
    with open(truth / f"poses_{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "lat", "lon", "height", "qw", "qx", "qy", "qz"])
        w.writerows(poses_rows)
    (truth / f"boxes_{name}.json").write_text(json.dumps(boxes))
