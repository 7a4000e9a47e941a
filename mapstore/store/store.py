"""The map store: one GeoPackage holding every layer of the map, versioned.

All GeoPackage I/O of mapstore goes through :class:`Store`. A stage writes
through :meth:`Store.stage`, which is one SQLite transaction and one row of the
``versions`` table: it commits on success and rolls back on any error,
Ctrl-C included, so a store is always at a complete version.

Versioning: each table row is one state of one feature (``feature_id``),
alive from version ``v_added`` until ``v_removed``. Reading "at version v"
selects ``v_added <= v AND (v_removed IS NULL OR v_removed > v)``.
"""

import datetime as _dt
import importlib.resources
import json
import os
import sqlite3
import threading
import weakref
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from mapstore.errors import (
    BadInput,
    NoSuchLayer,
    NoSuchVersion,
    NotAGeoPackage,
    NotAMapstore,
    ReadOnlyStore,
    StoreExists,
    StoreLocked,
    StoreNotFound,
    StoreTooNew,
    disk_full,
    is_disk_full,
)
from mapstore.store import edits, folders, gpkg, rtree_bulk
from mapstore.store.blobs import json_default
from mapstore.store.styles import install

VERSION_COLUMNS = ("fid", "feature_id", "v_added", "v_removed")


_BULK_ROWS = 2000  # from this many rows a write fills the R-tree directly
# From this many rows a read of a layer's current state goes through GDAL's columnar (Arrow) reader:
# sqlite3 makes one Python object per cell, which alone costs about GDAL's whole read. Below it, opening
# the file a second time costs more than it saves.
_ARROW_READ_ROWS = 5_000
# GDAL (pyogrio's wheel) carries its own copy of SQLite. POSIX file locks belong to the process, so when
# that copy closes the file it drops the locks this process's sqlite3 holds on it (sqlite.org, "How To
# Corrupt An SQLite Database File", 2.2). So GDAL reads a store only while no Store of this process is in
# a transaction on it, and none can begin one meanwhile: both are decided under the file's lock here.
_FILE_LOCKS = {}
_FILE_LOCKS_GUARD = threading.Lock()
_OPEN_STORES = weakref.WeakSet()


def _file_lock(path):
    """This process's lock of one store file (by its real path), held by GDAL reads and transaction starts."""
    key = os.path.realpath(path)
    with _FILE_LOCKS_GUARD:
        return _FILE_LOCKS.setdefault(key, threading.Lock())


_LOCK_TIMEOUT_ENV = "MAPSTORE_LOCK_TIMEOUT"


# SQLite tells a trigger nothing of the program that wrote, so an edit version says only that it came from
# another client (QGIS, GDAL, fiona, the sqlite3 shell, ...)
_EDIT_PARAMS = dict(client="another program", recorded_by="triggers")


def _install_styles(conn):
    install(conn)


def _relax(conn, table, replacements, migration):
    """Drop NOT NULL constraints of ``table`` by SQLite's documented procedure for removing a constraint
    (lang_altertable.html, "making other kinds of table schema changes"): its CREATE statement is rewritten
    in sqlite_schema, then the schema cookie is bumped. Existing rows satisfy the looser rule."""
    (sql,) = conn.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?", (table,)).fetchone()
    new = sql
    for old, loose in replacements:
        if old not in new:
            raise ValueError(f"migration {migration}: {table} is not declared as this migration expects")
        new = new.replace(old, loose, 1)
    conn.execute("PRAGMA writable_schema = ON")
    try:
        conn.execute("UPDATE sqlite_master SET sql = ? WHERE type = 'table' AND name = ?", (new, table))
    finally:
        conn.execute("PRAGMA writable_schema = OFF")
    # the procedure's last step bumps the schema cookie, so that every connection, this one too, parses
    # the schema again: a later ALTER TABLE of this table in the same transaction splices its column in
    # at an offset of the parsed text, which must be the new text's (N is SQLite's own integer)
    (cookie,) = conn.execute("PRAGMA schema_version").fetchone()
    conn.execute(f"PRAGMA schema_version = {int(cookie) + 1:d}")


def _frame_time_optional(conn):
    """Migration 0008: drop frames.time's NOT NULL."""
    _relax(conn, "frames", [("time TEXT NOT NULL,", "time TEXT,")], "0008")


def _ids_optional(conn):
    """Migration 0009: a client adding a feature to a layer's table (QGIS, GDAL) leaves feature_id and
    v_added empty: the table's insert trigger gives it a feature id and the edit's version its v_added
    (mapstore.store.edits), which NOT NULL constraints, checked before any AFTER trigger runs, would refuse."""
    for (t,) in conn.execute("SELECT table_name FROM mapstore_layers").fetchall():
        _relax(conn, t, [("feature_id INTEGER NOT NULL,", "feature_id INTEGER,"),
                         ("v_added INTEGER NOT NULL REFERENCES", "v_added INTEGER REFERENCES")], "0009")


def _current_index(conn, t):
    """The current rows of a layer (``v_removed IS NULL``), in feature order: every read of the current
    state asks for them, and without it SQLite scans every state the layer ever had."""
    conn.execute(gpkg.ddl("CREATE INDEX IF NOT EXISTS idx_{t}_current ON {t}(feature_id) WHERE v_removed IS NULL",
                          t=gpkg.check_identifier(t)))


def _current_indexes(conn):
    """Migration 0010: the current-state index (:func:`_current_index`) on the layers made before it."""
    for (t,) in conn.execute("SELECT table_name FROM mapstore_layers").fetchall():
        _current_index(conn, t)


# what a migration needs that is easier to do in Python than to write in SQL
_POST_STEPS = {"0007_layer_styles": _install_styles, "0008_frame_time_optional": _frame_time_optional,
               "0009_edit_tracking": _ids_optional, "0010_sign_aggregation": _current_indexes}


def utc_now():
    """The current UTC time as ISO 8601 with a Z suffix (millisecond precision)."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def migrations():
    """The schema migrations this mapstore knows, as (name, sql) in order."""
    files = importlib.resources.files("mapstore.schema")
    out = []
    for entry in sorted(files.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".sql") and entry.name[:4].isdigit():
            out.append((entry.name[:-4], entry.read_text(encoding="utf-8")))
    return out


def _statements(sql):
    """Split a SQL script into statements (executescript would commit on its own)."""
    buf = []
    for line in sql.splitlines(keepends=True):
        buf.append(line)
        text = "".join(buf)
        if sqlite3.complete_statement(text):
            if text.strip():
                yield text
            buf = []
    rest = "".join(buf)
    if rest.strip() and not all(l.strip().startswith("--") or not l.strip() for l in buf):
        raise ValueError("incomplete SQL statement at end of migration")


@dataclass
class Layer:
    """A versioned table of the store, read from its schema."""

    name: str
    group: str
    description: str
    columns: list  # attribute columns, in table order (no versioning or geometry columns)
    types: dict
    geometry: str | None = None  # geometry column name
    geometry_type: str | None = None
    has_z: bool = False

    @property
    def current_view(self):
        return self.name + "_current"


@dataclass
class LayerDiff:
    """What changed in one layer between two versions (rows as dicts)."""

    layer: str
    added: list = field(default_factory=list)
    removed: list = field(default_factory=list)
    modified: list = field(default_factory=list)  # (old, new) pairs

    def __len__(self):
        return len(self.added) + len(self.removed) + len(self.modified)


class Store:
    """A mapstore GeoPackage. Use :meth:`create` or :meth:`open`, and close it (or use ``with``)."""

    def __init__(self, path, conn, writable):
        self.path = Path(path)
        self._conn = conn
        self.writable = writable
        self._in_stage = False
        self._layers = None
        self._streams = 0   # stream() generators reading (each holds a read lock)
        _OPEN_STORES.add(self)

    # --- opening ----------------------------------------------------------------
    @staticmethod
    def lock_timeout():
        try:
            return float(os.environ.get(_LOCK_TIMEOUT_ENV, "30"))
        except ValueError:
            raise BadInput(f"{_LOCK_TIMEOUT_ENV} must be a number of seconds") from None

    @classmethod
    def create(cls, path):
        """Create a new, empty store at ``path`` (version 0). Refuses to overwrite a file."""
        path = Path(path)
        if path.exists():
            raise StoreExists(f"{path} already exists; choose another path or remove it first")
        if not path.parent.exists():
            raise StoreNotFound(f"folder {path.parent} does not exist; create it first")
        if not os.access(path.parent, os.W_OK):
            raise ReadOnlyStore(f"cannot write in folder {path.parent}; choose a writable folder")
        # Build the file beside its final name and move it into place, so a
        # crash during init leaves no half-made store behind.
        tmp = path.with_name(f".{path.name}.init-{os.getpid()}")
        try:
            conn = gpkg.connect(tmp, timeout=cls.lock_timeout())
            # PRAGMA takes no bound parameters: gpkg.GPKG_APPLICATION_ID ("GPKG") and GPKG_USER_VERSION
            conn.execute("PRAGMA application_id = 1196444487")
            conn.execute("PRAGMA user_version = 10300")
            store = cls(tmp, conn, True)
            conn.execute("BEGIN IMMEDIATE")
            conn.execute(
                "CREATE TABLE mapstore_migrations (name TEXT PRIMARY KEY NOT NULL, applied_utc TEXT NOT NULL)"
            )
            for name, sql in migrations():
                store._apply_migration(name, sql)
            conn.execute(
                "INSERT INTO versions (id, created_utc, command, params, parent, report)"
                " VALUES (0, ?, 'init', '{}', NULL, '{}')",
                (utc_now(),),
            )
            conn.execute("COMMIT")
            conn.close()
            if path.exists():
                raise StoreExists(f"{path} appeared while it was being created; nothing was written to it")
            os.replace(tmp, path)
        finally:
            for p in (tmp, Path(str(tmp) + "-journal")):
                if p.exists():
                    p.unlink()
        return cls.open(path, write=True)

    @classmethod
    def open(cls, path, write=False):
        """Open an existing store. ``write=True`` checks that the file can be written.

        The file's header is checked before SQLite touches it, so a file that is
        not a mapstore store is left exactly as it was.
        """
        path = Path(path)
        if not path.exists():
            raise StoreNotFound(f"no store at {path}; create one with: mapstore init {path}")
        if path.is_dir():
            raise NotAGeoPackage(f"{path} is a folder, not a GeoPackage file")
        try:
            is_sqlite, app_id, _ = gpkg.read_header(path)
        except PermissionError:
            raise ReadOnlyStore(f"cannot read {path}: permission denied") from None
        if not is_sqlite or app_id != gpkg.GPKG_APPLICATION_ID:
            raise NotAGeoPackage(
                f"{path} is not a GeoPackage; give the path of a store made by mapstore init"
            )
        can_write = os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)
        if write and not can_write:
            raise ReadOnlyStore(
                f"{path} is read-only; make it writable (chmod u+w) or copy it to a writable folder"
            )
        conn = gpkg.connect(path, readonly=not can_write, timeout=cls.lock_timeout())
        store = cls(path, conn, can_write)
        try:
            store._check_schema()
            if can_write:
                store.recover_folders()
            store.seal_edits()
        except BaseException:
            conn.close()
            raise
        return store

    def _check_schema(self):
        try:
            has = self._conn.execute(
                "SELECT count(*) FROM sqlite_master WHERE type='table' AND name='mapstore_migrations'"
            ).fetchone()[0]
        except sqlite3.DatabaseError as e:
            raise NotAGeoPackage(f"{self.path} is not a readable GeoPackage ({e})") from None
        if not has:
            raise NotAMapstore(
                f"{self.path} is a GeoPackage made by another tool (no mapstore tables); "
                f"create a store with: mapstore init NEW.gpkg"
            )
        applied = [r[0] for r in self._conn.execute("SELECT name FROM mapstore_migrations ORDER BY name")]
        known = migrations()
        known_names = [n for n, _ in known]
        unknown = [n for n in applied if n not in known_names]
        if unknown:
            raise StoreTooNew(
                f"{self.path} was written by a newer mapstore (schema {unknown[-1]}); "
                f"upgrade mapstore to read it"
            )
        pending = [(n, s) for n, s in known if n not in applied]
        if pending and self.writable and edits.pending(self._conn):
            self.seal_edits()   # with the triggers of the schema the edits were made under
        if pending:
            if not self.writable:
                raise ReadOnlyStore(
                    f"{self.path} needs a schema upgrade ({pending[-1][0]}) but is read-only; "
                    f"make it writable and run the command again"
                )
            self._begin()
            try:
                for name, sql in pending:
                    self._apply_migration(name, sql)
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._layers = None

    def _apply_migration(self, name, sql):
        """Run one schema file and derive the standard parts of every new layer.

        Called inside the caller's transaction: a migration and its record
        commit together or not at all.
        """
        conn = self._conn
        exists = conn.execute(
            "SELECT count(*) FROM sqlite_master WHERE type='table' AND name='mapstore_layers'"
        ).fetchone()[0]
        before = {r[0] for r in conn.execute("SELECT table_name FROM mapstore_layers")} if exists else set()
        tracked = edits.installed(conn)
        if tracked:   # a migration's own writes are mapstore's, not an editor's
            conn.execute("INSERT INTO mapstore_writing (command) VALUES ('migrate')")
        for stmt in _statements(sql):
            conn.execute(stmt)
        if tracked:
            conn.execute("DELETE FROM mapstore_writing")
        for (table,) in conn.execute("SELECT table_name FROM mapstore_layers").fetchall():
            if table in before:
                continue
            t = gpkg.check_identifier(table)
            conn.execute(gpkg.ddl("CREATE INDEX idx_{t}_v_added ON {t}(v_added)", t=t))
            # partial: current rows (most of them) cost nothing here; diffs ask for v_removed > v
            conn.execute(gpkg.ddl("CREATE INDEX idx_{t}_v_removed ON {t}(v_removed) WHERE v_removed IS NOT NULL", t=t))
            conn.execute(gpkg.ddl("CREATE INDEX idx_{t}_feature_id ON {t}(feature_id)", t=t))
            _current_index(conn, t)
            conn.execute(gpkg.ddl("CREATE VIEW {t}_current AS SELECT * FROM {t} WHERE v_removed IS NULL", t=t))
            row = conn.execute(
                "SELECT data_type, srs_id FROM gpkg_contents WHERE table_name = ?", (t,)
            ).fetchone()
            if row is None:
                raise ValueError(f"migration {name}: {t} is not registered in gpkg_contents")
            conn.execute(
                "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id)"
                " VALUES (?, ?, ?, ?, ?)",
                (f"{t}_current", row[0], f"{t}_current", f"{t}: current state", row[1]),
            )
            geom = conn.execute(
                "SELECT column_name, geometry_type_name, srs_id, z, m FROM gpkg_geometry_columns"
                " WHERE table_name = ?",
                (t,),
            ).fetchone()
            if geom:
                conn.execute(
                    "INSERT INTO gpkg_geometry_columns VALUES (?, ?, ?, ?, ?, ?)", (f"{t}_current",) + geom
                )
                gpkg.create_rtree(conn, t, geom[0])
        if name in _POST_STEPS:
            _POST_STEPS[name](conn)
        if edits.installed(conn):
            edits.install(conn)   # the edit triggers follow every layer's columns as the schema grows
        conn.execute("INSERT INTO mapstore_migrations VALUES (?, ?)", (name, utc_now()))

    def close(self):
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- schema -------------------------------------------------------------------
    @property
    def root(self):
        """The folder of the store; paths recorded in the store are relative to it."""
        return self.path.parent

    def layers(self):
        """All versioned layers, by name, in schema order."""
        if self._layers is None:
            layers = {}
            rows = self._conn.execute(
                "SELECT l.table_name, l.layer_group, l.description, g.column_name, g.geometry_type_name, g.z"
                " FROM mapstore_layers l LEFT JOIN gpkg_geometry_columns g ON g.table_name = l.table_name"
                " ORDER BY l.rowid"
            ).fetchall()
            for name, group, desc, gcol, gtype, z in rows:
                info = self._conn.execute(gpkg.ddl("PRAGMA table_info({t})", t=name)).fetchall()
                cols = [r[1] for r in info if r[1] not in VERSION_COLUMNS and r[1] != gcol]
                types = {r[1]: (r[2] or "").upper() for r in info}
                layers[name] = Layer(name, group, desc, cols, types, gcol, gtype, bool(z))
            self._layers = layers
        return self._layers

    def layer(self, name):
        """The :class:`Layer` called ``name``; raises NoSuchLayer with the valid names."""
        layers = self.layers()
        if name not in layers:
            if isinstance(name, str) and name.endswith("_current") and name[:-8] in layers:
                return layers[name[:-8]]
            raise NoSuchLayer(f"no layer {name!r} in {self.path.name}; layers are: {', '.join(layers)}")
        return layers[name]

    def summary(self):
        """What ``mapstore info`` shows: the current version and every layer's feature count."""
        head = self.head()
        last = self.version(head)
        schema = [r[0] for r in self._conn.execute("SELECT name FROM mapstore_migrations ORDER BY name")]
        layers = [
            dict(name=l.name, group=l.group,
                 geometry=(l.geometry_type + ("Z" if l.has_z else "")) if l.geometry else None,
                 count=self.count(l.name), view=l.current_view, description=l.description)
            for l in self.layers().values()
        ]
        return dict(path=str(self.path), version=head, last_command=last["command"],
                    last_time=last["created_utc"], schema=schema, layers=layers)

    # --- versions -------------------------------------------------------------------
    def head(self):
        """The current version id."""
        return self._conn.execute("SELECT max(id) FROM versions").fetchone()[0]

    def versions(self):
        """Every version, oldest first, as dicts (params and report decoded)."""
        rows = self._conn.execute(
            "SELECT id, created_utc, command, params, parent, report FROM versions ORDER BY id"
        ).fetchall()
        return [
            dict(id=r[0], created_utc=r[1], command=r[2], params=json.loads(r[3]), parent=r[4],
                 report=json.loads(r[5]))
            for r in rows
        ]

    def version(self, vid):
        """One version as a dict; raises NoSuchVersion."""
        for v in self.versions():
            if v["id"] == vid:
                return v
        raise NoSuchVersion(f"no version {vid} in {self.path.name}; current version is {self.head()}")

    def resolve_version(self, spec):
        """Turn a version id or an ISO date/time into a version id.

        A date means the state at that moment: the last version created at or
        before it (0 if it is before the first stage). A date without a time
        means the start of that day, UTC.
        """
        if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().lstrip("-").isdigit()):
            vid = int(spec)
            if vid < 0 or vid > self.head():
                raise NoSuchVersion(
                    f"no version {vid} in {self.path.name}; versions are 0 to {self.head()} (see mapstore log)"
                )
            return vid
        try:
            when = _dt.datetime.fromisoformat(str(spec).strip().replace("Z", "+00:00"))
        except ValueError:
            raise BadInput(
                f"{spec!r} is neither a version number nor an ISO date (like 2026-12-01 or 2026-12-01T08:00:00Z)"
            ) from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=_dt.UTC)
        best = 0
        for v in self.versions():
            created = _dt.datetime.fromisoformat(v["created_utc"].replace("Z", "+00:00"))
            if created <= when:
                best = v["id"]
        return best

    # --- reading --------------------------------------------------------------------
    @staticmethod
    def _alive(at):
        if at is None:
            return "v_removed IS NULL", ()
        return "v_added <= ? AND (v_removed IS NULL OR v_removed > ?)", (at, at)

    def count(self, layer, at=None, where=None, args=()):
        """Number of features of a layer at a version (current by default); ``where`` as in :meth:`read`."""
        lay = self.layer(layer)
        cond, cargs = self._alive(at)
        if where:
            cond = f"({cond}) AND ({where})"
        sql = gpkg.ddl("SELECT count(*) FROM {t} WHERE ", t=lay.name) + cond  # cond: mapstore's own condition
        return self._conn.execute(sql, (*cargs, *args)).fetchone()[0]

    def _select(self, lay, where, args, with_version=False):
        cols = ["feature_id"] + (["fid", "v_added", "v_removed"] if with_version else []) + lay.columns
        sel = ", ".join(cols + ([lay.geometry] if lay.geometry else []))
        for c in cols:
            gpkg.check_identifier(c)
        sql = "SELECT " + sel + gpkg.ddl(" FROM {t} WHERE ", t=lay.name) + where + " ORDER BY feature_id"
        cur = self._conn.execute(sql, args)
        return cols, cur.fetchall()

    def _frame(self, lay, cols, rows):
        import geopandas as gpd

        if not rows:
            df = pd.DataFrame({c: pd.Series(dtype=_dtype(lay.types.get(c, ""))) for c in cols})
        elif lay.geometry is None:
            df = pd.DataFrame.from_records(rows, columns=cols)
        else:   # the blobs come as the last column: popped, not sliced off every row
            df = pd.DataFrame.from_records(rows, columns=[*cols, "_blob"])
        if lay.geometry is None:
            return df
        geoms = gpkg.decode(df.pop("_blob").tolist()) if rows else []
        return gpd.GeoDataFrame(df, geometry=gpd.GeoSeries(list(geoms), crs="EPSG:4326"), crs="EPSG:4326")

    def read(self, layer, at=None, where=None, args=()):
        """A layer's features at a version (current by default) as a (Geo)DataFrame.

        Columns: ``feature_id``, the layer's attributes, and ``geometry`` for
        feature layers (EPSG:4326, lon/lat/height). ``where`` is an extra SQL
        condition written by mapstore code, never by users; values go in ``args``.
        """
        lay = self.layer(layer)
        if at is not None:
            self._check_version(at)
        if at is None and not where and self._arrow_readable(lay):
            df = self._read_arrow(lay)
            if df is not None:
                return df
        cond, cargs = self._alive(at)
        if where:
            cond = f"({cond}) AND ({where})"
        cols, rows = self._select(lay, cond, tuple(cargs) + tuple(args))
        return self._frame(lay, cols, rows)

    def _arrow_readable(self, lay):
        """Whether a current-state read of ``lay`` should go through GDAL's Arrow reader: a feature layer
        of many rows, committed (GDAL's connection cannot see a stage's uncommitted writes), on disk."""
        if lay.geometry is None or self._conn.in_transaction or self._streams or not self.path.is_file():
            return False
        last = self._conn.execute(gpkg.ddl("SELECT max(fid) FROM {t}", t=lay.name)).fetchone()[0]
        return (last or 0) >= _ARROW_READ_ROWS

    def _read_arrow(self, lay):
        """The current state of a feature layer read by GDAL (pyogrio, Arrow) through the layer's
        ``<layer>_current`` view, the one QGIS opens; the same frame as the sqlite3 path of :meth:`read`.
        None when another process's commit keeps the file locked longer than GDAL waits, or while the file
        is in WAL mode (a QGIS edit session): the caller then reads through its own connection, which
        waits up to the store's lock timeout. In WAL mode GDAL's own copy of SQLite closing the file would
        drop every WAL lock this process holds on it (POSIX locks belong to the process)."""
        import geopandas as gpd
        import pyogrio

        cols = ["feature_id"] + lay.columns
        with _file_lock(self.path):
            if self._locked_here() or gpkg.in_wal_mode(self.path):
                return None
            try:
                meta, table = pyogrio.read_arrow(self.path, layer=lay.current_view, columns=cols)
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

    def _locked_here(self):
        """Whether a Store of this process holds a lock on this file (a transaction or a stream)."""
        here = os.path.realpath(self.path)
        return any(s._conn is not None and (s._conn.in_transaction or s._streams)
                   and os.path.realpath(s.path) == here for s in list(_OPEN_STORES))

    def query(self, sql, args=()):
        """Rows of a read-only SELECT over the layers' ``<layer>_current`` views (current state): an aggregate
        that a stage asks of many features at once. ``sql`` is mapstore's own text; values go in ``args``."""
        if not sql.lstrip().upper().startswith("SELECT"):
            raise ValueError("Store.query runs SELECT statements only")
        return self._conn.execute(sql, tuple(args)).fetchall()

    def rows(self, layer, at=None):
        """A layer's features at a version as dicts (``geometry`` a shapely geometry)."""
        lay = self.layer(layer)
        if at is not None:
            self._check_version(at)
        cond, args = self._alive(at)
        cols, rows = self._select(lay, cond, args)
        return [self._row_dict(lay, cols, r) for r in rows]

    def stream(self, layer, columns, where=None, args=(), batch=64):
        """Yield tuples of ``columns`` of a layer's current features, a few rows at a time.

        For layers of large blobs (probability maps) that must not be held in
        memory all at once. ``where`` is a condition written by mapstore code.
        """
        lay = self.layer(layer)
        for c in columns:
            if c not in lay.columns and c != "feature_id":
                raise ValueError(f"layer {lay.name} has no column {c}")
        cond, cargs = self._alive(None)
        if where:
            cond = f"({cond}) AND ({where})"
        sql = "SELECT " + ", ".join(gpkg.check_identifier(c) for c in columns) + \
            gpkg.ddl(" FROM {t} WHERE ", t=lay.name) + cond + " ORDER BY feature_id"
        cur = self._conn.execute(sql, tuple(cargs) + tuple(args))
        self._streams += 1
        try:
            while True:
                rows = cur.fetchmany(batch)
                if not rows:
                    return
                yield from rows
        finally:
            self._streams -= 1
            cur.close()

    @staticmethod
    def envelope_sql(lay):
        """The envelope join's SQL. CROSS JOIN fixes SQLite's join order: each envelope asks the R-tree, then
        the row by its id. Left to itself the planner may walk the layer's current-rows index first and scan
        every envelope for each row (measured: 190x slower at 20,000 signs)."""
        return gpkg.ddl("SELECT e.i, t.feature_id FROM mapstore_envelopes e CROSS JOIN rtree_{t}_{g} r "
                        "CROSS JOIN {t} t ON t.fid = r.id "
                        "WHERE r.minx <= e.maxx AND r.maxx >= e.minx AND r.miny <= e.maxy AND r.maxy >= e.miny "
                        "AND t.v_removed IS NULL", t=lay.name, g=lay.geometry)

    def envelope_candidates(self, layer, minx, maxx, miny, maxy):
        """(envelope index, feature_id) of every current feature whose box in the layer's R-tree index meets
        one of the envelopes (arrays of degrees), in one SQL join of a temporary table with the index."""
        lay = self.layer(layer)
        if not lay.geometry:
            raise ValueError(f"layer {lay.name} has no geometry")
        conn = self._conn
        conn.execute("CREATE TEMP TABLE IF NOT EXISTS mapstore_envelopes "
                     "(i INTEGER, minx REAL, maxx REAL, miny REAL, maxy REAL)")
        conn.execute("DELETE FROM mapstore_envelopes")
        try:
            conn.executemany("INSERT INTO mapstore_envelopes VALUES (?, ?, ?, ?, ?)",
                             zip(range(len(minx)), np.asarray(minx, float).tolist(), np.asarray(maxx, float).tolist(),
                                 np.asarray(miny, float).tolist(), np.asarray(maxy, float).tolist()))
            return conn.execute(self.envelope_sql(lay)).fetchall()
        finally:
            conn.execute("DELETE FROM mapstore_envelopes")

    def _check_version(self, at):
        if not isinstance(at, (int, np.integer)) or at < 0 or at > self.head():
            raise NoSuchVersion(f"no version {at} in {self.path.name}; versions are 0 to {self.head()}")

    def diff(self, since, until=None, layers=None):
        """Changes between version ``since`` and ``until`` (current by default), per layer.

        A feature is *added* if it is alive at ``until`` and not at ``since``,
        *removed* in the opposite case, and *modified* if it is alive at both
        with different values. Only rows written after ``since`` are read, so
        the cost follows the number of changes, not the layer's size.
        """
        self._check_version(since)
        if until is not None:
            self._check_version(until)
        until_v = self.head() if until is None else until
        out = {}
        for name in layers or list(self.layers()):
            lay = self.layer(name)
            d = LayerDiff(lay.name)
            if since < until_v:
                # rows alive at `until` written after `since`; rows alive at `since` gone by `until`
                new_where = "v_added > ? AND v_added <= ? AND (v_removed IS NULL OR v_removed > ?)"
                old_where = "v_added <= ? AND v_removed > ? AND v_removed <= ?"
                cols, new_rows = self._select(lay, new_where, (since, until_v, until_v))
                _, old_rows = self._select(lay, old_where, (since, since, until_v))
                new = {r[0]: self._row_dict(lay, cols, r) for r in new_rows}
                old = {r[0]: self._row_dict(lay, cols, r) for r in old_rows}
                for fid in sorted(new.keys() | old.keys()):
                    if fid in new and fid in old:
                        if new[fid] != old[fid]:
                            d.modified.append((old[fid], new[fid]))
                    elif fid in new:
                        d.added.append(new[fid])
                    else:
                        d.removed.append(old[fid])
            out[lay.name] = d
        return out

    def _row_dict(self, lay, cols, row):
        d = dict(zip(cols, row[: len(cols)]))
        if lay.geometry:
            blob = row[len(cols)]
            d["geometry"] = None if blob is None else gpkg.decode([blob])[0]
        return d

    # --- writing --------------------------------------------------------------------
    def _begin(self):
        try:
            with _file_lock(self.path):   # never while GDAL has this file open (_read_arrow)
                self._conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as e:
            if "locked" in str(e) or "busy" in str(e):
                raise StoreLocked(
                    f"{self.path} is being written by another process (waited {self.lock_timeout():g} s); "
                    f"run the command again when it has finished"
                ) from None
            if "readonly" in str(e):
                raise ReadOnlyStore(f"{self.path} is read-only; make it writable and run the command again") from None
            raise

    @contextmanager
    def stage(self, command, params=None):
        """One stage run: a transaction that becomes exactly one new version.

        Yields a :class:`Writer`. On success the version is committed with the
        writer's report; on any exception (Ctrl-C included) nothing is kept.
        Edits other clients made since the last version become their own
        ``edit`` version first, in the same transaction.
        """
        if not self.writable:
            raise ReadOnlyStore(f"{self.path} is read-only; make it writable and run the command again")
        if self._in_stage:
            raise RuntimeError("a stage is already open on this store")
        self._begin()
        self._in_stage = True
        writer = None
        try:
            tracked = edits.installed(self._conn)
            if tracked:
                self._conn.execute("INSERT INTO mapstore_writing (command) VALUES (?)", (command,))
                if edits.pending(self._conn):
                    self._seal(self._new_version("edit", _EDIT_PARAMS))
            writer = self._new_version(command, params)
            yield writer
            self._finish(writer)
            if tracked:
                self._conn.execute("DELETE FROM mapstore_writing")
            if writer.swaps:   # folders beside the store move last, journalled, so a kill can be undone
                folders.apply(self.path, writer.version, writer.created, writer.swaps)
            self._conn.execute("COMMIT")
        except BaseException as e:
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
            if writer is not None and writer.swaps:
                folders.undo(self.path, writer.swaps)
            if is_disk_full(e):
                raise disk_full(self.path) from None
            raise
        finally:
            self._in_stage = False
        if writer.swaps:
            folders.finish(self.path, writer.swaps)

    def _new_version(self, command, params):
        head = self.head()
        vid = head + 1
        created = utc_now()
        self._conn.execute(
            "INSERT INTO versions (id, created_utc, command, params, parent, report) VALUES (?, ?, ?, ?, ?, '{}')",
            (vid, created, command, json.dumps(params or {}, sort_keys=True, default=str), head),
        )
        return Writer(self, vid, created)

    def _finish(self, writer):
        self._conn.execute(
            "UPDATE versions SET report = ? WHERE id = ?",
            (json.dumps(writer.report, sort_keys=True, default=json_default), writer.version),
        )
        for name in writer.touched:
            self._update_contents(self.layer(name))

    def _seal(self, writer):
        """The logged edits of other clients as ``writer``'s version (see :mod:`mapstore.store.edits`)."""
        changed = edits.seal(self, writer)
        writer.report = dict(layers=changed, features=sum(len(v) for d in changed.values() for v in d.values()),
                             client=_EDIT_PARAMS["client"])
        writer.report["belief_followed"] = edits.follow_edits(self, writer, changed)
        self._finish(writer)

    def recover_folders(self):
        """Finish or undo the folder moves of a stage that was killed around its commit.

        A journal is also there, for a moment, while another process commits a stage: it holds the write
        lock from its moves to its COMMIT, so recovery runs only under that lock (taken without waiting;
        if it is held, the journal is live and left to its writer)."""
        if not folders.journal_path(self.path).exists():
            return folders.recover(self.path, lambda vid, created: False)   # only abandoned half-filled folders
        # the lock is asked for on a connection of its own that does not wait (sqlite3's timeout=0)
        probe = sqlite3.connect(self.path, timeout=0, isolation_level=None)
        try:
            probe.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError:
            probe.close()
            return None
        try:
            return folders.recover(self.path, lambda vid, created: self._conn.execute(
                "SELECT count(*) FROM versions WHERE id = ? AND created_utc = ?", (vid, created)).fetchone()[0] > 0)
        finally:
            probe.execute("ROLLBACK")
            probe.close()

    def edited_features(self, layer):
        """{feature_id: version} of the current features whose state an ``edit`` version wrote (a person's
        correction, which stages must not overwrite silently)."""
        lay = self.layer(layer)
        rows = self._conn.execute(gpkg.ddl(
            "SELECT feature_id, v_added FROM {t} WHERE v_removed IS NULL AND v_added IN "
            "(SELECT id FROM versions WHERE command = 'edit')", t=lay.name)).fetchall()
        return {int(f): int(v) for f, v in rows}

    def pending_edits(self):
        """Rows other clients edited that are not a version yet (mapstore makes them one when it can write)."""
        return edits.pending(self._conn)

    def seal_edits(self):
        """Make the edits other clients made since the last version one ``edit`` version, if there are any and
        the store can be written now. Returns the new version id or None."""
        if not self.writable or self._in_stage or not edits.pending(self._conn):
            return None
        try:
            self._begin()
        except StoreLocked:
            return None    # another writer holds it; the next command that can write seals them
        self._in_stage = True
        try:
            self._conn.execute("INSERT INTO mapstore_writing (command) VALUES ('edit')")
            writer = self._new_version("edit", _EDIT_PARAMS)
            self._seal(writer)
            self._conn.execute("DELETE FROM mapstore_writing")
            self._conn.execute("COMMIT")
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise
        finally:
            self._in_stage = False
        return writer.version

    def _update_contents(self, lay):
        now = utc_now()
        names = (lay.name, lay.current_view)
        if lay.geometry:
            t = f"rtree_{lay.name}_{lay.geometry}"
            ext = self._conn.execute(gpkg.ddl("SELECT min(minx), min(miny), max(maxx), max(maxy) FROM {t}",
                                              t=t)).fetchone()
            for n in names:
                self._conn.execute(
                    "UPDATE gpkg_contents SET last_change = ?, min_x = ?, min_y = ?, max_x = ?, max_y = ?"
                    " WHERE table_name = ?",
                    (now, *ext, n),
                )
        else:
            for n in names:
                self._conn.execute("UPDATE gpkg_contents SET last_change = ? WHERE table_name = ?", (now, n))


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
        start = self._conn.execute(gpkg.ddl("SELECT coalesce(max(feature_id), 0) FROM {t}",
                                            t=lay.name)).fetchone()[0] + 1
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
        start = self._conn.execute(gpkg.ddl("SELECT coalesce(max(fid), 0) FROM {t}", t=lay.name)).fetchone()[0] + 1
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
        ids = [(self.version, int(f)) for f in feature_ids]
        before = self._conn.total_changes
        self._conn.executemany(
            f"UPDATE {lay.name} SET v_removed = ? WHERE feature_id = ? AND v_removed IS NULL", ids
        )
        self.touched.add(lay.name)
        return self._conn.total_changes - before

    def remove_where(self, layer, where, args=()):
        """Remove the current features matching a condition written by mapstore code."""
        lay = self.store.layer(layer)
        cur = self._conn.execute(
            f"UPDATE {lay.name} SET v_removed = ? WHERE v_removed IS NULL AND ({where})", (self.version, *args)
        )
        self.touched.add(lay.name)
        return cur.rowcount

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
