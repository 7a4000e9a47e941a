"""Real clients open the store: GDAL (ogrinfo and its GeoPackage validator), fiona, geopandas, QGIS."""

import json
import os
import shutil
import subprocess

import fiona
import geopandas as gpd
import pytest
from conftest import HERE, SYSTEM_PYTHON, VALIDATE_GPKG, need, sign
from shapely.geometry import Point

from mapstore.store.store import Store


@pytest.fixture
def filled_store(store_path):
    with Store.open(store_path, write=True) as s:
        with s.stage("fill") as w:
            ids = w.add("semantic_signs", [sign(i) for i in range(20)])
            w.add("geometric_points", [dict(color_r=i, color_g=2, color_b=3, error=0.5, track_length=3,
                                            geometry=Point(13.4 + i * 1e-5, 52.5, 35.0)) for i in range(30)])
            w.add("cautionary_areas", [dict(change_type="added", status="pending", radius_m=2.0,
                                            geometry=Point(13.401, 52.501).buffer(2e-5))])
            w.add("drives", [dict(drive="d1", vehicle="v1", n_frames=10)])
        with s.stage("edit") as w:
            w.remove("semantic_signs", ids[:5])
    return store_path


def test_ogrinfo_lists_every_layer_with_type_and_srs(filled_store):
    need(shutil.which("ogrinfo"), "GDAL's ogrinfo (gdal-bin)")
    out = subprocess.run(["ogrinfo", "-ro", "-q", str(filled_store)], capture_output=True, text=True, check=True).stdout
    listed = dict(line.split(": ", 1)[1].rsplit(" (", 1) for line in out.splitlines() if ": " in line)
    with Store.open(filled_store) as s:
        for lay in s.layers().values():
            for name in (lay.name, lay.current_view, lay.history_view):
                if lay.geometry:
                    expect = "3D Point)" if lay.has_z else "Polygon)"
                    assert listed[name] == expect, name
                else:
                    assert listed[name] == "None)", name
    # the layer's own name is the map now (15 signs), as its _current view; _history holds all 20 states
    for name, count in (("semantic_signs", 15), ("semantic_signs_current", 15), ("semantic_signs_history", 20)):
        info = subprocess.run(["ogrinfo", "-ro", "-so", str(filled_store), name],
                              capture_output=True, text=True, check=True).stdout
        assert f"Feature Count: {count}" in info and 'ID["EPSG",4326]' in info, name


def test_gdal_validator_reports_no_error(filled_store):
    need(VALIDATE_GPKG.exists(), "GDAL's validate_gpkg.py (python3-gdal)")
    r = subprocess.run([SYSTEM_PYTHON, str(VALIDATE_GPKG), str(filled_store)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Error" not in r.stdout + r.stderr


def test_fiona_and_geopandas_read_the_same_features(filled_store):
    with Store.open(filled_store) as s:
        ours = s.read("semantic_signs")
        points = s.read("geometric_points")
    layers = fiona.listlayers(filled_store)
    assert "semantic_signs_current" in layers and "versions" in layers
    with fiona.open(filled_store, layer="semantic_signs_current") as src:
        feats = list(src)
        assert src.crs.to_epsg() == 4326
    assert sorted(f["properties"]["feature_id"] for f in feats) == sorted(ours["feature_id"])
    theirs = gpd.read_file(filled_store, layer="semantic_signs_current").sort_values("feature_id")
    assert list(theirs["sign_class"]) == list(ours["sign_class"])
    assert all(a.equals_exact(b, 1e-12) for a, b in zip(theirs.geometry, ours.geometry))
    assert theirs.crs.to_epsg() == 4326
    assert len(gpd.read_file(filled_store, layer="semantic_signs")) == 15
    all_rows = gpd.read_file(filled_store, layer="semantic_signs_history")
    assert len(all_rows) == 20 and all_rows["v_removed"].notna().sum() == 5
    pts = gpd.read_file(filled_store, layer="geometric_points_current")
    assert len(pts) == len(points) == 30 and pts.geometry.has_z.all()


def test_qgis_opens_lists_and_renders(filled_store, tmp_path):
    qgis_ok = os.path.exists(SYSTEM_PYTHON) and subprocess.run(
        [SYSTEM_PYTHON, "-c", "import qgis.core"], capture_output=True).returncode == 0
    need(qgis_ok, "QGIS for Python (python3-qgis, qgis-providers)")
    png = tmp_path / "render.png"
    r = subprocess.run([SYSTEM_PYTHON, str(HERE / "helpers" / "qgis_render.py"), str(filled_store), str(png)],
                       capture_output=True, text=True, env=dict(os.environ, QT_QPA_PLATFORM="offscreen"), timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    with Store.open(filled_store) as s:
        for lay in s.layers().values():
            for name in (lay.name, lay.current_view, lay.history_view):
                assert seen[name]["valid"], name
    assert seen["semantic_signs_current"]["features"] == seen["semantic_signs_current"]["drawn"] == 15
    assert seen["semantic_signs"]["features"] == seen["semantic_signs"]["drawn"] == 15
    assert seen["semantic_signs"]["features"] == 15 and seen["semantic_signs_history"]["features"] == 20
    assert seen["semantic_signs"]["renderer"] == "categorizedSymbol"
    assert seen["semantic_signs_current"]["crs"] == "EPSG:4326"
    assert seen["cautionary_areas_current"]["geometry"].startswith("Polygon")
    # the default styles in layer_styles: QGIS draws signs by colour and changes by type and status at once
    assert seen["semantic_signs_current"]["renderer"] == "categorizedSymbol"
    assert seen["semantic_signs_current"]["categories"] == 4
    assert seen["changes_current"]["renderer"] == "categorizedSymbol"
    assert seen["changes_current"]["categories"] == 12
    assert seen["cautionary_areas_current"]["renderer"] == "singleSymbol"
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape == (600, 800, 3)
    assert (img.sum(axis=2) < 700).sum() > 50, "QGIS rendered nothing"
