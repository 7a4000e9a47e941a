"""The map store: one GeoPackage holding every layer of the map, versioned.

All GeoPackage I/O of mapstore goes through :class:`Store`. A stage writes
through :meth:`Store.stage`, which is one SQLite transaction and one row of the
``versions`` table: it commits on success and rolls back on any error,
Ctrl-C included, so a store is always at a complete version.

Versioning: each row is one state of one feature (``feature_id``), alive
from version ``v_added`` until ``v_removed``. A layer's table holds the
current states; ``<layer>_history`` every state (:mod:`mapstore.store.history`).
Reading "at version v" selects ``v_added <= v AND (v_removed IS NULL OR
v_removed > v)`` from the history.
"""

import datetime as _dt
import json
import os
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mapstore.errors import (
    BadInput,
    NoSuchLayer,
    NoSuchVersion,
    NotAGeoPackage,
    ReadOnlyStore,
    StoreExists,
    StoreLocked,
    StoreNotFound,
    damaged,
    disk_full,
    is_disk_full,
)
from mapstore.store import arrow_read, edits, folders, gpkg, history, migrations, versions
from mapstore.store.blobs import json_default
from mapstore.store.migrations import utc_now
from mapstore.store.writer import VERSION_COLUMNS, Writer, _dtype

_LOCK_TIMEOUT_ENV = "MAPSTORE_LOCK_TIMEOUT"


# SQLite tells a trigger nothing of the program that wrote, so an edit version says only that it came from
# another client (QGIS, GDAL, fiona, the sqlite3 shell, ...)
_EDIT_PARAMS = dict(client="another program", recorded_by="triggers")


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

    @property
    def history_view(self):
        return self.name + "_history"


class Store:
    """A mapstore GeoPackage. Use :meth:`create` or :meth:`open`, and close it (or use ``with``)."""

    def __init__(self, path, conn, writable):
        self.path = Path(path)
        self._conn = conn
        self.writable = writable
        self._in_stage = False
        self._layers = None
        self._streams = 0   # stream() generators reading (each holds a read lock)
        self._sound = False   # SQLite's quick check passed (before this Store's first write)
        arrow_read.OPEN_STORES.add(self)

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
            conn.execute("BEGIN IMMEDIATE")
            conn.execute(
                "CREATE TABLE mapstore_migrations (name TEXT PRIMARY KEY NOT NULL, applied_utc TEXT NOT NULL)"
            )
            for name, sql in migrations.migrations():
                migrations.apply(conn, name, sql)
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
    def open(cls, path, write=False, only_read=False):
        """Open an existing store. ``write=True`` checks that the file can be written; ``only_read=True``
        opens it read-only even when it could be written, with no recovery of folders and no sealing of
        edits: a batch's Dask workers read the store while one process writes it.

        The file's header is checked before SQLite touches it, so a file that is
        not a mapstore store is left exactly as it was.
        """
        if write and only_read:
            # a caller's mistake, not a user's: it would otherwise read as "the file is read-only"
            raise ValueError("Store.open: write=True and only_read=True exclude each other")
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
        can_write = not only_read and os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)
        if write and not can_write:
            raise ReadOnlyStore(
                f"{path} is read-only; make it writable (chmod u+w) or copy it to a writable folder"
            )
        conn = gpkg.connect(path, readonly=not can_write, timeout=cls.lock_timeout())
        store = cls(path, conn, can_write)
        try:
            migrations.upgrade(store)
            if can_write:
                store.recover_folders()
            store.seal_edits()
        except BaseException:
            store.close()   # and forgotten: a Store that failed to open holds no lock a GDAL read must wait on
            raise
        return store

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
                return layers[name[:-8]]   # the same rows (a _history name is not: reads take --at)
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

    def _states(self, lay, at):
        """Where a read at ``at`` looks: the layer's table for the current state, else its whole history."""
        return lay.name if at is None else history.all_states(self._conn, lay.name)

    def count(self, layer, at=None, where=None, args=()):
        """Number of features of a layer at a version (current by default); ``where`` as in :meth:`read`."""
        lay = self.layer(layer)
        cond, cargs = self._alive(at)
        if where:
            cond = f"({cond}) AND ({where})"
        sql = gpkg.ddl("SELECT count(*) FROM {t} WHERE ", t=self._states(lay, at)) + cond  # mapstore's own cond
        return self._conn.execute(sql, (*cargs, *args)).fetchone()[0]

    def _select(self, lay, where, args, with_version=False, table=None):
        cols = ["feature_id"] + (["fid", "v_added", "v_removed"] if with_version else []) + lay.columns
        sel = ", ".join(cols + ([lay.geometry] if lay.geometry else []))
        for c in cols:
            gpkg.check_identifier(c)
        sql = "SELECT " + sel + gpkg.ddl(" FROM {t} WHERE ", t=table or lay.name) + where + " ORDER BY feature_id"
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
        if at is None and not where and arrow_read.readable(self, lay):
            df = arrow_read.read(self, lay)
            if df is not None:
                return df
        cond, cargs = self._alive(at)
        if where:
            cond = f"({cond}) AND ({where})"
        cols, rows = self._select(lay, cond, tuple(cargs) + tuple(args), table=self._states(lay, at))
        return self._frame(lay, cols, rows)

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
        cols, rows = self._select(lay, cond, args, table=self._states(lay, at))
        return [versions.row_dict(lay, cols, r) for r in rows]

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
        every envelope for each row, far slower."""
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
        """Changes between version ``since`` and ``until`` (current by default): {layer: LayerDiff}
        (:func:`mapstore.store.versions.diff`)."""
        return versions.diff(self, since, until, layers)

    # --- writing --------------------------------------------------------------------
    def _begin(self):
        try:
            with arrow_read.file_lock(self.path):   # never while GDAL has this file open (arrow_read.read)
                self._conn.execute("BEGIN IMMEDIATE")
            self._assert_sound()
        except sqlite3.OperationalError as e:
            if "locked" in str(e) or "busy" in str(e):
                raise StoreLocked(
                    f"{self.path} is being written by another process (waited {self.lock_timeout():g} s); "
                    f"run the command again when it has finished"
                ) from None
            if "readonly" in str(e):
                raise ReadOnlyStore(f"{self.path} is read-only; make it writable and run the command again") from None
            raise

    def _assert_sound(self):
        """Before the first write of this Store: SQLite's quick check, under the write lock, so that nothing
        is ever written to a damaged file (a write can spread the damage, or hide it)."""
        if self._sound:
            return
        try:
            rows = self._conn.execute("PRAGMA quick_check(5)").fetchall()
            found = "; ".join(r[0] for r in rows if r[0] != "ok")
        except sqlite3.DatabaseError as e:
            found = str(e)
        if found:
            self._conn.execute("ROLLBACK")
            raise damaged(self.path, found)
        self._sound = True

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
            folders.pause_point("stage")   # tests: a Ctrl-C or kill inside the transaction, at a known step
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
        grows = lay.history_view   # every state ever: its extent only grows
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
            if ext[0] is not None:
                self._conn.execute(
                    "UPDATE gpkg_contents SET last_change = ?, min_x = min(coalesce(min_x, ?), ?),"
                    " min_y = min(coalesce(min_y, ?), ?), max_x = max(coalesce(max_x, ?), ?),"
                    " max_y = max(coalesce(max_y, ?), ?) WHERE table_name = ?",
                    (now, ext[0], ext[0], ext[1], ext[1], ext[2], ext[2], ext[3], ext[3], grows))
            else:
                self._conn.execute("UPDATE gpkg_contents SET last_change = ? WHERE table_name = ?", (now, grows))
        else:
            for n in (*names, grows):
                self._conn.execute("UPDATE gpkg_contents SET last_change = ? WHERE table_name = ?", (now, n))
