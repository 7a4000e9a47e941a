"""A layer's name is its current map; its history has a name that says so (schema 0012).

A GIS user who opens ``semantic_signs`` in QGIS or ``ogr2ogr`` means today's signs, so each layer's table
holds the current state of its features only, and is the layer to open, style and edit (its edit triggers,
:mod:`mapstore.store.edits`, make every edit a version). The states a feature had before are moved, the
moment a version ends them, into ``<layer>_past``, a plain table of the same columns; the view
``<layer>_history`` shows both, every state ever stored, with ``v_added`` and ``v_removed``. The view
``<layer>_current`` stays, the same rows as the table, because users' QGIS projects and scripts name it.

The move is a trigger on the table (an UPDATE of ``v_removed``), not code of mapstore's writer, so that
any way a version ends a state keeps the table current; a sealed edit writes the ended state into the past
itself. ``fid`` is kept, and is unique
over the table and its past (the table's AUTOINCREMENT never gives a number twice); ``feature_id`` is
too, which is why a new feature's id is the next after both tables' highest.
"""

from mapstore.store import gpkg

MIGRATION = "0012_history_tables"


def past_table(t):
    return gpkg.check_identifier(f"{t}_past")


def history_view(t):
    return gpkg.check_identifier(f"{t}_history")


def _exists(conn, name, kind="table"):
    return conn.execute("SELECT count(*) FROM sqlite_master WHERE type = ? AND name = ?",
                        (kind, name)).fetchone()[0] > 0


def installed(conn):
    """Whether the store's layers are split into current tables and their past (schema 0012 or later)."""
    return _exists(conn, "mapstore_migrations") and conn.execute(
        "SELECT count(*) FROM mapstore_migrations WHERE name = ?", (MIGRATION,)).fetchone()[0] > 0


def _layers(conn):
    return [gpkg.check_identifier(r[0]) for r in conn.execute("SELECT table_name FROM mapstore_layers ORDER BY rowid")]


def _columns(conn, t):
    """(name, declared type) of a table's columns, in table order."""
    out = []
    for r in conn.execute(gpkg.ddl("PRAGMA table_info({t})", t=t)):
        declared = r[2] or "BLOB"
        if not all(w.isalnum() for w in declared.split()):   # it enters DDL text
            raise ValueError(f"unexpected column type {declared!r} in {t}")
        out.append((gpkg.check_identifier(r[1]), declared))
    return out


def columns(conn, t):
    """The names of a layer's columns, in table order (its past's are the same)."""
    return [c for c, _ in _columns(conn, t)]


def next_ids(conn, t):
    """(highest fid, highest feature_id) over a layer's table and its past: the numbers a new row goes past."""
    parts = [t] + ([past_table(t)] if _exists(conn, f"{t}_past") else [])
    fid = feature = 0
    for p in parts:
        a, b = conn.execute(gpkg.ddl("SELECT coalesce(max(fid), 0), coalesce(max(feature_id), 0) FROM {p}",
                                     p=p)).fetchone()
        fid, feature = max(fid, a), max(feature, b)
    return fid, feature


def all_states(conn, t):
    """The table or view that holds every state of layer ``t``: its history once the store has one."""
    return history_view(t) if _exists(conn, f"{t}_history", "view") else t


def drop_derived(conn):
    """Drop the history views and move triggers, which a migration changing a layer's columns would break;
    :func:`install` makes them again from the new columns."""
    for t in _layers(conn):
        conn.execute(gpkg.ddl("DROP VIEW IF EXISTS {v}", v=history_view(t)))
        conn.execute(gpkg.ddl("DROP TRIGGER IF EXISTS {n}", n=f"mapstore_history_{t}_update"))


def install(conn):
    """Give every layer its past table, history view and move triggers, from the table's columns (inside the
    caller's transaction). A layer that had none yet moves its ended states into the past table now."""
    for t in _layers(conn):
        _install_layer(conn, t)


def _install_layer(conn, t):
    p, v = past_table(t), history_view(t)
    cols = _columns(conn, t)
    names = [c for c, _ in cols]
    if not _exists(conn, p):
        decl = ", ".join(f"{c} {ty}" for c, ty in cols if c != "fid")
        conn.execute(gpkg.ddl("CREATE TABLE {p} (fid INTEGER PRIMARY KEY NOT NULL, ", p=p) + decl + ")")
        # what the history's reads ask of it: a feature's states (diffs, ids), and the versions' bounds
        for c in ("feature_id", "v_added", "v_removed"):
            conn.execute(gpkg.ddl("CREATE INDEX idx_{p}_{c} ON {p}({c})", p=p, c=c))
        listed = ", ".join(names)
        conn.execute(gpkg.ddl("INSERT INTO {p} (", p=p) + listed + gpkg.ddl(") SELECT ", p=p) + listed +
                     gpkg.ddl(" FROM {t} WHERE v_removed IS NOT NULL", t=t))
        conn.execute(gpkg.ddl("DELETE FROM {t} WHERE v_removed IS NOT NULL", t=t))
    else:   # a migration added columns to the table: the past gets them too, in the same order
        have = {c for c, _ in _columns(conn, p)}
        for c, ty in cols:
            if c not in have:
                conn.execute(gpkg.ddl("ALTER TABLE {p} ADD COLUMN {c} ", p=p, c=c) + ty)
    listed = ", ".join(gpkg.check_identifier(c) for c in names)   # the columns of the store's own schema
    conn.execute(gpkg.ddl("DROP VIEW IF EXISTS {v}", v=v))
    conn.execute(gpkg.ddl("CREATE VIEW {v} AS SELECT ", v=v) + listed + gpkg.ddl(" FROM {t} UNION ALL SELECT ", t=t)
                 + listed + gpkg.ddl(" FROM {p}", p=p))
    # an UPDATE of v_removed alone: the R-tree's triggers (UPDATE OF the geometry, or of the fid) do not
    # fire, so the row's index entry goes with the DELETE. An ended state written whole goes straight into
    # the past (edits.seal), not through the table, whose R-tree triggers would run after this one
    name = f"mapstore_history_{t}_update"
    conn.execute(gpkg.ddl("DROP TRIGGER IF EXISTS {n}", n=name))
    conn.execute(gpkg.ddl("CREATE TRIGGER {n} AFTER UPDATE OF v_removed ON {t} WHEN NEW.v_removed IS NOT NULL\n"
                          "BEGIN\n  INSERT INTO {p} (", n=name, t=t, p=p) + listed + ") SELECT " + listed +
                 gpkg.ddl(" FROM {t} WHERE fid = NEW.fid;\n  DELETE FROM {t} WHERE fid = NEW.fid;\nEND", t=t))
    _register(conn, t, v)


def _register(conn, t, v):
    """List the history view in gpkg_contents (and its geometry), as the table is, so GDAL and QGIS open it."""
    if conn.execute("SELECT count(*) FROM gpkg_contents WHERE table_name = ?", (v,)).fetchone()[0]:
        return
    conn.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id, min_x, min_y,"
                 " max_x, max_y) SELECT ?, data_type, ?, ?, srs_id, min_x, min_y, max_x, max_y"
                 " FROM gpkg_contents WHERE table_name = ?",
                 (v, v, f"{t}: every state it ever had (v_added, v_removed)", t))
    geom = conn.execute("SELECT column_name, geometry_type_name, srs_id, z, m FROM gpkg_geometry_columns"
                        " WHERE table_name = ?", (t,)).fetchone()
    if geom:
        conn.execute("INSERT INTO gpkg_geometry_columns VALUES (?, ?, ?, ?, ?, ?)", (v,) + tuple(geom))
