"""The store's schema: the numbered SQL files of ``mapstore.schema``, applied in order and recorded in
``mapstore_migrations``, each with what is easier done in Python than in SQL.

A store of an older mapstore is upgraded when it is opened; one of a newer mapstore is refused.
"""

import datetime as _dt
import importlib.resources
import sqlite3

from mapstore.errors import NotAGeoPackage, NotAMapstore, ReadOnlyStore, StoreTooNew, damaged, is_damaged
from mapstore.store import edits, gpkg, history
from mapstore.store.styles import install


def _install_styles(conn):
    install(conn)


def _split_history(conn):
    """Migration 0012: each layer's table keeps its current rows; the rest move to its past, shown with them
    by ``<layer>_history`` (:mod:`mapstore.store.history`)."""
    history.install(conn)
    install(conn, suffixes=("_history",))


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
    conn.execute("PRAGMA schema_version = " + str(int(cookie) + 1))   # no bound parameters in a PRAGMA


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
               "0009_edit_tracking": _ids_optional, "0010_sign_aggregation": _current_indexes,
               history.MIGRATION: _split_history}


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


def apply(conn, name, sql):
    """Run one schema file on ``conn`` and derive the standard parts of every new layer.

    Called inside the caller's transaction: a migration and its record
    commit together or not at all.
    """
    exists = conn.execute(
        "SELECT count(*) FROM sqlite_master WHERE type='table' AND name='mapstore_layers'"
    ).fetchone()[0]
    before = {r[0] for r in conn.execute("SELECT table_name FROM mapstore_layers")} if exists else set()
    tracked = edits.installed(conn)
    if tracked:   # a migration's own writes are mapstore's, not an editor's
        conn.execute("INSERT INTO mapstore_writing (command) VALUES ('migrate')")
    split = history.installed(conn)
    if split:   # the views and triggers that name every column are made again from the new columns below
        history.drop_derived(conn)
    for stmt in _statements(sql):
        conn.execute(stmt)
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
    if split:
        history.install(conn)
    if tracked:
        conn.execute("DELETE FROM mapstore_writing")
    if edits.installed(conn):
        edits.install(conn)   # the edit triggers follow every layer's columns as the schema grows
    conn.execute("INSERT INTO mapstore_migrations VALUES (?, ?)", (name, utc_now()))


def upgrade(store):
    """Check that ``store`` is a mapstore of a schema this mapstore knows, and apply the migrations it lacks
    (one transaction; a read-only store that needs one is refused)."""
    try:
        has = store._conn.execute(
            "SELECT count(*) FROM sqlite_master WHERE type='table' AND name='mapstore_migrations'"
        ).fetchone()[0]
    except sqlite3.DatabaseError as e:
        if is_damaged(e):
            raise damaged(store.path, e) from None
        raise NotAGeoPackage(f"{store.path} is not a readable GeoPackage ({e})") from None
    if not has:
        raise NotAMapstore(
            f"{store.path} is a GeoPackage made by another tool (no mapstore tables); "
            f"create a store with: mapstore init NEW.gpkg"
        )
    applied = [r[0] for r in store._conn.execute("SELECT name FROM mapstore_migrations ORDER BY name")]
    known = migrations()
    known_names = [n for n, _ in known]
    unknown = [n for n in applied if n not in known_names]
    if unknown:
        raise StoreTooNew(
            f"{store.path} was written by a newer mapstore (schema {unknown[-1]}); "
            f"upgrade mapstore to read it"
        )
    pending = [(n, s) for n, s in known if n not in applied]
    if pending and store.writable and edits.pending(store._conn):
        store.seal_edits()   # with the triggers of the schema the edits were made under
    if pending:
        if not store.writable:
            raise ReadOnlyStore(
                f"{store.path} needs a schema upgrade ({pending[-1][0]}) but is read-only; "
                f"make it writable and run the command again"
            )
        store._begin()
        try:
            for name, sql in pending:
                apply(store._conn, name, sql)
            store._conn.execute("COMMIT")
        except BaseException:
            store._conn.execute("ROLLBACK")
            raise
        store._layers = None
