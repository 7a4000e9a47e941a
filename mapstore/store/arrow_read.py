"""Large reads of a layer's current state through GDAL's columnar (Arrow) reader.

sqlite3 makes one Python object per cell, which alone costs about GDAL's whole read; GDAL reads the
``<layer>_current`` view (the one QGIS opens) into Arrow buffers, and the frame is built from them at once.
"""

import os
import threading
import weakref

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio

from mapstore.store import gpkg

# From this many rows a read of a layer's current state goes through GDAL. Below it, opening the file a
# second time costs more than it saves.
ARROW_READ_ROWS = 5_000
# GDAL (pyogrio's wheel) carries its own copy of SQLite. POSIX file locks belong to the process, so when
# that copy closes the file it drops the locks this process's sqlite3 holds on it (sqlite.org, "How To
# Corrupt An SQLite Database File", 2.2). So GDAL reads a store only while no Store of this process is in
# a transaction on it, and none can begin one meanwhile: both are decided under the file's lock here.
_LOCKS = {}
_LOCKS_GUARD = threading.Lock()
OPEN_STORES = weakref.WeakSet()


def file_lock(path):
    """This process's lock of one store file (by its real path), held by GDAL reads and transaction starts."""
    key = os.path.realpath(path)
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(key, threading.Lock())


def readable(store, lay):
    """Whether a current-state read of ``lay`` should go through GDAL's Arrow reader: a feature layer
    of many rows, committed (GDAL's connection cannot see a stage's uncommitted writes), on disk."""
    if lay.geometry is None or store._conn.in_transaction or store._streams or not store.path.is_file():
        return False
    last = store._conn.execute(gpkg.ddl("SELECT max(fid) FROM {t}", t=lay.name)).fetchone()[0]
    return (last or 0) >= ARROW_READ_ROWS

def read(store, lay):
    """The current state of a feature layer read by GDAL (pyogrio, Arrow) through the layer's
    ``<layer>_current`` view, the one QGIS opens; the same frame as the sqlite3 path of ``Store.read``.
    None when another process's commit keeps the file locked longer than GDAL waits, or while the file
    is in WAL mode (a QGIS edit session): the caller then reads through its own connection, which
    waits up to the store's lock timeout. In WAL mode GDAL's own copy of SQLite closing the file would
    drop every WAL lock this process holds on it (POSIX locks belong to the process)."""
    cols = ["feature_id"] + lay.columns
    with file_lock(store.path):
        if locked_here(store) or gpkg.in_wal_mode(store.path):
            return None
        try:
            meta, table = pyogrio.read_arrow(store.path, layer=lay.current_view, columns=cols)
        except pyogrio.errors.DataSourceError as e:
            if "locked" in str(e) or "busy" in str(e):
                return None
            raise
    n = table.num_rows
    if n == 0:   # the sqlite3 path types an empty frame from the schema
        return None
    # column by column, as sqlite3 gives them (a column of nothing but NULLs is None, not NaN), into
    # one frame made at once: no copies by pyarrow's to_pandas, no consolidation of pandas' blocks
    data = {c: np.full(n, None, dtype=object) if table.column(c).null_count == n else table.column(c).to_pandas()
            for c in cols}
    data["geometry"] = gpd.array.GeometryArray(
        gpkg.from_wkb_column(table.column(meta["geometry_name"] or "wkb_geometry")), crs="EPSG:4326")
    df = gpd.GeoDataFrame(pd.DataFrame(data, copy=False), geometry="geometry", copy=False)
    if not df["feature_id"].is_monotonic_increasing:
        df = df.sort_values("feature_id", kind="stable", ignore_index=True)
    return df

def locked_here(store):
    """Whether a Store of this process holds a lock on this file (a transaction or a stream)."""
    here = os.path.realpath(store.path)
    return any(s._conn is not None and (s._conn.in_transaction or s._streams)
               and os.path.realpath(s.path) == here for s in list(OPEN_STORES))
