"""Exports to GDAL's vector formats, read back by GDAL's own ogrinfo (the system's, not the one in pyogrio)."""

import json
import re
import shutil
import subprocess

import pytest
from conftest import need, sign
from shapely.geometry import Point

from mapstore.errors import BadInput, StoreExists
from mapstore.outputs import mapillary
from mapstore.outputs.export import DRIVERS, export, format_name
from mapstore.store.store import Store
from mapstore.taxonomy import SIGN_CLASSES


@pytest.fixture
def signs_store(tmp_path):
    """Three signs at version 1; at version 2 one moved, one removed, one added; an area and a model blob."""
    s = Store.create(tmp_path / "m.gpkg")
    with s.stage("build-map", {}) as w:
        ids = w.add("semantic_signs", [dict(sign(i), color="red", date_detected="2026-05-01", method="points")
                                       for i in range(3)])
        w.add("cautionary_areas", [dict(geometry=Point(13.4, 52.5).buffer(1e-4), change_type="added",
                                        status="pending", sign_class="regulatory--stop--g1", radius_m=5.0)])
        w.add("store_models", [dict(name="localizer", weights=b"\x00" * 1234, card="{}")])
    with s.stage("promote", {}) as w:
        w.update("semantic_signs", [dict(sign(0), feature_id=ids[0], geometry=Point(13.41, 52.51, 41.0),
                                         color="red", date_detected="2026-05-01", method="points")])
        w.remove("semantic_signs", [ids[1]])
        w.add("semantic_signs", [dict(sign(7, "regulatory--yield--g1"), color="red", date_detected="2026-05-02",
                                      method="triangulated")])
    yield s
    s.close()


def _layers(path):
    """Layer names and feature counts as GDAL's ogrinfo lists them."""
    need(shutil.which("ogrinfo"), "GDAL's ogrinfo (gdal-bin)")
    r = subprocess.run(["ogrinfo", "-ro", "-so", "-al", str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    names = re.findall(r"^Layer name: (.+)$", r.stdout, re.M)
    counts = [int(n) for n in re.findall(r"^Feature Count: (\d+)$", r.stdout, re.M)]
    return dict(zip(names, counts))


def _features(path, layer=None):
    """The features of a layer as GDAL reads them (ogr2ogr to GeoJSON)."""
    need(shutil.which("ogr2ogr"), "GDAL's ogr2ogr (gdal-bin)")
    r = subprocess.run(["ogr2ogr", "-f", "GeoJSON", "/vsistdout/", str(path)] + ([layer] if layer else []),
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["features"]


@pytest.mark.parametrize("fmt", ["gpkg", "fgb", "shp", "csv", "kml", "geojson"])
def test_every_format_round_trips_through_gdal(signs_store, tmp_path, fmt):
    out = tmp_path / f"signs.{fmt}"
    n = export(signs_store, "semantic_signs", out, fmt=fmt)
    assert n == 3
    assert list(_layers(out).values()) == [3], _layers(out)
    feats = _features(out)
    assert len(feats) == 3, (fmt, feats)
    classes = sorted(f["properties"].get("sign_class") or f["properties"].get("Name") for f in feats)
    if fmt != "kml":   # KML keeps its own Name/Description fields
        assert classes == sorted(["regulatory--stop--g1", "regulatory--stop--g1", "regulatory--yield--g1"])
    if fmt == "geojson":   # mapstore's own writer: the stable feature_id is the feature's id (RFC 7946)
        ids = sorted(f["id"] for f in json.loads(out.read_text())["features"])
    else:
        ids = sorted(int(f["properties"]["feature_id"]) for f in feats if "feature_id" in f["properties"])
    assert fmt == "kml" or ids == [1, 3, 4], ids
    xs = sorted(round(f["geometry"]["coordinates"][0], 5) for f in feats)
    assert 13.41 in xs, xs                        # the moved sign at its new place
    assert not list(tmp_path.glob(".signs*"))      # no staging folder left behind


def test_export_at_an_earlier_version_and_gdal_driver_names(signs_store, tmp_path):
    out = tmp_path / "v1.fgb"
    assert export(signs_store, "semantic_signs", out, fmt="FlatGeobuf", at=1) == 3
    feats = _features(out)
    assert sorted(int(f["properties"]["feature_id"]) for f in feats) == [1, 2, 3]
    assert format_name("ESRI Shapefile") == "shp" and format_name("GPKG") == "gpkg"
    with pytest.raises(BadInput, match="unknown format 'dxf'; use one of: geojson, gpkg"):
        export(signs_store, "semantic_signs", tmp_path / "x.dxf", fmt="dxf")
    with pytest.raises(StoreExists, match="exists; pass --overwrite"):
        export(signs_store, "semantic_signs", out, fmt="fgb")


def test_polygons_and_tables(signs_store, tmp_path):
    assert export(signs_store, "cautionary_areas", tmp_path / "a.shp", fmt="shp") == 1
    assert _features(tmp_path / "a.shp")[0]["geometry"]["type"] == "Polygon"
    assert {p.suffix for p in tmp_path.glob("a.*")} >= {".shp", ".shx", ".dbf", ".prj"}
    assert export(signs_store, "store_models", tmp_path / "models.csv", fmt="csv") == 1
    text = (tmp_path / "models.csv").read_text()
    assert "weights_bytes" in text and "1234" in text   # a blob is kept as its size
    with pytest.raises(BadInput, match="table without geometry; export it as gpkg or csv"):
        export(signs_store, "store_models", tmp_path / "models.kml", fmt="kml")


def test_diff_as_a_geopackage_of_inserted_updated_deleted(signs_store, tmp_path, run_cli):
    out = tmp_path / "diff.gpkg"
    r = run_cli("diff", signs_store.path, "--since", "1", "--layer", "semantic_signs", "--format", "gpkg", "-o", out)
    assert r.exit_code == 0, r.output
    assert "semantic_signs_inserted, semantic_signs_updated, semantic_signs_deleted" in r.output
    assert _layers(out) == {"semantic_signs_inserted": 1, "semantic_signs_updated": 1, "semantic_signs_deleted": 1}
    by_layer = {name: _features(out, name) for name in _layers(out)}
    assert [f["properties"]["feature_id"] for f in by_layer["semantic_signs_inserted"]] == [4]
    assert [f["properties"]["feature_id"] for f in by_layer["semantic_signs_deleted"]] == [2]
    upd = by_layer["semantic_signs_updated"]
    assert [f["properties"]["feature_id"] for f in upd] == [1]
    assert round(upd[0]["geometry"]["coordinates"][0], 5) == 13.41
    r = run_cli("diff", signs_store.path, "--since", "1", "--format", "gpkg", "-o", out)
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output
    r = run_cli("diff", signs_store.path, "--since", "1", "--format", "gpkg")
    assert r.exit_code == 2 and "give it with -o FILE.gpkg" in r.output
    r = run_cli("diff", signs_store.path, "--since", "2", "--format", "gpkg", "-o", tmp_path / "none.gpkg")
    assert r.exit_code == 8 and "nothing changed" in r.output and not (tmp_path / "none.gpkg").exists()


def test_cli_export_formats(signs_store, tmp_path, run_cli):
    for fmt in list(DRIVERS) + ["ESRI Shapefile"]:
        out = tmp_path / f"s_{fmt.replace(' ', '_')}.{format_name(fmt)}"
        r = run_cli("export", signs_store.path, "--layer", "semantic_signs", "--format", fmt, "-o", out)
        assert r.exit_code == 0 and f"wrote 3 features of semantic_signs to {out}" in r.output, r.output
    r = run_cli("export", signs_store.path, "--layer", "semantic_signs", "--format", "dxf", "-o", tmp_path / "x")
    assert r.exit_code == 2 and "dxf" in r.output


def test_mapillary_style_map_features_with_their_detections(observed, tmp_path, run_cli):
    path = observed[0]
    out = tmp_path / "features.json"
    r = run_cli("export", path, "--format", "mapillary-json", "-o", out)
    assert r.exit_code == 0, r.output
    feats = mapillary.read(out)
    with Store.open(path) as s:
        signs = s.read("semantic_signs")
    assert sorted(int(f["id"]) for f in feats) == sorted(signs["feature_id"])
    for f in feats:
        assert f["object_value"] in SIGN_CLASSES and f["object_type"] == "trafficsign"
        assert f["geometry"]["type"] == "Point" and len(f["geometry"]["coordinates"]) == 2
        assert f["first_seen_at"] <= f["last_seen_at"]
        for d in f["detections"]["data"]:
            assert d["value"] == f["object_value"] and len(d["bbox"]) == 4
    # build-map clustered each sign from boxes in several reference images, and day 2 saw most again
    built = set(signs.loc[signs["source"] == "build-map", "feature_id"].astype(str))
    refs = [sum(d["source"] == "reference" for d in f["detections"]["data"]) for f in feats if f["id"] in built]
    later = [sum(d["source"] == "later drive" for d in f["detections"]["data"]) for f in feats]
    assert built and sum(n >= 2 for n in refs) >= 0.8 * len(refs), refs
    assert all(f["detections"]["data"] for f in feats)
    assert sum(n >= 1 for n in later) >= 0.5 * len(feats), later
    seen_later = [f for f, n in zip(feats, later) if n]
    assert all(f["last_seen_at"] > f["first_seen_at"] for f in seen_later)   # day 2 comes after day 1
    r = run_cli("export", path, "--layer", "changes", "--format", "mapillary-json", "-o", tmp_path / "x.json")
    assert r.exit_code == 8 and "writes the map's signs (semantic_signs), not changes" in r.output
    r = run_cli("export", path, "--format", "gpkg", "-o", tmp_path / "x.gpkg")
    assert r.exit_code == 8 and "name the layer to export as gpkg with --layer" in r.output


def test_osmchange_of_the_maps_changes_reads_in_osmium(signs_store, tmp_path, run_cli):
    import xml.etree.ElementTree as ET

    import osmium

    s = signs_store
    with s.stage("ingest", {"drive": "d"}) as w:   # a drive north towards the added yield sign
        w.add("frames", [dict(geometry=Point(13.4007, 52.5 - 0.0004 + k * 0.00003), drive="d", frame_index=k,
                              time=f"2026-05-02T10:00:{k:02d}.000Z", image=f"x/{k}.jpg", heading_deg=0.0)
                         for k in range(10)])
    with s.stage("promote", {}) as w:
        w.add("semantic_signs", [dict(sign(9, "warning--t-roads--g1"), color="red", date_detected="2026-05-02",
                                      method="points")])
    out = tmp_path / "changes.osc"
    r = run_cli("export", s.path, "--format", "osc", "--since", "1", "--country", "DE", "-o", out)
    assert r.exit_code == 0, r.output
    assert "1 create, 1 modify, 1 delete; left out 1 signs of classes with no OSM traffic_sign value" in r.output
    root = ET.parse(out).getroot()
    assert root.tag == "osmChange" and root.get("version") == "0.6"
    assert [c.tag for c in root] == ["create", "modify", "delete"]
    nodes = {c.tag: c.findall("node") for c in root}
    assert all(len(v) == 1 for v in nodes.values())
    created = nodes["create"][0]
    tags = {t.get("k"): t.get("v") for t in created.findall("tag")}
    assert tags == {"traffic_sign": "DE:205", "direction": "180", "source": "survey", "survey:date": "2026-05-02"}
    assert int(created.get("id")) < 0 and created.get("version") is None
    assert {t.get("k"): t.get("v") for t in nodes["modify"][0].findall("tag")}["traffic_sign"] == "DE:206"
    assert nodes["modify"][0].get("version") and float(nodes["modify"][0].get("lon")) == pytest.approx(13.41)

    class Nodes(osmium.SimpleHandler):
        def __init__(self):
            super().__init__()
            self.seen = []

        def node(self, n):
            self.seen.append((n.id, n.deleted, dict(n.tags)))

    h = Nodes()
    h.apply_file(str(out))
    assert sorted(d for _, d, _ in h.seen) == [False, False, True]
    assert {t.get("traffic_sign") for _, d, t in h.seen if not d} == {"DE:205", "DE:206"}
    generic = tmp_path / "generic.osc"
    assert run_cli("export", s.path, "--format", "osc", "--since", "1", "-o", generic).exit_code == 0
    gtags = [{t.get("k"): t.get("v") for t in n.findall("tag")} for n in ET.parse(generic).getroot().iter("node")]
    assert {t.get("traffic_sign") for t in gtags if t} == {"give_way", "stop"}
    r = run_cli("export", s.path, "--format", "osc", "-o", tmp_path / "x.osc")
    assert r.exit_code == 2 and "give --since" in r.output
    r = run_cli("export", s.path, "--format", "osc", "--since", "1", "--country", "XX", "-o", tmp_path / "y.osc")
    assert r.exit_code == 8 and "no traffic_sign table for --country 'XX'" in r.output


def test_the_output_files_suffix_chooses_the_format(signs_store, tmp_path, run_cli):
    out = tmp_path / "s.gpkg"
    r = run_cli("export", signs_store.path, "--layer", "semantic_signs", "-o", out)
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:16] == b"SQLite format 3\x00" and len(_features(out)) == 3   # a GeoPackage, not JSON
    r = run_cli("export", signs_store.path, "--layer", "semantic_signs", "-o", tmp_path / "s.txt")
    assert r.exit_code == 8 and "s.txt: no format follows from its suffix; give --format" in r.output
    assert not (tmp_path / "s.txt").exists()


def test_diff_to_a_file_refuses_to_overwrite_it(signs_store, tmp_path, run_cli):
    out = tmp_path / "d.json"
    out.write_text("mine")
    r = run_cli("diff", signs_store.path, "--since", "0", "--format", "json", "-o", out)
    assert r.exit_code == 2 and "exists; pass --overwrite" in r.output and out.read_text() == "mine"
    r = run_cli("diff", signs_store.path, "--since", "0", "--format", "json", "-o", out, "--overwrite")
    assert r.exit_code == 0 and json.loads(out.read_text())["since"] == 0
