"""The map's changes for OpenStreetMap mappers: an osmChange file of traffic-sign nodes.

``export_osc`` writes what changed in ``semantic_signs`` since a version as
osmChange 0.6: added signs in ``<create>``, moved or re-read ones in
``<modify>``, removed ones in ``<delete>``. Each node carries
``traffic_sign=*`` in the OSM wiki's form: the country-prefixed sign number
with ``--country`` (``DE:274[30]`` for a German 30 limit, ``DE:206`` for stop),
else the generic value where one exists (``maxspeed`` with ``maxspeed=30``,
``stop``, ``give_way``); ``direction`` (the degrees the sign faces: towards
the drivers who saw it); ``source=survey`` and ``survey:date``. Signs of a
class with no OSM value known here are left out and counted, never guessed.

Node ids are mapstore's (the negative feature id, the osmChange convention for
objects OSM does not know): a mapper conflates them with OSM's own nodes (in
JOSM, say) before an upload.
"""

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mapstore.errors import BadInput, StoreExists
from mapstore.geo import bearing_deg, distance_m

# German StVO sign numbers (the OSM wiki's DE:traffic_sign table) of the classes mapstore detects
DE = {
    "regulatory--maximum-speed-limit-30--g1": "DE:274[30]",
    "regulatory--maximum-speed-limit-40--g1": "DE:274[40]",
    "regulatory--end-of-maximum-speed-limit-40--g1": "DE:278[40]",
    "regulatory--stop--g1": "DE:206",
    "regulatory--yield--g1": "DE:205",
    "regulatory--no-stopping--g1": "DE:283",
    "regulatory--no-parking--g1": "DE:286",
    "regulatory--no-motor-vehicles--g6": "DE:260",
    "regulatory--roundabout--g1": "DE:215",
    "regulatory--turn-right--g1": "DE:209",
    "regulatory--keep-right--g1": "DE:222",
    "regulatory--shared-path-pedestrians-and-bicycles--g1": "DE:240",
    "information--parking--g1": "DE:314",
    "information--pedestrians-crossing--g1": "DE:350",
    "warning--roadworks--g1": "DE:123",
}
COUNTRIES = {"DE": DE}
# the wiki's values that need no country
GENERIC = {
    "regulatory--maximum-speed-limit-30--g1": {"traffic_sign": "maxspeed", "maxspeed": "30"},
    "regulatory--maximum-speed-limit-40--g1": {"traffic_sign": "maxspeed", "maxspeed": "40"},
    "regulatory--stop--g1": {"traffic_sign": "stop"},
    "regulatory--yield--g1": {"traffic_sign": "give_way"},
}
# a frame of a drive this far before a sign, heading at it, saw its face
FACING_RANGE_M = (3.0, 40.0)
FACING_HALF_ANGLE_DEG = 35.0


def osm_tags(sign_class, country=None):
    """The OSM tags of a sign class (``traffic_sign``, and ``maxspeed`` for a generic speed limit), or None."""
    if country:
        table = COUNTRIES.get(country.upper())
        if table is None:
            raise BadInput(f"no traffic_sign table for --country {country!r}; known: {', '.join(COUNTRIES)} "
                           f"(leave --country out for the generic values)")
        if sign_class in table:
            return {"traffic_sign": table[sign_class]}
    return dict(GENERIC[sign_class]) if sign_class in GENERIC else None


def facing(frames, lon, lat):
    """Degrees (clockwise from north) a sign at lon/lat faces: back along the heading of the nearest frame
    that drove towards it; None when no frame did."""
    if not len(frames):
        return None
    fx, fy = frames.geometry.x.to_numpy(), frames.geometry.y.to_numpy()
    heading = frames["heading_deg"].to_numpy(dtype=float)
    sx, sy = np.full_like(fx, lon), np.full_like(fy, lat)
    d = distance_m(fx, fy, sx, sy)
    to_sign = bearing_deg(fx, fy, sx, sy)
    off = np.abs((to_sign - heading + 180.0) % 360.0 - 180.0)
    ok = (d >= FACING_RANGE_M[0]) & (d <= FACING_RANGE_M[1]) & (off <= FACING_HALF_ANGLE_DEG) & ~np.isnan(heading)
    if not ok.any():
        return None
    k = np.flatnonzero(ok)[np.argmin(d[ok])]
    return int(round((heading[k] + 180.0) % 360.0)) % 360


def export_osc(store, out_path, since, country=None, overwrite=False):
    """Write the semantic layer's changes since version ``since`` as osmChange; returns a dict of counts."""
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        raise StoreExists(f"{out_path} exists; pass --overwrite to replace it")
    if country:
        osm_tags("regulatory--stop--g1", country)   # an unknown country fails before anything is read
    since_id = store.resolve_version(since)
    d = store.diff(since_id, store.head(), ["semantic_signs"])["semantic_signs"]
    frames = store.read("frames")
    seen = {int(r["semantic_feature_id"]): r.get("last_seen") for r in store.rows("temporary_signs")
            if r.get("semantic_feature_id") is not None}
    root = ET.Element("osmChange", version="0.6", generator="mapstore")
    counts = dict(create=0, modify=0, delete=0, unknown_class=0)
    for action, rows in (("create", d.added), ("modify", [n for _, n in d.modified]), ("delete", d.removed)):
        block = None
        for r in rows:
            tags = osm_tags(r["sign_class"], country)
            if tags is None:
                counts["unknown_class"] += 1
                continue
            if block is None:
                block = ET.SubElement(root, action)
            g = r["geometry"]
            node = ET.SubElement(block, "node", id=str(-int(r["feature_id"])), lat=f"{g.y:.7f}", lon=f"{g.x:.7f}")
            if action != "create":
                node.set("version", "1")
            if action == "delete":
                continue
            direction = facing(frames, g.x, g.y)
            if direction is not None:
                tags["direction"] = str(direction)
            tags["source"] = "survey"
            date = seen.get(int(r["feature_id"])) or r.get("date_detected")
            if date:
                tags["survey:date"] = str(date)[:10]
            for k, v in tags.items():
                ET.SubElement(node, "tag", k=k, v=v)
            counts[action] += 1
        if action == "delete" and block is not None:
            counts["delete"] = len(block)
    ET.indent(root)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    try:
        ET.ElementTree(root).write(tmp, encoding="UTF-8", xml_declaration=True)
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    counts.update(since=since_id, until=store.head())
    return counts
