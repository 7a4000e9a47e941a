"""What people look at: the before/after PNG, the HTML map in a real browser, and GeoJSON for map vendors."""

import json
import shutil
import sqlite3
import subprocess

import cv2
from conftest import copy_store, need

from mapstore.outputs.export import export
from mapstore.outputs.plots import plot_before_after
from mapstore.outputs.webmap import web_map
from mapstore.stages import detect_changes as detect_changes_mod
from mapstore.stages import promote as promote_mod
from mapstore.store import gpkg
from mapstore.store.store import Store
from mapstore.taxonomy import short_name


def _promoted(observed, tmp_path):
    path = copy_store(observed[0], tmp_path / "p")
    with Store.open(path, write=True) as s:
        before = s.head()
        detect_changes_mod.run(s, "day2")
        promote_mod.run(s, min_vehicles=1, min_days=1)
    return path, before


def test_html_map_opens_in_headless_chromium(observed, tmp_path):
    chromium = shutil.which("chromium")
    need(chromium, "Chromium (Debian's chromium)")
    path, before = _promoted(observed, tmp_path)
    html = tmp_path / "map.html"
    with Store.open(path) as s:
        web_map(s, html)
        n_signs, n_changes = s.count("semantic_signs"), s.count("changes")
        n_areas = s.count("cautionary_areas")
    text = html.read_text()
    assert "cdn.jsdelivr" not in text.split("</style>")[-1]  # no script or style from a network
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=1",
                        "--virtual-time-budget=5000", "--dump-dom", html.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Uncaught" not in r.stderr, [l for l in r.stderr.splitlines() if "CONSOLE" in l]
    dom = r.stdout
    assert "leaflet-control-layers" in dom
    # one SVG path a sign, change and area, plus the route (observations start hidden)
    assert dom.count("<path") >= n_signs + n_changes + n_areas + 1
    # OSM's tiles are asked for (no network here: they stay empty) under OSM's attribution; a legend;
    # a popup bound to every sign and change, signs with their best detection's thumbnail
    assert 'class="leaflet-tile' in dom and "OpenStreetMap</a> contributors" in dom
    assert "mapstore-legend" in dom and all(t in dom for t in ("added", "removed", "replaced", "moved"))
    assert "background tiles: online only" in dom and "OpenStreetMap (online only)" in dom
    assert text.count(", {maxWidth: 320});") == n_signs + n_changes
    assert text.count("data:image/jpeg;base64,") >= 0.7 * n_signs   # a sign no stored box holds has none
    # a screenshot: the layers are drawn (sign and change colours on the blank canvas)
    shot = tmp_path / "map.png"
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1000,800",
                        "--virtual-time-budget=5000", f"--screenshot={shot}", html.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    img = cv2.imread(str(shot))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    coloured = int(((hsv[..., 1] > 120) & (hsv[..., 2] > 80)).sum())
    assert coloured > 2000, coloured   # saturated pixels: markers, not an empty map
    offline = tmp_path / "blank.html"
    with Store.open(path) as s:
        web_map(s, offline, tiles=None)
    assert "tile.openstreetmap.org" not in offline.read_text() and "mapstore-legend" in offline.read_text()


def test_before_after_picture_and_vendor_geojson(observed, tmp_path):
    path, before = _promoted(observed, tmp_path)
    png = tmp_path / "changes.png"
    with Store.open(path) as s:
        plot_before_after(s, png, before)
        n = export(s, "changes", tmp_path / "changes.geojson")
        m = export(s, "semantic_signs", tmp_path / "signs.geojson")
        assert m == s.count("semantic_signs")
    assert png.stat().st_size > 50_000
    doc = json.loads((tmp_path / "changes.geojson").read_text())
    assert len(doc["features"]) == n > 0
    props = doc["features"][0]["properties"]
    assert {"change_type", "status", "sign_class", "old_class", "from_lon", "from_lat"} <= set(props)
    # a sign of a class the detector does not know (other-sign: no category--name--gN parts) is drawn too
    con = sqlite3.connect(path, isolation_level=None)
    gpkg.register_functions(con)
    con.execute("UPDATE semantic_signs_current SET sign_class = 'other-sign' WHERE feature_id = "
                "(SELECT min(feature_id) FROM semantic_signs_current)")
    con.close()
    with Store.open(path) as s:
        assert "other-sign" in set(s.read("semantic_signs")["sign_class"])
        plot_before_after(s, png, before)
    assert short_name("other-sign") == "other-sign" and short_name("regulatory--stop--g1") == "stop"


def test_export_html_writes_the_web_map_of_any_store(observed, tmp_path, run_cli):
    path, _ = _promoted(observed, tmp_path)
    out = tmp_path / "web" / "map.html"
    r = run_cli("export", path, "--format", "html", "-o", out)
    assert r.exit_code == 0, r.output
    with Store.open(path) as s:
        assert f"wrote {s.count('semantic_signs')} features of semantic_signs" in r.output
    text = out.read_text()
    assert "mapstore-legend" in text and "leaflet" in text.lower()
    assert [p.name for p in out.parent.iterdir()] == ["map.html"]   # nothing staged is left beside it
    r = run_cli("export", path, "--format", "html", "-o", out)
    assert r.exit_code == 2 and "--overwrite" in r.output
    r = run_cli("export", path, "--format", "html", "--at", "1", "-o", tmp_path / "old.html")
    assert r.exit_code == 8 and "leave out --at" in r.output
    empty = tmp_path / "empty.gpkg"
    assert run_cli("init", empty).exit_code == 0
    r = run_cli("export", empty, "--format", "html", "-o", tmp_path / "e.html")
    assert r.exit_code == 8 and "no geometric layer" in r.output and not (tmp_path / "e.html").exists()
