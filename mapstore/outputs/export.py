"""Export a layer, at any version, for map vendors and other tools.
"""

import os
from pathlib import Path

from mapstore.errors import BadInput, StoreExists
from mapstore.outputs.diff import dumps, geojson_feature

FORMATS = ("geojson",)


def export(store, layer, out_path, fmt="geojson", at=None, overwrite=False):
    """Write ``layer`` as it was at version ``at`` (current by default) to ``out_path``.

    GeoJSON follows RFC 7946: WGS84 lon, lat (and height where the layer has
    one), the feature's stable ``feature_id`` as the feature id, properties
    named as the layer's columns. Returns the number of features written.
    """
    if fmt not in FORMATS:
        raise BadInput(f"unknown format {fmt!r}; use one of: {', '.join(FORMATS)}")
    lay = store.layer(layer)
    at_id = None if at is None else store.resolve_version(at)
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        raise StoreExists(f"{out_path} exists; pass --overwrite to replace it")
    rows = store.rows(lay.name, at=at_id)
    doc = {
        "type": "FeatureCollection",
        "name": lay.name,
        "features": [geojson_feature(r, int(r["feature_id"])) for r in rows],
    }
    # write beside the target and rename, so a failed export never leaves half a file
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(dumps(doc), encoding="utf-8")
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(rows)
