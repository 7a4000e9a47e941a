"""Edits from any client become versions: QGIS, ogrinfo -sql, SQL through the _current views, mapstore edit;
stages do not overwrite them silently."""

import json
import os
import shutil
import sqlite3
import subprocess

import pytest
from conftest import HERE, SYSTEM_PYTHON, VALIDATE_GPKG, copy_store, need, run_subprocess, sign

from mapstore.store import gpkg
from mapstore.store.store import Store


@pytest.fixture
def signs_store(store_path):
    with Store.open(store_path, write=True) as s:
        with s.stage("fill") as w:
            ids = w.add("semantic_signs", [sign(i) for i in range(8)])
            w.add("temporary_signs", [dict(sign_class="regulatory--stop--g1", status="confirmed",
                                           semantic_feature_id=f, geometry=sign(i)["geometry"])
                                      for i, f in enumerate(ids)])
        with s.stage("rewrite") as w:          # feature 8 gets a row of history
            w.update("semantic_signs", [dict(feature_id=8, **sign(9))])
    return store_path


def _rows(path, sql, args=()):
    con = sqlite3.connect(path)
    try:
        return con.execute(sql, args).fetchall()
    finally:
        con.close()


def _checks(path):
    """The store is whole: SQLite's integrity check, no foreign key broken, GDAL's validator clean."""
    assert _rows(path, "PRAGMA integrity_check") == [("ok",)]
    assert _rows(path, "PRAGMA foreign_key_check") == []
    if VALIDATE_GPKG.exists():
        r = subprocess.run([SYSTEM_PYTHON, str(VALIDATE_GPKG), str(path)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def _ogrinfo_sql(path, sql):
    need(shutil.which("ogrinfo"), "GDAL's ogrinfo (gdal-bin)")
    return subprocess.run(["ogrinfo", "-q", str(path), "-sql", sql], capture_output=True, text=True)


def test_ogrinfo_update_becomes_a_version_that_diff_shows(signs_store, run_cli):
    # the issue's own command, on the layer's table: it meets every state of feature 8, changes the current one
    r = _ogrinfo_sql(signs_store,
                     "UPDATE semantic_signs SET sign_class = 'warning--curve-left--g1' WHERE feature_id = 8")
    assert r.returncode == 0 and "ERROR" not in r.stderr, r.stderr
    out = run_cli("log", signs_store).output.splitlines()
    assert out[0].split()[:3] == ["3", out[0].split()[1], "edit"] and "semantic_signs: 1 modified" in out[0]
    d = json.loads(run_cli("diff", signs_store, "--since", 2, "--format", "json").output)
    mod = d["layers"]["semantic_signs"]["modified"]
    assert [m["feature_id"] for m in mod] == [8]
    with Store.open(signs_store) as s:
        v = s.version(3)
        assert v["command"] == "edit" and v["report"]["layers"] == {"semantic_signs": {"modified": [8]}}
        assert s.read("semantic_signs", at=2).set_index("feature_id").loc[8, "sign_class"] == "regulatory--stop--g1"
        cur = s.read("semantic_signs").set_index("feature_id")
        assert cur.loc[8, "sign_class"] == "warning--curve-left--g1"
        # the belief detect-changes compares drives with follows the editor
        t = s.read("temporary_signs", where="semantic_feature_id = 8")
        assert t["sign_class"].tolist() == ["warning--curve-left--g1"]
        states = s.read("semantic_signs", at=1).set_index("feature_id")
        assert states.loc[8, "confidence"] == pytest.approx(0.507)     # the oldest state is untouched
    _checks(signs_store)


def test_edits_that_break_the_versioning_are_refused_by_the_database(signs_store):
    before = _rows(signs_store, "SELECT * FROM semantic_signs ORDER BY fid")
    for sql in ("UPDATE semantic_signs SET feature_id = 99 WHERE feature_id = 1",
                "UPDATE semantic_signs SET v_added = 0 WHERE feature_id = 2",
                "UPDATE semantic_signs_current SET v_removed = 1 WHERE feature_id = 3",
                "INSERT INTO semantic_signs (sign_class, v_removed) VALUES ('regulatory--stop--g1', 1)"):
        r = _ogrinfo_sql(signs_store, sql)
        assert "kept by mapstore" in r.stderr or "cannot start as history" in r.stderr, (sql, r.stderr)
    assert _rows(signs_store, "SELECT * FROM semantic_signs ORDER BY fid") == before
    with Store.open(signs_store) as s:
        assert s.head() == 2 and s.pending_edits() == 0


def test_sql_through_the_current_view_from_a_sqlite_client(signs_store):
    """A SQLite client with the GeoPackage functions (as SpatiaLite or GDAL give) edits the _current view."""
    con = sqlite3.connect(signs_store, isolation_level=None)
    gpkg.register_functions(con)
    con.execute("BEGIN")
    con.execute("UPDATE semantic_signs_current SET confidence = 0.99 WHERE feature_id = 2")
    con.execute("DELETE FROM semantic_signs_current WHERE feature_id = 3")
    blob = gpkg.encode([sign(30)["geometry"]], z=True)[0]
    con.execute("INSERT INTO semantic_signs_current (sign_class, geom, source) VALUES ('warning--children--g2', ?, "
                "'sqlite')", (blob,))
    con.execute("UPDATE semantic_signs_current SET color = color WHERE feature_id = 4")   # no real change
    con.execute("COMMIT")
    con.close()
    with Store.open(signs_store) as s:
        assert s.head() == 3
        assert s.version(3)["report"]["layers"] == {"semantic_signs": {"added": [9], "modified": [2], "removed": [3]}}
        d = s.diff(2)["semantic_signs"]
        assert [r["feature_id"] for r in d.added] == [9] and d.added[0]["source"] == "sqlite"
        assert [r["feature_id"] for r in d.removed] == [3]
        assert [(o["confidence"], n["confidence"]) for o, n in d.modified] == [(pytest.approx(0.501), 0.99)]
        assert set(s.read("temporary_signs")["semantic_feature_id"]) == {1, 2, 4, 5, 6, 7, 8, 9}
    _checks(signs_store)


def test_qgis_edit_session_becomes_one_version(signs_store, tmp_path, run_cli):
    qgis_ok = os.path.exists(SYSTEM_PYTHON) and subprocess.run(
        [SYSTEM_PYTHON, "-c", "import qgis.core"], capture_output=True).returncode == 0
    need(qgis_ok, "QGIS for Python (python3-qgis, qgis-providers)")
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", XDG_RUNTIME_DIR=str(tmp_path))
    r = subprocess.run([SYSTEM_PYTHON, str(HERE / "helpers" / "qgis_edit.py"), str(signs_store), "semantic_signs",
                        "1", "2", "3", "warning--curve-left--g1"], capture_output=True, text=True, env=env, timeout=300)
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["valid"] and got["saved"], got
    out = run_cli("log", signs_store).output.splitlines()[0]
    assert " edit " in out and "semantic_signs: 1 added, 2 modified, 1 removed" in out
    with Store.open(signs_store) as s:
        d = s.diff(2)["semantic_signs"]
        assert [r["sign_class"] for r in d.added] == ["warning--children--g2"] and d.added[0]["feature_id"] == 9
        assert [r["feature_id"] for r in d.removed] == [3]
        mods = {o["feature_id"]: (o, n) for o, n in d.modified}
        assert set(mods) == {1, 2}
        assert mods[2][1]["sign_class"] == "warning--curve-left--g1"
        moved = mods[1][1]["geometry"]
        assert (moved.x, moved.y) == pytest.approx(tuple(got["moved_to"]))
        assert moved.z == pytest.approx(mods[1][0]["geometry"].z)
        assert s.read("semantic_signs", at=2).set_index("feature_id").loc[1].geometry.equals(mods[1][0]["geometry"])
    _checks(signs_store)


def test_mapstore_edit_set_move_delete(signs_store):
    r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", "--feature", 4,
                           "--set", "sign_class=warning--slippery-road-surface--g1", "--set", "confidence=0.9")
    assert r.returncode == 0 and "version 3: edit semantic_signs: modified [4]" in r.stdout, r.stderr
    r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", "--feature", 5, "--move", 13.41, 52.51)
    assert r.returncode == 0, r.stderr
    r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", "--feature", 6, "--delete")
    assert r.returncode == 0, r.stderr
    with Store.open(signs_store) as s:
        cur = s.read("semantic_signs").set_index("feature_id")
        assert cur.loc[4, "sign_class"] == "warning--slippery-road-surface--g1" and cur.loc[4, "confidence"] == 0.9
        g = cur.loc[5].geometry
        assert (g.x, g.y, g.z) == pytest.approx((13.41, 52.51, sign(4)["geometry"].z))
        assert 6 not in cur.index
        assert [v["command"] for v in s.versions()[3:]] == ["edit"] * 3
        assert s.edited_features("semantic_signs") == {4: 3, 5: 4}
    # a retype takes the new class's colour; a class the taxonomy lacks is refused with the nearest names
    r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", "--feature", 4, "--set",
                       "sign_class=regulatory--roundabout--g1")
    assert r.returncode == 0, r.stderr
    with Store.open(signs_store) as s:
        assert s.read("semantic_signs").set_index("feature_id").loc[4, "color"] == "blue"
        head = s.head()
    r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", "--feature", 4, "--set",
                       "sign_class=stop-sign")
    assert r.returncode == 8 and "'stop-sign' is not a sign class" in r.stderr
    assert "did you mean regulatory--stop--g1" in r.stderr, r.stderr
    with Store.open(signs_store) as s:
        assert s.head() == head
    for args, msg in [(("--feature", 6, "--delete"), "no current feature 6"),
                      (("--feature", 7, "--set", "v_added=1"), "kept by mapstore"),
                      (("--feature", 7, "--set", "confidence=high"), "holds numbers"),
                      (("--feature", 7, "--set", "colour=red"), "has no column(s) colour"),
                      (("--feature", 7), "nothing to edit")]:
        r = run_subprocess("edit", signs_store, "--layer", "semantic_signs", *args)
        assert r.returncode == 8 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    with Store.open(signs_store) as s:
        assert s.head() == 6   # the three edits, the retype; the refusals wrote nothing


def test_stages_do_not_overwrite_hand_edits(observed, tmp_path, run_cli):
    path = copy_store(observed[0], tmp_path / "e")
    first = int(Store.open(path).read("semantic_signs")["feature_id"].iloc[0])
    assert run_cli("edit", path, "--layer", "semantic_signs", "--feature", first, "--set", "color=red").exit_code == 0
    r = run_cli("build-map", path)
    assert r.exit_code == 8 and "edited by hand" in r.output and "--force" in r.output, r.output
    assert run_cli("detect-changes", path, "--drive", "day2").exit_code == 0
    with Store.open(path) as s:
        temp = s.read("temporary_signs", where="status = 'pending_removed'")
    if not len(temp):
        pytest.skip("this drive reports no removal of a map sign")
    target = int(temp["semantic_feature_id"].iloc[0])
    r = run_cli("edit", path, "--layer", "semantic_signs", "--feature", target, "--set", "confidence=1.0")
    assert r.exit_code == 0, r.output
    r = run_cli("promote", path, "--min-vehicles", 1, "--min-days", 1)
    assert r.exit_code == 0 and f"would remove sign {target}" in r.output, r.output
    with Store.open(path) as s:
        assert target in set(s.read("semantic_signs")["feature_id"])
        assert s.version(s.head())["report"]["kept_edited"] == [target]
    r = run_cli("build-map", path, "--force")
    assert r.exit_code == 0 and "sign(s) edited by hand" in r.output and str(target) in r.output, r.output
