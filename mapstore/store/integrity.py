"""What ``mapstore info --check`` finds wrong with a store's file, before anything reads it as a map.

Three layers of checks, each only when the one before it passed (a malformed file answers nothing else
reliably):

1. SQLite's own ``quick_check`` (``integrity_check`` with ``full``): pages, b-trees, indexes.
2. GeoPackage's R-trees: SQLite's ``rtreecheck`` of each, and one entry per feature with a geometry.
3. The versions' invariants: every row's ``v_added`` and ``v_removed`` name versions of the store, a row
   is removed after it was added, and no two states of one feature are alive at one version.

The file is opened read-only here, so a check never writes to a damaged store.
"""

import sqlite3

from mapstore.store import gpkg, history

# beyond this many, SQLite's findings are counted, not listed
MAX_LISTED = 10
# PRAGMA takes no bound parameters: the two statements are fixed text, chosen by name (one finding more
# than are listed, to tell that there are more)
_PRAGMAS = {p: f"PRAGMA {p}({MAX_LISTED + 1:d})" for p in ("quick_check", "integrity_check")}


def check(path, full=False):
    """The problems of the store at ``path``: {"sqlite": [...], "rtree": [...], "versions": [...]}, each a
    list of one-line findings (empty when that check passed or did not run), and ``checked``, the checks
    that ran."""
    out = dict(sqlite=[], rtree=[], versions=[], checked=[])
    uri = "file:" + str(path).replace("?", "%3f").replace("#", "%23") + "?mode=ro"
    try:
        conn = sqlite3.connect(uri, uri=True, isolation_level=None)
        gpkg.register_functions(conn)
    except sqlite3.Error as e:
        out["sqlite"].append(f"SQLite cannot open the file: {e}")
        return out
    try:
        out["checked"].append("integrity_check" if full else "quick_check")
        out["sqlite"] = _sqlite(conn, full)
        if out["sqlite"]:
            return out
        out["checked"].append("rtree")
        layers = _layers(conn)
        out["rtree"] = _rtrees(conn, layers)
        out["checked"].append("versions")
        out["versions"] = _versions(conn, layers)
    except sqlite3.DatabaseError as e:   # damage the page check did not reach
        out["sqlite"].append(f"SQLite: {e}")
    finally:
        conn.close()
    return out


def _sqlite(conn, full):
    pragma = "integrity_check" if full else "quick_check"
    try:
        rows = [r[0] for r in conn.execute(_PRAGMAS[pragma])]
    except sqlite3.DatabaseError as e:
        return [f"SQLite: {e}"]
    found = [r for r in rows if r != "ok"]
    if len(found) > MAX_LISTED:
        found = found[:MAX_LISTED] + [f"... and more ({pragma} stops at {MAX_LISTED + 1})"]
    return [f"SQLite {pragma}: {r}" for r in found]


def _layers(conn):
    """(table, geometry column or None) of every mapstore layer."""
    geom = dict(conn.execute("SELECT table_name, column_name FROM gpkg_geometry_columns").fetchall())
    return [(gpkg.check_identifier(t), geom.get(t)) for (t,) in conn.execute("SELECT table_name FROM mapstore_layers")]


def _rtrees(conn, layers):
    problems = []
    for t, g in layers:
        if g is None:
            continue
        rtree = gpkg.ddl("rtree_{t}_{g}", t=t, g=gpkg.check_identifier(g))
        (verdict,) = conn.execute("SELECT rtreecheck(?)", (rtree,)).fetchone()
        if verdict != "ok":
            problems.append(f"{rtree}: {' '.join(verdict.split())}")
        # a feature without a geometry (or an empty one) has no entry, as GDAL's triggers leave it
        (missing,) = conn.execute(gpkg.ddl(
            "SELECT count(*) FROM {t} WHERE {g} IS NOT NULL AND NOT ST_IsEmpty({g}) "
            "AND fid NOT IN (SELECT id FROM {r})", t=t, g=gpkg.check_identifier(g), r=rtree)).fetchone()
        (extra,) = conn.execute(gpkg.ddl("SELECT count(*) FROM {r} WHERE id NOT IN (SELECT fid FROM {t})",
                                         t=t, r=rtree)).fetchone()
        if missing:
            problems.append(f"{t}: {missing} feature(s) with a geometry missing from its R-tree {rtree}")
        if extra:
            problems.append(f"{t}: {extra} entry(ies) of its R-tree {rtree} name no feature")
    return problems


def _versions(conn, layers):
    problems = []
    pending = {t for (t,) in conn.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name LIKE 'mapstore_edits_%'")}
    for t, _ in layers:
        # a client's new row waits for its v_added until the next mapstore command seals the edit
        unsealed = f"mapstore_edits_{t}" in pending and conn.execute(
            gpkg.ddl("SELECT EXISTS (SELECT 1 FROM {e})", e=f"mapstore_edits_{t}")).fetchone()[0]
        h = history.all_states(conn, t)   # every state: the table's current ones and their past
        (bad_added,) = conn.execute(gpkg.ddl(
            "SELECT count(*) FROM {h} WHERE " + ("v_added IS NOT NULL AND " if unsealed else "") +
            "(v_added IS NULL OR v_added NOT IN (SELECT id FROM versions))", h=h)).fetchone()
        (bad_removed,) = conn.execute(gpkg.ddl(
            "SELECT count(*) FROM {h} WHERE v_removed IS NOT NULL "
            "AND (v_removed NOT IN (SELECT id FROM versions) OR v_removed <= v_added)", h=h)).fetchone()
        # schema 0012: the table holds the current states, its past the ended ones
        (ended_here,) = conn.execute(gpkg.ddl("SELECT count(*) FROM {t} WHERE v_removed IS NOT NULL", t=t)
                                     ).fetchone() if h != t else (0,)
        (open_past,) = conn.execute(gpkg.ddl("SELECT count(*) FROM {p} WHERE v_removed IS NULL",
                                             p=history.past_table(t))).fetchone() if h != t else (0,)
        overlaps = conn.execute(gpkg.ddl(
            "SELECT a.feature_id, a.fid, b.fid FROM {h} a JOIN {h} b ON a.feature_id = b.feature_id "
            "AND a.fid < b.fid AND a.v_added < coalesce(b.v_removed, 9e18) "
            "AND b.v_added < coalesce(a.v_removed, 9e18) ORDER BY a.feature_id LIMIT ?", h=h),
            (MAX_LISTED,)).fetchall()
        if ended_here:
            problems.append(f"{t}: {ended_here} ended state(s) in the table of current features "
                            f"(they belong in {t}_past)")
        if open_past:
            problems.append(f"{t}: {open_past} state(s) in {t}_past that no version ended")
        if bad_added:
            problems.append(f"{t}: {bad_added} row(s) added at a version the store does not have")
        if bad_removed:
            problems.append(f"{t}: {bad_removed} row(s) removed at a version the store does not have, "
                            f"or before they were added")
        for fid, a, b in overlaps:
            problems.append(f"{t}: feature {fid} has two states alive at once (rows fid {a} and {b})")
    return problems
