"""What changed since a version: the store's diff in text, JSON and GeoJSON.

GeoJSON feature ids follow kart's convention so a consumer can tell the kind
of change from the id alone: ``layer:feature:42:I`` (inserted), ``...:D``
(deleted), ``...:U-`` and ``...:U+`` (the old and new state of an update).
"""

import json
import math

import shapely
from pyproj import Geod

from mapstore.store.blobs import json_default

_GEOD = Geod(ellps="WGS84")


def diff(store, since, layer=None, until=None):
    """Resolve ``since`` (version id or ISO date) and return (since_id, until_id, {layer: LayerDiff})."""
    since_id = store.resolve_version(since)
    until_id = store.head() if until is None else store.resolve_version(until)
    layers = [store.layer(layer).name] if layer else None
    return since_id, until_id, store.diff(since_id, until_id, layers)


def _clean(v):
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, (bytes, bytearray, memoryview)):
        return {"bytes": len(v)}  # model blobs: their size, not their contents
    return v


def _properties(row):
    return {k: _clean(v) for k, v in row.items() if k not in ("geometry", "feature_id")}


def _geometry(row):
    g = row.get("geometry")
    return None if g is None else shapely.geometry.mapping(g)


def geojson_feature(row, fid):
    return {"type": "Feature", "id": fid, "geometry": _geometry(row), "properties": _properties(row)}


def to_json(since_id, until_id, diffs):
    """A JSON-ready dict: per layer the added, removed and modified features."""
    layers = {}
    for name, d in diffs.items():
        if not len(d):
            continue
        layers[name] = {
            "added": [geojson_feature(r, r["feature_id"]) for r in d.added],
            "removed": [geojson_feature(r, r["feature_id"]) for r in d.removed],
            "modified": [
                {"feature_id": o["feature_id"], "old": geojson_feature(o, o["feature_id"]),
                 "new": geojson_feature(n, n["feature_id"])}
                for o, n in d.modified
            ],
        }
    return {"since": since_id, "until": until_id, "layers": layers}


def to_geojson(since_id, until_id, diffs):
    """One RFC 7946 FeatureCollection of every change, with kart-style ids."""
    features = []
    for name, d in diffs.items():
        for r in d.added:
            features.append(geojson_feature(r, f"{name}:feature:{r['feature_id']}:I"))
        for r in d.removed:
            features.append(geojson_feature(r, f"{name}:feature:{r['feature_id']}:D"))
        for o, n in d.modified:
            features.append(geojson_feature(o, f"{name}:feature:{o['feature_id']}:U-"))
            features.append(geojson_feature(n, f"{name}:feature:{n['feature_id']}:U+"))
    return {"type": "FeatureCollection", "features": features}


def _short(row):
    keys = [k for k in ("sign_class", "change_type", "status", "drive", "image", "time") if row.get(k) is not None]
    parts = [f"{k}={row[k]}" for k in keys[:3]]
    g = row.get("geometry")
    if g is not None and not g.is_empty:
        c = g.centroid
        parts.append(f"({c.x:.6f}, {c.y:.6f})")
    return " ".join(parts)


def _moved_m(old, new):
    a, b = old.get("geometry"), new.get("geometry")
    if a is None or b is None or a.is_empty or b.is_empty:
        return None
    a, b = a.centroid, b.centroid
    return _GEOD.inv(a.x, a.y, b.x, b.y)[2]


def to_text(since_id, until_id, diffs, limit=50):
    """Human-readable lines, at most ``limit`` features shown a layer and kind."""
    lines = [f"changes from version {since_id} to {until_id}"]
    total = 0
    for name, d in diffs.items():
        if not len(d):
            continue
        total += len(d)
        lines.append(f"{name}: {len(d.added)} added, {len(d.removed)} removed, {len(d.modified)} modified")
        for sign, rows in (("+", d.added), ("-", d.removed)):
            for r in rows[:limit]:
                lines.append(f"  {sign} {r['feature_id']} {_short(r)}")
            if len(rows) > limit:
                lines.append(f"  {sign} ... and {len(rows) - limit} more")
        for o, n in d.modified[:limit]:
            changed = [k for k in n if k != "geometry" and n[k] != o.get(k)]
            desc = ", ".join(f"{k}: {o.get(k)} -> {n[k]}" for k in changed[:4])
            moved = _moved_m(o, n)
            if moved is not None and moved > 0:
                desc = (desc + ", " if desc else "") + f"moved {moved:.2f} m"
            lines.append(f"  ~ {n['feature_id']} {desc}")
        if len(d.modified) > limit:
            lines.append(f"  ~ ... and {len(d.modified) - limit} more")
    if total == 0:
        lines.append("no changes")
    return "\n".join(lines)


def dumps(obj):
    """JSON text with NaN written as null (RFC 8259 has no NaN)."""
    return json.dumps(obj, indent=1, default=json_default, allow_nan=False)
