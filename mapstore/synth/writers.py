"""What a synthetic world writes: GPX, NMEA, truth GeoJSON, and the video.
"""

import csv
import json
from pathlib import Path

import gpxpy.gpx
from pynmeagps import GET, NMEAMessage

from mapstore.taxonomy import SIGN_COLORS


def write_gpx(track, path):
    gpx = gpxpy.gpx.GPX()
    gpx.creator = "mapstore synth"
    trk = gpxpy.gpx.GPXTrack(name="drive")
    seg = gpxpy.gpx.GPXTrackSegment()
    for t, lon, lat, h in zip(track["time"], track["lon"], track["lat"], track["h"]):
        seg.points.append(gpxpy.gpx.GPXTrackPoint(latitude=round(float(lat), 8), longitude=round(float(lon), 8),
                                                  elevation=round(float(h), 2), time=t))
    trk.segments.append(seg)
    gpx.tracks.append(trk)
    Path(path).write_text(gpx.to_xml(version="1.1"), encoding="utf-8")


def write_nmea(track, path, geoid_sep=40.0):
    lines = []
    for t, lon, lat, h, spd, cog in zip(track["time"], track["lon"], track["lat"], track["h"],
                                          track["speed"], track["course"]):
        tm = t.time().replace(tzinfo=None)
        common = dict(lat=float(lat), NS="N" if lat >= 0 else "S", lon=float(lon), EW="E" if lon >= 0 else "W")
        rmc = NMEAMessage("GP", "RMC", GET, time=tm, date=t.date(), status="A", spd=round(float(spd) * 1.943844, 2),
                          cog=round(float(cog), 1), posMode="A", **common)
        gga = NMEAMessage("GP", "GGA", GET, time=tm, quality=1, numSV=9, HDOP=0.9, alt=round(float(h) - geoid_sep, 2),
                          altUnit="M", sep=geoid_sep, sepUnit="M", **common)
        lines += [rmc.serialize(), gga.serialize()]
    Path(path).write_bytes(b"".join(lines))


def signs_geojson(signs, frame):
    feats = []
    for c in signs:
        lon, lat, h = frame.to_wgs84(c["e"], c["n"], c["z"])
        feats.append({"type": "Feature", "id": c["id"],
                      "geometry": {"type": "Point", "coordinates": [float(lon), float(lat), float(h)]},
                      "properties": {"sign_class": c["sign_class"], "color": SIGN_COLORS[c["sign_class"]],
                                     "height_above_ground": round(c["z"], 3)}})
    return {"type": "FeatureCollection", "features": feats}


def changes_geojson(changes, frame):
    feats = []
    for i, ch in enumerate(changes, 1):
        lon, lat, h = frame.to_wgs84(ch["e"], ch["n"], ch["z"])
        props = {"change_type": ch["change_type"], "sign_class": ch["sign_class"]}
        if "day" in ch:   # a fleet world's changes start on given days
            props["day"] = ch["day"]
        if "old_class" in ch:
            props["old_class"] = ch["old_class"]
        if "from_e" in ch:
            flon, flat, _ = frame.to_wgs84(ch["from_e"], ch["from_n"], ch["z"])
            props["from_lon"], props["from_lat"] = float(flon), float(flat)
        feats.append({"type": "Feature", "id": i,
                      "geometry": {"type": "Point", "coordinates": [float(lon), float(lat), float(h)]},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats}


def open_video(path, width, height, fps, start):
    import av

    out = av.open(str(path), "w")
    # the container's creation time is how ingest learns when the video started, as for a real dashcam
    out.metadata["creation_time"] = start.strftime("%Y-%m-%dT%H:%M:%S.000000Z")
    stream = out.add_stream("libx264", rate=int(fps))
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    # x264's macroblock-tree pass reads memory it never wrote (its output changed from run to run for the same
    # frames, by tens of grey levels, until mbtree or asm was turned off): without it a world is the same each
    # time. Without it crf 24 also blurs a small world's signs more than mbtree did; crf 20 is nearer the
    # bitrate dashcams record at
    stream.options = {"crf": "20", "preset": "medium", "x264-params": "mbtree=0"}
    return out, stream


IN_SIGHT = 0.5   # the share of a sign plate in sight that makes its truth box one a detector should find


def in_sight(box):
    """Whether a truth box (one row of ``boxes_<drive>.json``) shows its sign: at least IN_SIGHT of the
    plate not hidden behind something nearer. Boxes of worlds written before ``visible`` existed count."""
    return box.get("visible", 1.0) >= IN_SIGHT


def boxes_in_sight(path):
    """{frame: [box, ...]} of a ``boxes_<drive>.json``: the boxes of the signs :func:`in_sight` (a hidden
    sign's box is the facade in front of it, not a sign)."""
    by_frame = {}
    for b in json.loads(Path(path).read_text()):
        if in_sight(b):
            by_frame.setdefault(b["frame"], []).append(b["box"])
    return by_frame


def write_day_truth(truth_dir, day, poses_rows, boxes, signs):
    """One day's truth: ``poses_dayN.csv`` (time, lat, lon, height, qw, qx, qy, qz), ``boxes_dayN.json``
    (every sign's box in every frame) and ``signs_dayN.geojson``."""
    with open(truth_dir / f"poses_day{day}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "lat", "lon", "height", "qw", "qx", "qy", "qz"])
        w.writerows(poses_rows)
    (truth_dir / f"boxes_day{day}.json").write_text(json.dumps(boxes))
    (truth_dir / f"signs_day{day}.geojson").write_text(json.dumps(signs, indent=1))
