"""Edits from any client become versions (schema 0009).

A map editor moves, retypes, deletes or adds a feature in QGIS, with
``ogrinfo -sql``, fiona or plain SQLite, through ``<layer>_current`` or the
layer's table. mapstore cannot run inside those programs, so the database does
the bookkeeping itself with triggers, in the manner of Kart's working copies:

- every layer's table gets triggers that copy the state an edited row had at
  the last version into ``mapstore_edits_<layer>`` (only the first edit of a
  row counts: that is the state history must keep), and that refuse edits which
  would break the versioning (``fid``, ``feature_id``, ``v_added``,
  ``v_removed``). Since schema 0012 the table holds current states only, and
  history is out of an editor's reach in ``<layer>_past``
  (:mod:`mapstore.store.history`);
- a feature added to a table without ``feature_id`` (as QGIS and GDAL add
  one) gets the next feature id; its ``v_added`` stays empty until the edit
  becomes a version;
- every ``<layer>_current`` view gets INSTEAD OF triggers, so SQL on the view
  (``ogrinfo -sql``, sqlite3) edits the current state. GDAL's feature API
  (QGIS, fiona) cannot save through a view: it counts the rows the statement
  itself changed, which for a view is none, and calls the edit failed. Those
  clients edit the layer's table, the layer's own name.

Triggers fire per row and SQLite tells them neither where a client's
transaction ends nor which program the client is, so the log is turned into a
version by mapstore itself (:func:`seal`), the next time it opens the store and
before any stage reads or writes: one ``edit`` version with ordinary
``v_added``/``v_removed`` rows, which ``log`` and ``diff --since`` show like any
stage. A version, once mapstore has shown it, never changes.

The log tables hold plain columns (no JSON), so values round-trip exactly, and
the table triggers call no GeoPackage SQL function: a client without them
(the sqlite3 shell) can still edit attributes.
"""

import difflib
import re

from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.store import gpkg, history
from mapstore.taxonomy import MAP_CLASSES, OTHER_SIGN, SIGN_COLORS, short_name

WRITING = "mapstore_writing"   # a row while mapstore itself writes (never committed)

_MANAGED = ("fid", "feature_id", "v_added", "v_removed")

_OP, _DELETED, _WHEN = "edit_op", "edit_deleted", "edit_utc"

_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')"


def log_table(table):
    return gpkg.check_identifier(f"mapstore_edits_{table}")


def _columns(conn, table):
    """(name, declared type) of a table's columns, from its schema."""
    return [(gpkg.check_identifier(r[1]), r[2] or "") for r in conn.execute(gpkg.ddl("PRAGMA table_info({t})",
                                                                                     t=table))]


def _layers(conn):
    return [gpkg.check_identifier(r[0]) for r in conn.execute("SELECT table_name FROM mapstore_layers ORDER BY rowid")]


def _sql_type(declared):
    """A column's declared type from the schema, checked to be plain words (it enters DDL text)."""
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9 ]*", declared or "BLOB"):
        raise ValueError(f"unexpected column type {declared!r}")
    return declared or "BLOB"


def installed(conn):
    return conn.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?", (WRITING,
                                                                                                 )).fetchone()[0] > 0


def install(conn):
    """(Re)create the log table and the triggers of every layer from its current columns.

    Called by the migrations (inside their transaction), after any schema change, when no edit is pending.
    """
    for t in _layers(conn):
        _install_layer(conn, t)


def _install_layer(conn, t):
    log = log_table(t)
    if conn.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?", (log,)).fetchone()[0]:
        if conn.execute(gpkg.ddl("SELECT count(*) FROM {l}", l=log)).fetchone()[0]:
            raise RuntimeError(f"edits of {t} are pending; seal them before changing the schema")
        conn.execute(gpkg.ddl("DROP TABLE {l}", l=log))
    for (name,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'trigger' AND name LIKE ?",
                                (f"mapstore_edit_{t}_%",)).fetchall():
        conn.execute(gpkg.ddl("DROP TRIGGER {n}", n=name))
    cols = _columns(conn, t)
    names = [c for c, _ in cols]
    rest = [c for c in names if c != "fid"]                        # feature_id, v_added, v_removed, geom, ...
    free = [c for c in names if c not in _MANAGED]                 # what an editor may change
    decl = ", ".join(gpkg.check_identifier(c) + " " + _sql_type(ty) for c, ty in cols if c != "fid")
    conn.execute(gpkg.ddl("CREATE TABLE {log} (fid INTEGER PRIMARY KEY NOT NULL, {op} TEXT NOT NULL, "
                          "{deleted} INTEGER NOT NULL DEFAULT 0, {when} TEXT NOT NULL, ",
                          log=log, op=_OP, deleted=_DELETED, when=_WHEN) + decl + ")")
    marker = f"NOT EXISTS (SELECT 1 FROM {WRITING})"
    old = ", ".join(f"OLD.{c}" for c in rest)
    log_cols = ", ".join(["fid", _OP, _WHEN] + rest)
    v = f"{t}_current"
    # a new feature's id comes after every id of the layer, its past's too (schema 0012)
    next_feature = f"(SELECT coalesce(max(feature_id), 0) + 1 FROM {t})"
    if conn.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = ?",
                    (f"{t}_past",)).fetchone()[0]:
        p = history.past_table(t)
        next_feature = (f"(SELECT max(coalesce((SELECT max(feature_id) FROM {t}), 0), "
                        f"coalesce((SELECT max(feature_id) FROM {p}), 0)) + 1)")
    kept = (f"mapstore: fid, feature_id, v_added and v_removed of {t} are kept by mapstore and cannot be edited; "
            "edit the other columns, or delete the feature")
    # every name below is a column or table of the store's own schema, checked by check_identifier
    triggers = [
        # a statement like "UPDATE t ... WHERE feature_id = 1" meets every state of the feature: it changes
        # the current one, and the rows of history stay as they were (skipped, not refused)
        f"""CREATE TRIGGER mapstore_edit_{t}_guard_update BEFORE UPDATE ON {t} WHEN {marker}
BEGIN
  SELECT RAISE(IGNORE) WHERE OLD.v_removed IS NOT NULL AND NEW.v_removed IS OLD.v_removed;
  SELECT RAISE(ABORT, '{kept}')
   WHERE NEW.fid IS NOT OLD.fid OR NEW.feature_id IS NOT OLD.feature_id OR NEW.v_added IS NOT OLD.v_added
      OR NEW.v_removed IS NOT OLD.v_removed;
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_update AFTER UPDATE ON {t} WHEN {marker}
BEGIN
  INSERT OR IGNORE INTO {log} ({log_cols}) VALUES (OLD.fid, 'update', {_NOW}, {old});
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_guard_delete BEFORE DELETE ON {t} WHEN {marker} AND OLD.v_removed \
IS NOT NULL
BEGIN
  SELECT RAISE(IGNORE);
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_delete AFTER DELETE ON {t} WHEN {marker}
BEGIN
  INSERT OR IGNORE INTO {log} ({log_cols}) VALUES (OLD.fid, 'delete', {_NOW}, {old});
  UPDATE {log} SET {_DELETED} = 1 WHERE fid = OLD.fid;
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_guard_insert BEFORE INSERT ON {t} WHEN {marker}
BEGIN
  SELECT RAISE(ABORT, 'mapstore: a new feature of {t} cannot start as history; leave v_removed empty')
   WHERE NEW.v_removed IS NOT NULL;
END""",
        # a client adding to the table leaves feature_id empty (QGIS, GDAL): the next one. v_added stays empty
        # (a foreign key: the version does not exist yet) until mapstore makes the edit a version
        f"""CREATE TRIGGER mapstore_edit_{t}_insert AFTER INSERT ON {t} WHEN {marker}
BEGIN
  INSERT OR IGNORE INTO {log} (fid, {_OP}, {_WHEN}) VALUES (NEW.fid, 'insert', {_NOW});
  INSERT INTO {WRITING} (command) VALUES ('edit');
  UPDATE {t} SET feature_id = {next_feature}
   WHERE fid = NEW.fid AND NEW.feature_id IS NULL;
  DELETE FROM {WRITING};
END""",
        # SQL on the view (ogrinfo -sql, sqlite3): the statement goes to the table's row, whose triggers
        # log and guard it
        f"""CREATE TRIGGER mapstore_edit_{t}_view_insert INSTEAD OF INSERT ON {v}
BEGIN
  INSERT INTO {t} ({', '.join(free)}) VALUES ({', '.join(f'NEW.{c}' for c in free)});
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_view_update INSTEAD OF UPDATE ON {v}
BEGIN
  UPDATE {t} SET {', '.join(f'{c} = NEW.{c}' for c in names)} WHERE fid = OLD.fid;
END""",
        f"""CREATE TRIGGER mapstore_edit_{t}_view_delete INSTEAD OF DELETE ON {v}
BEGIN
  DELETE FROM {t} WHERE fid = OLD.fid;
END""",
    ]
    for sql in triggers:
        conn.execute(sql)


def pending(conn):
    """How many rows other clients have edited since the last version (0 before schema 0009)."""
    if not installed(conn):
        return 0
    return sum(conn.execute(gpkg.ddl("SELECT count(*) FROM {l}", l=log_table(t))).fetchone()[0]
               for t in _layers(conn))


def seal(store, writer):
    """Turn every logged edit into rows of ``writer``'s version: returns {layer: {added, modified, removed}}
    (feature ids) for the layers that really changed. Runs inside the writer's transaction."""
    conn = store._conn
    out = {}
    for t in _layers(conn):
        log = log_table(t)
        rows = conn.execute(gpkg.ddl("SELECT * FROM {l} ORDER BY fid", l=log)).fetchall()
        if not rows:
            continue
        names = [c for c, _ in _columns(conn, t)]
        rest = [c for c in names if c != "fid"]
        lay = store.layer(t)
        logged = [d[0] for d in conn.execute(gpkg.ddl("SELECT * FROM {l} LIMIT 0", l=log)).description]
        got = dict(added=[], modified=[], removed=[])
        # t, rest: the store's own table and column names, each through check_identifier (_layers, _columns)
        sel = f"SELECT {', '.join(rest)} FROM {t} WHERE fid = ?"
        # an ended state goes straight to the layer's past (schema 0012), with a fid of its own
        ended = history.past_table(t) if history.installed(conn) else t
        insert = f"INSERT INTO {ended} ({', '.join(['fid'] + rest)}) VALUES ({', '.join('?' * (len(rest) + 1))})"
        for r in rows:
            r = dict(zip(logged, r))
            fid = r["fid"]
            cur = conn.execute(sel, (fid,)).fetchone()
            if r[_OP] == "insert":
                if cur is None:                       # added and deleted again before mapstore looked
                    continue
                cur = dict(zip(rest, cur))
                feature = _fresh_feature_id(conn, t, cur["feature_id"], fid)
                conn.execute(gpkg.ddl("UPDATE {t} SET feature_id = ?, v_added = ?, v_removed = NULL WHERE fid = ?",
                                      t=t),
                             (feature, writer.version, fid))
                got["added"].append(feature)
                continue
            old = [r[c] for c in rest]
            state = dict(zip(rest, old), v_removed=writer.version)
            if cur is None:                           # deleted: its last state comes back as history
                conn.execute(insert, [fid] + [state[c] for c in rest])
                got["removed"].append(r["feature_id"])
            elif not _same(lay, dict(zip(rest, cur)), dict(zip(rest, old))):
                conn.execute(insert, [history_fid(conn, t)] + [state[c] for c in rest])
                conn.execute(gpkg.ddl("UPDATE {t} SET v_added = ? WHERE fid = ?", t=t), (writer.version, fid))
                got["modified"].append(r["feature_id"])
        conn.execute(gpkg.ddl("DELETE FROM {l}", l=log))
        if any(got.values()):
            out[t] = {k: sorted(v) for k, v in got.items() if v}
            writer.touched.add(t)
    return out


def history_fid(conn, t):
    """A fid for a state written into the past: the next of the layer's, which the table's AUTOINCREMENT is
    told, so that it never gives the number to a new row (fids are unique over a layer's whole history)."""
    if not history.installed(conn):
        return None
    fid = history.next_ids(conn, t)[0] + 1
    if not conn.execute("UPDATE sqlite_sequence SET seq = max(seq, ?) WHERE name = ?", (fid, t)).rowcount:
        conn.execute("INSERT INTO sqlite_sequence (name, seq) VALUES (?, ?)", (t, fid))
    return fid


def _fresh_feature_id(conn, t, feature_id, fid):
    """The feature id an added row keeps: its own unless another row (of any version) has it."""
    if feature_id is not None:
        clash = conn.execute(gpkg.ddl("SELECT count(*) FROM {h} WHERE feature_id = ? AND fid != ?",
                                      h=history.all_states(conn, t)), (feature_id, fid)).fetchone()[0]
        if not clash:
            return int(feature_id)
    return history.next_ids(conn, t)[1] + 1


def _same(lay, a, b):
    """Whether two states of a row are the same feature state: attributes equal and geometries equal
    (decoded: a client may rewrite an unchanged point with another GeoPackage header)."""
    g = lay.geometry
    if any(a[c] != b[c] for c in a if c != g):
        return False
    if g is None or a[g] == b[g]:
        return True
    if a[g] is None or b[g] is None:
        return False
    ga, gb = gpkg.decode([a[g], b[g]])
    return ga.equals_exact(gb, 0.0) and ga.has_z == gb.has_z


def follow_edits(store, writer, changed):
    """The temporary layer (the current belief that detect-changes compares drives with) follows hand edits
    of the semantic layer in the same version: a moved or retyped sign is believed where and what the editor
    says, a deleted one no more, an added one as confirmed. Returns how many belief rows followed."""
    sem = changed.get("semantic_signs") or {}
    n = 0
    for fid in sem.get("modified", []) + sem.get("removed", []):
        tmp = store.read("temporary_signs", where="semantic_feature_id = ?", args=(int(fid),))
        if not len(tmp):
            continue
        if fid in sem.get("removed", []):
            writer.remove("temporary_signs", tmp["feature_id"].tolist())
        else:
            s = store.read("semantic_signs", where="feature_id = ?", args=(int(fid),)).iloc[0]
            rows = tmp.drop(columns="geometry").to_dict("records")
            for r in rows:
                r.update(geometry=s.geometry, sign_class=s.sign_class)
            writer.update("temporary_signs", rows)
        n += len(tmp)
    for fid in sem.get("added", []):
        s = store.read("semantic_signs", where="feature_id = ?", args=(int(fid),)).iloc[0]
        writer.add("temporary_signs", [dict(geometry=s.geometry, sign_class=s.sign_class, status="confirmed",
                                            semantic_feature_id=int(fid), evidence_count=0, n_vehicles=0,
                                            n_days=0, first_seen=s.date_detected, last_seen=s.date_detected)])
        n += 1
    return n


def edit(store, layer, feature_id, values=None, delete=False, move=None):
    """``mapstore edit``: a scripted correction of one current feature, as one ``edit`` version.

    ``values``: {column: text} (converted by the column's type; ``null`` or empty: no value); ``delete``:
    remove the feature; ``move``: (lon, lat), the height kept. Returns the version's report.
    """
    lay = store.layer(layer)
    values = dict(values or {})
    if delete and (values or move):
        raise BadInput("--delete cannot be combined with --set or --move")
    if not (delete or values or move):
        raise BadInput("nothing to edit: give --set KEY=VALUE, --move LON LAT or --delete")
    bad = [k for k in values if k not in lay.columns]
    if bad:
        kept = [k for k in bad if k in _MANAGED or k == lay.geometry]
        if kept:
            raise BadInput(f"{', '.join(kept)} of {lay.name} cannot be set: fid, feature_id, v_added and v_removed "
                           f"are kept by mapstore, and the geometry moves with --move")
        raise BadInput(f"layer {lay.name} has no column(s) {', '.join(bad)}; its columns are: {', '.join(lay.columns)}")
    if move is not None and not lay.geometry:
        raise BadInput(f"layer {lay.name} has no geometry to move")
    if "sign_class" in values:
        _check_class(values["sign_class"])
        if "color" in lay.columns and "color" not in values:   # a retyped sign takes its new class's colour
            values["color"] = SIGN_COLORS.get(values["sign_class"], "white")
    cur = store.read(lay.name, where="feature_id = ?", args=(int(feature_id),))
    if not len(cur):
        raise BadInput(f"no current feature {feature_id} in {lay.name} (see mapstore diff or the {lay.current_view} "
                       "layer)")
    params = dict(client="mapstore edit", layer=lay.name, feature=int(feature_id), set=values, delete=delete,
                  move=list(move) if move is not None else None)
    with store.stage("edit", params) as w:
        if delete:
            w.remove(lay.name, [int(feature_id)])
            changed = {lay.name: dict(removed=[int(feature_id)])}
        else:
            row = cur.iloc[0].to_dict()
            for k, text in values.items():
                row[k] = _typed(lay, k, text)
            if move is not None:
                lon, lat = float(move[0]), float(move[1])
                if not (-180 <= lon <= 180 and -90 <= lat <= 90):
                    raise BadInput(f"--move {lon} {lat} is not a longitude and latitude in degrees (WGS84)")
                g = row["geometry"]
                row["geometry"] = Point(lon, lat, g.z) if g is not None and g.has_z else Point(lon, lat)
            w.update(lay.name, [row])
            changed = {lay.name: dict(modified=[int(feature_id)])}
        w.report = dict(layers=changed, features=1, client="mapstore edit",
                        belief_followed=follow_edits(store, w, changed))
    return w.report


def _check_class(name):
    """BadInput unless ``name`` is a class of the map's taxonomy, with the names nearest it."""
    if name in MAP_CLASSES:
        return
    words = [w for w in re.split(r"[-_ ]+", str(name).lower()) if w and w not in ("sign", "g1", "g2")]
    # the classes whose name part holds every word given, the likeliest first
    near = sorted((c for c in MAP_CLASSES if words and all(w in short_name(c) for w in words)),
                  key=lambda c: -difflib.SequenceMatcher(None, str(name), c).ratio())
    near += [c for c in difflib.get_close_matches(str(name), MAP_CLASSES, n=3, cutoff=0.5) if c not in near]
    hint = f"; did you mean {', '.join(near[:3])}?" if near else "; see the sign classes in docs/formats.md"
    raise BadInput(f"{name!r} is not a sign class of the map (Mapillary's category--name--gN, or {OTHER_SIGN})"
                   f"{hint}")


def _typed(lay, column, text):
    """A --set value as the column's type."""
    if text is None or str(text).strip().lower() in ("", "null", "none"):
        return None
    kind = lay.types.get(column, "")
    try:
        if "INT" in kind:
            return int(text)
        if any(k in kind for k in ("REAL", "DOUBLE", "FLOAT")):
            return float(text)
    except ValueError:
        raise BadInput(f"{column} of {lay.name} holds numbers ({kind}); {text!r} is not one") from None
    return str(text)
