"""The bulk-loaded R-tree is the tree SQLite would hold: same boxes, same answers, valid for SQLite's own
checker, for later inserts and deletes, and for GDAL."""

import shutil
import sqlite3
import subprocess

import geopandas as gpd
import numpy as np
import pytest
import shapely
from conftest import SYSTEM_PYTHON, VALIDATE_GPKG, need

from mapstore.store import gpkg, rtree_bulk
from mapstore.store.store import Store


def _trees(path, n, seed=0):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-180, 180, n)
    y0 = rng.uniform(-85, 85, n)
    w = np.where(rng.random(n) < 0.5, 0.0, rng.exponential(0.01, n))   # points and small boxes
    conn = sqlite3.connect(path)
    for t in ("bulk", "rows"):
        conn.execute(gpkg.ddl("CREATE VIRTUAL TABLE {t} USING rtree(id, minx, maxx, miny, maxy)", t=t))
    ids = rng.permutation(np.arange(1, 4 * n, 4))[:n]
    rtree_bulk.bulk_load(conn, "bulk", ids, x0, x0 + w, y0, y0 + w)
    conn.executemany("INSERT INTO rows VALUES (?, ?, ?, ?, ?)",
                     zip(ids.tolist(), x0.tolist(), (x0 + w).tolist(), y0.tolist(), (y0 + w).tolist()))
    conn.commit()
    return conn, rng


@pytest.mark.parametrize("n", [1, 40, 51, 52, 3000, 20000])
def test_a_packed_tree_holds_the_same_boxes_and_finds_the_same_rows(tmp_path, n):
    conn, rng = _trees(tmp_path / "r.db", n)
    assert conn.execute("SELECT rtreecheck('bulk')").fetchone()[0] == "ok"
    every = "SELECT id, minx, maxx, miny, maxy FROM {t} ORDER BY id"
    assert conn.execute(gpkg.ddl(every, t="bulk")).fetchall() == conn.execute(gpkg.ddl(every, t="rows")).fetchall()
    query = "SELECT id FROM {t} WHERE minx <= ? AND maxx >= ? AND miny <= ? AND maxy >= ? ORDER BY id"
    for _ in range(30):
        x, y, s = rng.uniform(-180, 180), rng.uniform(-85, 85), rng.exponential(20)
        box = (x + s, x - s, y + s, y - s)
        assert conn.execute(gpkg.ddl(query, t="bulk"), box).fetchall() == conn.execute(gpkg.ddl(query, t="rows"),
                                                                                       box).fetchall()
    depth = int.from_bytes(conn.execute("SELECT data FROM bulk_node WHERE nodeno = 1").fetchone()[0][:2], "big")
    assert depth == int(np.ceil(np.log(max(n, 2)) / np.log(51))) - 1 or n <= 51 and depth == 0


def test_a_packed_tree_takes_later_inserts_and_deletes(tmp_path):
    conn, _ = _trees(tmp_path / "r.db", 5000, seed=1)
    ids = [r[0] for r in conn.execute("SELECT id FROM bulk")]
    conn.executemany("INSERT INTO bulk VALUES (?, 1, 2, 3, 4)", [(10 ** 6 + k,) for k in range(700)])
    conn.executemany("DELETE FROM bulk WHERE id = ?", [(i,) for i in ids[::2]])
    conn.commit()
    assert conn.execute("SELECT rtreecheck('bulk')").fetchone()[0] == "ok"
    assert conn.execute("SELECT count(*) FROM bulk").fetchone()[0] == 5000 - len(ids[::2]) + 700


def test_only_an_empty_tree_is_bulk_loaded(tmp_path):
    conn, _ = _trees(tmp_path / "r.db", 10)
    with pytest.raises(ValueError, match="not empty"):
        rtree_bulk.bulk_load(conn, "bulk", [99], [0.0], [1.0], [0.0], [1.0])


def test_a_large_first_write_gives_the_gdal_validator_a_clean_index(tmp_path):
    """A layer's first large write packs its R-tree; a second large write inserts row by row. GDAL's
    validator passes and GDAL's spatial filter finds what shapely finds."""
    rng = np.random.default_rng(3)
    s = Store.create(tmp_path / "m.gpkg")
    for _ in range(2):
        n = 3000
        pts = shapely.points(13.0 + rng.random(n) * 0.1, 52.0 + rng.random(n) * 0.1, np.full(n, 40.0))
        with s.stage("fill", {}) as w:
            w.add("semantic_signs", gpd.GeoDataFrame({"sign_class": ["regulatory--stop--g1"] * n}, geometry=pts,
                                                     crs="EPSG:4326"))
        assert s._conn.execute("SELECT rtreecheck('rtree_semantic_signs_geom')").fetchone()[0] == "ok"
    names = {r[0] for r in s._conn.execute("SELECT name FROM sqlite_master WHERE type = 'trigger' "
                                           "AND tbl_name = 'semantic_signs'")}
    assert {"rtree_semantic_signs_geom_insert", "mapstore_edit_semantic_signs_insert",
            "mapstore_edit_semantic_signs_guard_insert"} <= names     # the triggers are back
    every = s.read("semantic_signs")
    s.close()
    box = (13.02, 52.03, 13.05, 52.06)
    want = int(every.geometry.intersects(shapely.box(*box)).sum())
    assert want > 100
    need(shutil.which("ogrinfo"), "GDAL's ogrinfo (gdal-bin)")
    out = subprocess.run(["ogrinfo", "-ro", "-spat", *map(str, box), str(tmp_path / "m.gpkg"), "semantic_signs"],
                         capture_output=True, text=True, check=True).stdout
    assert out.count("\nOGRFeature(") == want
    need(VALIDATE_GPKG.exists(), "GDAL's validate_gpkg.py (python3-gdal)")
    r = subprocess.run([SYSTEM_PYTHON, str(VALIDATE_GPKG), str(tmp_path / "m.gpkg")], capture_output=True, text=True)
    assert r.returncode == 0 and "Error" not in r.stdout + r.stderr, r.stdout + r.stderr
