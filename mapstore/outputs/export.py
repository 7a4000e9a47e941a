"""Export a layer, at any version, for map vendors and other tools: GeoJSON, or any GDAL vector format.

GeoJSON is written by mapstore itself (RFC 7946, the stable ``feature_id`` as
the feature id, heights kept). The other formats go through GDAL (pyogrio):
GeoPackage, FlatGeobuf, Shapefile, CSV (geometry as WKT) and KML. A diff
between versions exports as a GeoPackage with an ``_inserted``, ``_updated``
and ``_deleted`` layer for each layer that changed. Every file is written
beside its target and moved into place, so a failed export leaves no half file.
"""

import os
import shutil
import tempfile
from pathlib import Path

import geopandas as gpd
import pandas as pd
import pyogrio

from mapstore.errors import BadInput, StoreExists
from mapstore.outputs import mapillary, webmap
from mapstore.outputs.diff import dumps, geojson_feature

# GDAL's driver of each format mapstore writes; the short names are their usual file extensions
DRIVERS = {"geojson": "GeoJSON", "gpkg": "GPKG", "fgb": "FlatGeobuf", "shp": "ESRI Shapefile", "csv": "CSV",
           "kml": "KML"}
# formats of the map itself (the semantic layer) in another community's convention
MAP_FORMATS = ("mapillary-json", "osc", "html")
FORMATS = tuple(DRIVERS) + MAP_FORMATS
# a layer-creation option a driver needs for mapstore's layers
_LAYER_OPTIONS = {"CSV": {"GEOMETRY": "AS_WKT"}, "ESRI Shapefile": {"ENCODING": "UTF-8"}}
# formats that hold several layers in one file (a diff's inserted/updated/deleted)
MULTI_LAYER = ("gpkg",)


def format_name(fmt):
    """The short name of ``fmt``, given as a short name or as GDAL's driver name (any case)."""
    f = str(fmt).strip().lower()
    if f in MAP_FORMATS:
        return f
    for short, driver in DRIVERS.items():
        if f in (short, driver.lower()):
            return short
    raise BadInput(f"unknown format {fmt!r}; use one of: {', '.join(FORMATS)} (or GDAL's names: "
                   f"{', '.join(DRIVERS.values())})")


def export(store, layer, out_path, fmt="geojson", at=None, overwrite=False):
    """Write ``layer`` as it was at version ``at`` (current by default) to ``out_path`` in ``fmt``.

    Returns the number of features written.
    """
    fmt = format_name(fmt)
    if fmt in MAP_FORMATS:
        if layer not in (None, "semantic_signs"):
            raise BadInput(f"{fmt} writes the map's signs (semantic_signs), not {layer}")
        if fmt == "osc":
            raise BadInput("osc writes the map's changes since a version: mapstore export MAP --format osc "
                           "--since VERSION [--country DE] -o FILE.osc")
        if fmt == "html":
            return _web_map(store, Path(out_path), at, overwrite)
        return mapillary.export(store, out_path, at=at, overwrite=overwrite)
    if layer is None:
        raise BadInput(f"name the layer to export as {fmt} with --layer")
    lay = store.layer(layer)
    at_id = None if at is None else store.resolve_version(at)
    out_path = Path(out_path)
    _refuse_overwrite(out_path, overwrite)
    if fmt == "geojson":
        rows = store.rows(lay.name, at=at_id)
        doc = {"type": "FeatureCollection", "name": lay.name,
               "features": [geojson_feature(r, int(r["feature_id"])) for r in rows]}
        _atomic_text(out_path, dumps(doc))
        return len(rows)
    df = store.read(lay.name, at=at_id)
    if lay.geometry is None and fmt not in ("gpkg", "csv"):
        raise BadInput(f"{lay.name} is a table without geometry; export it as gpkg or csv")
    with _staged(out_path) as tmp:
        _write(df, tmp, fmt, lay.name)
    return len(df)


def export_diff(diffs, out_path, fmt="gpkg", overwrite=False):
    """Write a diff (:func:`mapstore.outputs.diff.diff`) as layers ``<layer>_inserted``, ``<layer>_updated``
    (the new state of each updated feature) and ``<layer>_deleted`` (its last state). Returns the layers written."""
    fmt = format_name(fmt)
    if fmt not in MULTI_LAYER:
        raise BadInput(f"a diff has several layers; write it as {' or '.join(MULTI_LAYER)} or geojson")
    out_path = Path(out_path)
    _refuse_overwrite(out_path, overwrite)
    written = []
    with _staged(out_path) as tmp:
        for name, d in diffs.items():
            for part, rows in (("inserted", d.added), ("updated", [n for _, n in d.modified]),
                               ("deleted", d.removed)):
                if rows:
                    _write(_frame(rows), tmp, fmt, f"{name}_{part}", append=bool(written))
                    written.append(f"{name}_{part}")
        if not written:
            raise BadInput("nothing changed in that range of versions; there is no diff to write")
    return written


def _web_map(store, out_path, at, overwrite):
    """The offline Leaflet map of the current store (the demo's ``map.html``); returns its sign count."""
    if at is not None:
        raise BadInput("--format html draws the current map; leave out --at")
    if not len(store.rows("geometric_cameras")):
        raise BadInput("the store has no geometric layer yet: run mapstore reconstruct on a first drive")
    _refuse_overwrite(out_path, overwrite)
    with _staged(out_path) as tmp:
        webmap.web_map(store, tmp)
    return len(store.rows("semantic_signs"))


def _frame(rows):
    df = pd.DataFrame.from_records(list(rows))
    if "geometry" in df.columns:
        return gpd.GeoDataFrame(df, geometry="geometry", crs="EPSG:4326")
    return df


def _write(df, path, fmt, layer_name, append=False):
    driver = DRIVERS[fmt]
    # BLOB columns (model bytes, probability maps) have no place in these formats: their size is kept
    for c in list(df.columns):
        if c != "geometry" and df[c].map(lambda v: isinstance(v, (bytes, bytearray, memoryview))).any():
            df[f"{c}_bytes"] = df[c].map(lambda v: len(v) if v is not None else None)
            df = df.drop(columns=[c])
    geometry = "geometry" in df.columns
    if geometry and not isinstance(df, gpd.GeoDataFrame):
        df = gpd.GeoDataFrame(df, geometry="geometry", crs="EPSG:4326")
    kw = dict(driver=driver, layer=layer_name, append=append, layer_options=_LAYER_OPTIONS.get(driver))
    if geometry:
        pyogrio.write_dataframe(df, path, **kw)
    else:
        pyogrio.write_dataframe(pd.DataFrame(df), path, **kw)


def _refuse_overwrite(out_path, overwrite):
    if out_path.exists() and not overwrite:
        raise StoreExists(f"{out_path} exists; pass --overwrite to replace it")


# the format a file's name asks for, when --format is not given
SUFFIX_FORMATS = {".geojson": "geojson", ".json": "geojson", ".gpkg": "gpkg", ".fgb": "fgb", ".shp": "shp",
                  ".csv": "csv", ".kml": "kml", ".osc": "osc", ".html": "html", ".htm": "html"}


def format_of(out_path):
    """The format the name ``out_path`` asks for (its suffix), or BadInput naming the choices."""
    suffix = Path(out_path).suffix.lower()
    if suffix not in SUFFIX_FORMATS:
        raise BadInput(f"{Path(out_path).name}: no format follows from its suffix; give --format (one of: "
                       f"{', '.join(FORMATS)}) or name the file .geojson, .gpkg, .fgb, .shp, .csv, .kml, .osc or "
                       f".html")
    return SUFFIX_FORMATS[suffix]


def write_text(out_path, text, overwrite=False):
    """``text`` into ``out_path`` at once (never half a file), refusing an existing file unless ``overwrite``."""
    out_path = Path(out_path)
    _refuse_overwrite(out_path, overwrite)
    _atomic_text(out_path, text)


def _atomic_text(out_path, text):
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()


class _staged:
    """A path in a private folder beside ``out_path``; on success its files (a Shapefile is several)
    replace the target's, on failure nothing of them is left."""

    def __init__(self, out_path):
        self.out_path = Path(out_path)

    def __enter__(self):
        self.out_path.parent.mkdir(parents=True, exist_ok=True)
        self.dir = Path(tempfile.mkdtemp(prefix=f".{self.out_path.name}.", dir=self.out_path.parent))
        return self.dir / self.out_path.name

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                stem = self.out_path.stem
                for p in sorted(self.dir.iterdir()):
                    os.replace(p, self.out_path.with_name(stem + p.name[len(stem):]))
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
        return False
