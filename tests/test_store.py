"""The store: a real GeoPackage, versioned layers, migrations, and the store commands."""

import json
import sqlite3

import pytest
import shapely
from conftest import sign
from shapely.geometry import Point

from mapstore.errors import NoSuchLayer, NoSuchVersion, StoreTooNew
from mapstore.store import gpkg
from mapstore.store.migrations import migrations
from mapstore.store.store import Store


def test_init_is_a_geopackage_by_the_book(store_path):
    con = sqlite3.connect(store_path)
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    assert con.execute("PRAGMA user_version").fetchone()[0] >= 10300
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"gpkg_spatial_ref_sys", "gpkg_contents", "gpkg_geometry_columns", "gpkg_extensions"} <= tables
    contents = {r[0]: r[1] for r in con.execute("SELECT table_name, data_type FROM gpkg_contents")}
    for name in ["geometric_cameras", "geometric_points", "semantic_signs", "temporary_signs",
                 "realtime_observations", "changes", "frames", "realtime_detections", "cautionary_areas"]:
        assert contents[name] == "features"
        assert contents[name + "_current"] == "features"
        assert f"rtree_{name}_geom" in tables
        ext = con.execute("SELECT extension_name FROM gpkg_extensions WHERE table_name=?", (name,)).fetchall()
        assert ext == [("gpkg_rtree_index",)]
    assert contents["drives"] == "attributes" and contents["versions"] == "attributes"
    srs = {r[0] for r in con.execute("SELECT srs_id FROM gpkg_geometry_columns")}
    assert srs == {4326}
    assert con.execute("SELECT id, command, parent FROM versions").fetchall() == [(0, "init", None)]


def test_versions_read_back_any_past_state(store_path):
    s = Store.open(store_path, write=True)
    with s.stage("one", {"a": 1}) as w:
        ids = w.add("semantic_signs", [sign(i) for i in range(5)])
    with s.stage("two") as w:
        w.remove("semantic_signs", ids[:2])
        w.update("semantic_signs", [dict(sign(9, cls="regulatory--yield--g1"), feature_id=ids[2])])
    assert s.head() == 2
    assert [v["parent"] for v in s.versions()] == [None, 0, 1]
    assert s.count("semantic_signs", at=0) == 0
    assert sorted(s.read("semantic_signs", at=1)["feature_id"]) == ids
    now = s.read("semantic_signs")
    assert sorted(now["feature_id"]) == ids[2:]
    assert now.set_index("feature_id").loc[ids[2], "sign_class"] == "regulatory--yield--g1"
    assert s.read("semantic_signs", at=1).set_index("feature_id").loc[ids[2], "sign_class"] == "regulatory--stop--g1"
    d = s.diff(1)["semantic_signs"]
    assert [r["feature_id"] for r in d.removed] == ids[:2]
    assert [(o["feature_id"], n["sign_class"]) for o, n in d.modified] == [(ids[2], "regulatory--yield--g1")]
    assert d.added == []
    assert len(s.diff(2)["semantic_signs"]) == 0
    s.close()


def test_failed_stage_leaves_previous_version(store_path):
    s = Store.open(store_path, write=True)
    with s.stage("ok") as w:
        w.add("semantic_signs", [sign(1)])
    with pytest.raises(ZeroDivisionError):
        with s.stage("boom") as w:
            w.add("semantic_signs", [sign(i) for i in range(100)])
            raise ZeroDivisionError("a bug in the middle of a stage")
    assert s.head() == 1 and s.count("semantic_signs") == 1
    assert [v["command"] for v in s.versions()] == ["init", "ok"]
    s.close()


def test_a_store_opened_only_to_read_cannot_be_asked_to_write(store_path):
    with Store.open(store_path, only_read=True) as s:
        assert not s.writable
    with pytest.raises(ValueError, match="exclude each other"):
        Store.open(store_path, write=True, only_read=True)


def test_rtree_rows_equal_features(store_path):
    s = Store.open(store_path, write=True)
    with s.stage("a") as w:
        ids = w.add("semantic_signs", [sign(i) for i in range(50)])
    with s.stage("b") as w:
        w.update("semantic_signs", [dict(sign(i, lon=14.0), feature_id=f) for i, f in enumerate(ids[:10])])
    s.close()
    con = sqlite3.connect(store_path)
    # the layer's table is the current map: 50 signs; the 10 states that version b ended are its history
    n_rows = con.execute("SELECT count(*) FROM semantic_signs").fetchone()[0]
    assert n_rows == 50
    assert con.execute("SELECT count(*) FROM semantic_signs_past WHERE v_removed = 2").fetchone()[0] == 10
    assert con.execute("SELECT count(*) FROM semantic_signs_history").fetchone()[0] == 60
    assert con.execute("SELECT count(*) FROM rtree_semantic_signs_geom").fetchone()[0] == n_rows
    # the index answers a bounding-box query like GDAL would ask it
    hits = con.execute(
        "SELECT count(*) FROM rtree_semantic_signs_geom WHERE minx >= 13.9 AND maxx <= 14.1"
    ).fetchone()[0]
    assert hits == 10


def test_geometry_encoding_round_trips():
    geoms = [Point(1.5, -2.25, 3.0), Point(-179.9, 89.9, -10.0), None]
    blobs = gpkg.encode(geoms, z=True)
    assert blobs[2] is None and blobs[0][:2] == b"GP"
    back = gpkg.decode(blobs)
    assert back[0].equals_exact(geoms[0], 0) and back[0].has_z and back[1].z == -10.0 and back[2] is None


def test_wkb_columns_from_gdal_read_back_exactly():
    """GDAL's Arrow reader gives WKB: POINT Zs are read from the buffer, anything else by shapely."""
    import pyarrow as pa

    pts = [Point(1.5, -2.25, 3.0), Point(-179.9, 89.9, -10.0), Point(13.4, 52.5, 40.0)]
    cases = [
        pa.chunked_array([pa.array(shapely.to_wkb(pts, flavor="iso")), pa.array(shapely.to_wkb(pts[:1],
                                                                                               flavor="iso"))]),
        pa.chunked_array([pa.array(shapely.to_wkb(pts, flavor="iso")).slice(1)]),   # an offset into the buffer
        pa.chunked_array([pa.array(shapely.to_wkb(pts, flavor="iso", byte_order=0))]),   # big-endian
        pa.chunked_array([pa.array([shapely.to_wkb(Point(1, 2)), None, shapely.to_wkb(Point(3, 4, 5), flavor="iso")])]),
    ]
    want = [pts + pts[:1], pts[1:], pts, [Point(1, 2), None, Point(3, 4, 5)]]
    for col, expected in zip(cases, want):
        got = gpkg.from_wkb_column(col)
        assert len(got) == len(expected)
        for g, e in zip(got, expected):
            assert (g is None and e is None) or (g.equals_exact(e, 0) and g.has_z == e.has_z)


def test_identifiers_are_checked(store_path):
    s = Store.open(store_path)
    with pytest.raises(NoSuchLayer, match="no layer"):
        s.read("semantic_signs; DROP TABLE versions")
    with pytest.raises(ValueError):
        gpkg.check_identifier("x'); --")
    with pytest.raises(NoSuchVersion):
        s.read("semantic_signs", at=7)
    s.close()


def _store_with_migrations(path, n):
    """A store as an older mapstore with only the first n migrations would have made it."""
    import mapstore.store.migrations as st

    all_m = migrations()
    orig = st.migrations
    st.migrations = lambda: all_m[:n]
    try:
        Store.create(path).close()
    finally:
        st.migrations = orig


def test_older_store_is_upgraded(tmp_path):
    p = tmp_path / "old.gpkg"
    _store_with_migrations(p, 1)
    con = sqlite3.connect(p)
    assert con.execute("SELECT count(*) FROM sqlite_master WHERE name='realtime_detections'").fetchone()[0] == 0
    con.close()
    with Store.open(p, write=True) as s:
        assert "realtime_detections" in s.layers()
        with s.stage("after-upgrade") as w:
            w.add("realtime_detections", [dict(drive="d", sign_class="regulatory--stop--g1", geometry=Point(1, 2, 3))])
    con = sqlite3.connect(p)
    names = [r[0] for r in con.execute("SELECT name FROM mapstore_migrations ORDER BY name")]
    assert names == [n for n, _ in migrations()]


def test_newer_store_is_refused(store_path, run_cli):
    con = sqlite3.connect(store_path)
    con.execute("INSERT INTO mapstore_migrations VALUES ('9999_from_the_future', '2030-01-01T00:00:00Z')")
    con.commit()
    con.close()
    with pytest.raises(StoreTooNew, match="newer mapstore"):
        Store.open(store_path)
    r = run_cli("info", store_path)
    assert r.exit_code == 5
    assert "written by a newer mapstore (schema 9999_from_the_future); upgrade mapstore to read it" in r.output


def test_cli_log_diff_export(store_path, run_cli, tmp_path):
    with Store.open(store_path, write=True) as s:
        with s.stage("one", {"td": 3.0}) as w:
            ids = w.add("semantic_signs", [sign(i) for i in range(3)])
        with s.stage("two") as w:
            w.remove("semantic_signs", ids[:1])
    r = run_cli("log", store_path)
    assert r.exit_code == 0
    lines = r.output.splitlines()
    assert [l.split()[0] for l in lines] == ["2", "1", "0"] and "one  td=3.0" in lines[1]
    r = run_cli("diff", store_path, "--since", "1")
    assert r.exit_code == 0
    assert r.output.splitlines() == [
        "changes from version 1 to 2",
        "semantic_signs: 0 added, 1 removed, 0 modified",
        "  - 1 sign_class=regulatory--stop--g1 (13.400000, 52.500000)",
    ]
    r = run_cli("diff", store_path, "--since", "0", "--format", "json", "--layer", "semantic_signs")
    doc = json.loads(r.output)
    assert doc["since"] == 0 and doc["until"] == 2
    assert [f["id"] for f in doc["layers"]["semantic_signs"]["added"]] == [2, 3]
    r = run_cli("diff", store_path, "--since", "1", "--format", "geojson")
    assert json.loads(r.output)["features"][0]["id"] == "semantic_signs:feature:1:D"
    out = tmp_path / "signs.geojson"
    r = run_cli("export", store_path, "--layer", "semantic_signs", "--at", "1", "-o", out)
    assert r.exit_code == 0
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection"
    assert doc["features"][0] == {
        "type": "Feature",
        "id": 1,
        "geometry": {"type": "Point", "coordinates": [13.4, 52.5, 40.0]},
        "properties": {"sign_class": "regulatory--stop--g1", "color": None, "date_detected": None,
                       "confidence": 0.5, "evidence_count": 0, "n_points": None, "n_images": None,
                       "source": None, "method": None, "n_observations": None, "last_seen": None,
                       "position_error_m": None},
    }
    assert len(doc["features"]) == 3
    r = run_cli("export", store_path, "--layer", "semantic_signs", "-o", out)
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output
    r = run_cli("info", store_path)
    assert "semantic_signs" in r.output and "version 2" in r.output


def test_diff_since_date(store_path, run_cli):
    with Store.open(store_path, write=True) as s:
        with s.stage("one") as w:
            w.add("semantic_signs", [sign(1)])
    r = run_cli("diff", store_path, "--since", "2000-01-01", "--format", "json")
    assert json.loads(r.output)["since"] == 0
    r = run_cli("diff", store_path, "--since", "2999-01-01T00:00:00Z", "--format", "json")
    assert json.loads(r.output)["since"] == 1 and json.loads(r.output)["layers"] == {}
    r = run_cli("diff", store_path, "--since", "yesterday")
    assert r.exit_code == 8 and "neither a version number nor an ISO date" in r.output


def _both_reads(s, layer, monkeypatch):
    """A layer's current state read through sqlite3 and through GDAL's Arrow reader (which one a read takes
    depends on the layer's size: here forced each way); also says whether GDAL was asked."""
    import pyogrio

    import mapstore.store.arrow_read as store_module

    asked = []
    real = pyogrio.read_arrow
    monkeypatch.setattr(pyogrio, "read_arrow", lambda *a, **k: asked.append(a) or real(*a, **k))
    monkeypatch.setattr(store_module, "ARROW_READ_ROWS", 10**12)
    by_sqlite = s.read(layer)
    assert not asked
    monkeypatch.setattr(store_module, "ARROW_READ_ROWS", 0)
    return by_sqlite, s.read(layer), bool(asked)


def test_large_reads_through_gdal_give_the_same_frame(store_path, monkeypatch):
    import numpy as np
    import pandas as pd
    import shapely

    s = Store.open(store_path, write=True)
    with s.stage("one") as w:
        ids = w.add("semantic_signs", [dict(sign(i), color="red" if i % 3 else None,
                                            n_points=i if i % 2 else None) for i in range(300)])
    with s.stage("two") as w:   # removed and changed features: only the current states come back, in order
        w.remove("semantic_signs", ids[:40])
        w.update("semantic_signs", [dict(sign(i, lon=14.0), feature_id=f) for i, f in enumerate(ids[50:90])])
    by_sqlite, by_gdal, asked = _both_reads(s, "semantic_signs", monkeypatch)
    assert asked and len(by_gdal) == 260
    pd.testing.assert_frame_equal(by_sqlite, by_gdal)
    assert np.array_equal(shapely.get_coordinates(by_sqlite.geometry.values, include_z=True),
                          shapely.get_coordinates(by_gdal.geometry.values, include_z=True))
    s.close()


def test_reads_inside_a_stage_never_go_through_gdal(store_path, monkeypatch):
    """GDAL has its own copy of SQLite: its connection cannot see a stage's uncommitted rows, and closing the
    file there would drop this process's locks on it, so no read goes through it while a Store of this
    process is writing the file."""
    s = Store.open(store_path, write=True)
    other = Store.open(store_path)
    with s.stage("one") as w:
        w.add("semantic_signs", [sign(i) for i in range(30)])
        mine, _, asked_mine = _both_reads(s, "semantic_signs", monkeypatch)
        _, theirs, asked_theirs = _both_reads(other, "semantic_signs", monkeypatch)
    assert len(mine) == 30 and len(theirs) == 0 and not asked_mine and not asked_theirs
    assert len(_both_reads(other, "semantic_signs", monkeypatch)[1]) == 30
    s.close()
    other.close()


def test_no_read_goes_through_gdal_while_qgis_has_the_file_in_wal_mode(store_path, monkeypatch):
    """A QGIS edit session switches the GeoPackage to WAL mode; GDAL's own copy of SQLite closing the file
    then would drop this process's WAL locks, so reads stay on the store's connection until it is back."""
    s = Store.open(store_path, write=True)
    with s.stage("one") as w:
        w.add("semantic_signs", [sign(i) for i in range(30)])
    assert not gpkg.in_wal_mode(store_path)
    qgis = sqlite3.connect(store_path)
    assert qgis.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
    assert gpkg.in_wal_mode(store_path)
    by_sqlite, during, asked = _both_reads(s, "semantic_signs", monkeypatch)
    assert len(during) == len(by_sqlite) == 30 and not asked
    s.close()   # SQLite leaves WAL mode only when no other connection has the file open
    assert qgis.execute("PRAGMA journal_mode=DELETE").fetchone()[0] == "delete"   # QGIS closes the layer
    qgis.close()
    assert not gpkg.in_wal_mode(store_path)
    with Store.open(store_path) as s:
        assert _both_reads(s, "semantic_signs", monkeypatch)[2]


def test_a_store_of_schema_0011_keeps_every_version_and_its_name_becomes_the_map(tmp_path, monkeypatch):
    """Schema 0012: the plain layer name holds the current map, ``_history`` every state; a store made
    before it reads back every version as it did, and a client's unsealed edit is kept."""
    import mapstore.store.migrations as st
    from mapstore.store import integrity

    p = tmp_path / "old.gpkg"
    known = migrations()
    at = [n for n, _ in known].index("0012_history_tables")
    monkeypatch.setattr(st, "migrations", lambda: known[:at])   # 0012 and the later ones applied on opening
    with Store.create(p) as s:
        with s.stage("a") as w:
            ids = w.add("semantic_signs", [sign(i) for i in range(8)])
        with s.stage("b") as w:
            w.update("semantic_signs", [dict(sign(i, lon=13.5), feature_id=f) for i, f in enumerate(ids[:3])])
            w.remove("semantic_signs", ids[6:])
        with s.stage("c") as w:
            w.remove("semantic_signs", ids[:1])
        before = {v: s.read("semantic_signs", at=v) for v in range(4)}
        diff = s.diff(1)["semantic_signs"]
    con = sqlite3.connect(p)
    gpkg.register_functions(con)   # the R-tree's triggers call them, as GDAL's and QGIS's connections have
    assert con.execute("SELECT count(*) FROM semantic_signs").fetchone()[0] == 11   # every state, before 0012
    with con:   # an editor's change, not yet a version when the new mapstore opens the store
        con.execute("UPDATE semantic_signs SET confidence = 0.25 WHERE feature_id = 4 AND v_removed IS NULL")
    con.close()
    monkeypatch.undo()

    with Store.open(p, write=True) as s:
        assert s.head() == 4 and s.version(4)["command"] == "edit"
        for v, df in before.items():
            assert s.read("semantic_signs", at=v).equals(df), v
        again = s.diff(1, 3)["semantic_signs"]
        assert (len(again.added), len(again.removed), len(again.modified)) == \
            (len(diff.added), len(diff.removed), len(diff.modified)) == (0, 3, 2)
        assert s.read("semantic_signs").set_index("feature_id").loc[4, "confidence"] == 0.25
        with s.stage("d") as w:   # a new feature's id is past every feature's, the ended ones' too
            (new,) = w.add("semantic_signs", [sign(20)])
        assert new == 9
    con = sqlite3.connect(p)
    current = con.execute("SELECT count(*) FROM semantic_signs").fetchone()[0]
    assert current == 6 and con.execute("SELECT count(*) FROM semantic_signs WHERE v_removed IS NOT NULL"
                                        ).fetchone()[0] == 0
    assert con.execute("SELECT count(*) FROM semantic_signs_past").fetchone()[0] == 7
    assert con.execute("SELECT count(*) FROM semantic_signs_history").fetchone()[0] == 13
    assert con.execute("SELECT count(*) FROM semantic_signs_current").fetchone()[0] == current
    assert con.execute("SELECT count(*) FROM rtree_semantic_signs_geom").fetchone()[0] == current
    listed = {r[0] for r in con.execute("SELECT table_name FROM gpkg_contents")}
    assert {"semantic_signs", "semantic_signs_current", "semantic_signs_history"} <= listed
    assert "semantic_signs_past" not in listed
    # 0013 after the split: a new column reaches the table, its past and its history view alike
    for t in ("drives", "drives_past", "drives_history", "drives_current"):
        assert {"focal_px", "focal_source"} <= {r[0] for r in con.execute("SELECT name FROM pragma_table_info(?)",
                                                                             (t,))}, t
    styled = {r[0] for r in con.execute("SELECT f_table_name FROM layer_styles")}
    assert {"semantic_signs", "semantic_signs_current", "semantic_signs_history"} <= styled
    con.close()
    found = integrity.check(p, full=True)
    assert found["checked"] == ["integrity_check", "rtree", "versions"]
    assert not (found["sqlite"] or found["rtree"] or found["versions"]), found


def test_an_ended_state_left_in_the_table_of_current_features_is_found(store_path):
    from mapstore.store import integrity

    with Store.open(store_path, write=True) as s:
        with s.stage("a") as w:
            w.add("semantic_signs", [sign(i) for i in range(3)])
        with s.stage("b") as w:
            w.add("semantic_signs", [sign(5)])
    con = sqlite3.connect(store_path)
    gpkg.register_functions(con)
    with con:   # as a tool that knew nothing of the triggers would leave it
        con.execute("DROP TRIGGER mapstore_history_semantic_signs_update")
        con.execute("INSERT INTO mapstore_writing (command) VALUES ('test')")
        con.execute("UPDATE semantic_signs SET v_removed = 2 WHERE feature_id = 1")
        con.execute("DELETE FROM mapstore_writing")
    con.close()
    found = integrity.check(store_path)
    assert found["versions"] == ["semantic_signs: 1 ended state(s) in the table of current features "
                                 "(they belong in semantic_signs_past)"]
