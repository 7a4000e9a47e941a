"""The writer of one version: what a stage adds, removes and updates, inside its transaction."""

import datetime as _dt
import json

import numpy as np
import pandas as pd
import shapely

from mapstore.errors import BadInput
from mapstore.store import folders, gpkg, history, rtree_bulk

VERSION_COLUMNS = ("fid", "feature_id", "v_added", "v_removed")
_BULK_ROWS = 2000  # from this many rows a write fills the R-tree directly


class Writer:
    """Writes of one stage run. Every row written carries this version."""

    def __init__(self, store, version, created=None):
        self.store = store
        self.version = version
        self.created = created
        self.report = {}
        self.touched = set()
        self.swaps = []
        self._conn = store._conn

    def replace_folder(self, tmp, final, trash):
        """At this version's commit, the folder ``tmp`` (filled by the stage) becomes ``final`` beside the
        store; what was there moves to ``trash`` and is deleted once the version is committed. A kill in
        between is finished or undone by the next open (:mod:`mapstore.store.folders`)."""
        self.swaps.append(folders.Swap(str(tmp), str(final), str(trash)))

    def _next_ids(self, lay, n):
        start = history.next_ids(self._conn, lay.name)[1] + 1   # past features' ids are never given again
        return list(range(start, start + n))

    def add(self, layer, data, feature_ids=None):
        """Add features (a DataFrame, GeoDataFrame or list of dicts) and return their feature ids.

        Column names must be attributes of the layer; the geometry goes in
        ``geometry`` (shapely). ``feature_ids`` keeps the identity of features
        that are being rewritten; new ones get the next free ids.
        """
        lay = self.store.layer(layer)
        df = _as_frame(data)
        n = len(df)
        if n == 0:
            return []
        unknown = [c for c in df.columns if c not in lay.columns and c not in ("geometry", "feature_id")]
        if unknown:
            raise BadInput(f"layer {lay.name} has no column(s) {', '.join(map(str, unknown))}")
        if feature_ids is None and "feature_id" in df.columns:
            feature_ids = df["feature_id"].tolist()
        if feature_ids is None:
            feature_ids = self._next_ids(lay, n)
        elif len(feature_ids) != n:
            raise ValueError("feature_ids must have one id a row")
        cols = [c for c in lay.columns if c in df.columns]
        values = [_column_values(df[c]) for c in cols]
        start = history.next_ids(self._conn, lay.name)[0] + 1
        fids = range(start, start + n)
        names = ["fid", "feature_id", "v_added"] + cols
        geoms = None
        if lay.geometry:
            geoms = df["geometry"].to_numpy(dtype=object) if "geometry" in df.columns else np.full(n, None,
                                                                                                   dtype=object)
            values.append(gpkg.encode(geoms, z=lay.has_z))
            names.append(lay.geometry)
        rows = zip(fids, feature_ids, [self.version] * n, *values)
        placeholders = ", ".join("?" * len(names))
        insert = f"INSERT INTO {lay.name} ({', '.join(names)}) VALUES ({placeholders})"
        if lay.geometry and n >= _BULK_ROWS:
            self._bulk_insert(lay, insert, rows, fids, geoms)
        else:
            self._conn.executemany(insert, rows)
        self.touched.add(lay.name)
        return [int(f) for f in feature_ids]

    def _bulk_insert(self, lay, insert, rows, fids, geoms):
        """Insert many rows, filling the R-tree directly instead of through its trigger.

        The spec's insert trigger calls back into Python four times a row; for
        large writes we drop it, insert the index rows from the envelopes we
        already have (packed at once into an empty tree), and recreate it, all
        inside this stage's transaction, so the index holds exactly what the
        trigger would have written.
        """
        # the R-tree's insert trigger, and the edit log's two, which do nothing while a stage writes (their
        # WHEN asks mapstore_writing, once per row: a third of the insert's time)
        names = (f"rtree_{lay.name}_{lay.geometry}_insert", f"mapstore_edit_{lay.name}_guard_insert",
                 f"mapstore_edit_{lay.name}_insert")
        saved = self._conn.execute(
            f"SELECT name, sql FROM sqlite_master WHERE type = 'trigger' AND name IN ({', '.join('?' * len(names))})",
            names).fetchall()
        for name, _ in saved:
            self._conn.execute(gpkg.ddl("DROP TRIGGER {n}", n=name))
        # into an empty table, the indexes are built after the rows (one sort each, not a B-tree insert a row)
        indexes = []
        if not self._conn.execute(gpkg.ddl("SELECT EXISTS (SELECT 1 FROM {t})", t=lay.name)).fetchone()[0]:
            indexes = self._conn.execute("SELECT name, sql FROM sqlite_master WHERE type = 'index' AND tbl_name = ? "
                                         "AND sql IS NOT NULL", (lay.name,)).fetchall()
            for name, _ in indexes:
                self._conn.execute(gpkg.ddl("DROP INDEX {n}", n=name))
        self._conn.executemany(insert, rows)
        for _, sql in indexes:
            self._conn.execute(sql)
        present = np.array([g is not None for g in geoms], dtype=bool)
        if present.any():
            b = shapely.bounds(np.asarray(geoms, dtype=object)[present])
            keep = ~np.isnan(b[:, 0])  # empty geometries are not indexed
            ids = np.asarray(fids)[present][keep]
            b = b[keep]
            rtree = gpkg.ddl("rtree_{t}_{g}", t=lay.name, g=lay.geometry)
            if rtree_bulk.is_empty(self._conn, rtree):   # a layer's first large write: pack the tree at once
                rtree_bulk.bulk_load(self._conn, rtree, ids, b[:, 0], b[:, 2], b[:, 1], b[:, 3])
            else:
                self._conn.executemany(
                    gpkg.ddl("INSERT INTO {r} VALUES (?, ?, ?, ?, ?)", r=rtree),
                    zip(ids.tolist(), b[:, 0].tolist(), b[:, 2].tolist(), b[:, 1].tolist(), b[:, 3].tolist()),
                )
        for _, sql in saved:
            self._conn.execute(sql)

    def remove(self, layer, feature_ids):
        """Mark current features as removed in this version. Returns how many were removed."""
        lay = self.store.layer(layer)
        ids = [(int(f),) for f in feature_ids]
        self._conn.execute("CREATE TEMP TABLE IF NOT EXISTS mapstore_ended (feature_id INTEGER PRIMARY KEY)")
        self._conn.execute("DELETE FROM temp.mapstore_ended")
        try:
            self._conn.executemany("INSERT OR IGNORE INTO temp.mapstore_ended VALUES (?)", ids)
            return self._end(lay, "feature_id IN (SELECT feature_id FROM temp.mapstore_ended)", ())
        finally:
            self._conn.execute("DELETE FROM temp.mapstore_ended")

    def remove_where(self, layer, where, args=()):
        """Remove the current features matching a condition written by mapstore code."""
        return self._end(self.store.layer(layer), where, args)

    def _end(self, lay, where, args):
        """End the current states matching ``where`` at this version: into the layer's past in two statements
        (schema 0012; its trigger would move them a row at a time), else by setting their v_removed."""
        self.touched.add(lay.name)
        cond = " WHERE v_removed IS NULL AND (" + where + ")"   # where: written by mapstore code, values bound
        if not history.installed(self._conn):
            return self._conn.execute(gpkg.ddl("UPDATE {t} SET v_removed = ?", t=lay.name) + cond,
                                      (self.version, *args)).rowcount
        names = [gpkg.check_identifier(c) for c in history.columns(self._conn, lay.name)]
        ended = ", ".join("?" if c == "v_removed" else c for c in names)
        self._conn.execute(gpkg.ddl("INSERT INTO {p} (", p=history.past_table(lay.name)) + ", ".join(names) +
                           ") SELECT " + ended + gpkg.ddl(" FROM {t}", t=lay.name) + cond, (self.version, *args))
        return self._conn.execute(gpkg.ddl("DELETE FROM {t}", t=lay.name) + cond, tuple(args)).rowcount

    def update(self, layer, data):
        """Rewrite features that keep their ``feature_id`` (a new state of each)."""
        df = _as_frame(data)
        if "feature_id" not in df.columns:
            raise ValueError("update needs a feature_id column")
        self.remove(layer, df["feature_id"].tolist())
        return self.add(layer, df)

    def replace_all(self, layer, data):
        """Remove every current feature of a layer and add ``data`` as new features."""
        lay = self.store.layer(layer)
        self.remove_where(lay.name, "1")
        return self.add(lay.name, data)


def _as_frame(data):
    if isinstance(data, pd.DataFrame):
        return data
    return pd.DataFrame.from_records(list(data))


def _column_values(series):
    """Plain Python values for sqlite3 (numpy scalars and NaN become int/float/None)."""
    kind = series.dtype.kind
    if kind in "iub":
        return series.to_numpy().tolist()
    if kind == "f":
        return [None if v != v else v for v in series.to_numpy().tolist()]
    arr = series.to_numpy(dtype=object)
    if pd.api.types.infer_dtype(arr, skipna=True) == "string":   # text: one C pass instead of a loop
        na = pd.isna(arr)
        if na.any():
            arr = arr.copy()
            arr[na] = None
        return arr.tolist()
    out = []
    for v in arr:
        if v is None or (isinstance(v, float) and np.isnan(v)):
            out.append(None)
        elif isinstance(v, np.integer):
            out.append(int(v))
        elif isinstance(v, np.floating):
            out.append(None if np.isnan(v) else float(v))
        elif isinstance(v, np.bool_):
            out.append(int(v))
        elif isinstance(v, (pd.Timestamp, _dt.datetime)):
            out.append(v.isoformat())
        elif isinstance(v, (dict, list)):
            out.append(json.dumps(v, sort_keys=True))
        elif v is pd.NaT:
            out.append(None)
        else:
            out.append(v)
    return out


def _dtype(sqltype):
    if "INT" in sqltype:
        return "Int64"
    if "REAL" in sqltype or "DOUBLE" in sqltype or "FLOAT" in sqltype:
        return "float64"
    return "object"
