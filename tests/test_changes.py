"""Change detection (spatial join with radius R and type equality), evidence, promotion and rejection."""

import geopandas as gpd
import numpy as np
import pytest
from conftest import copy_store
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.evaluation import report as eval_report
from mapstore.geo import LocalFrame
from mapstore.geometry import joins
from mapstore.stages import detect_changes as detect_changes_mod
from mapstore.stages import promote as promote_mod
from mapstore.store.store import Store

F = LocalFrame(13.4, 52.5, 40.0)


def _p(e, n, u=2.0):
    lon, lat, h = F.to_wgs84(e, n, u)
    return Point(float(lon), float(lat), float(h))


def _street_store(path):
    """A store with a straight street driven north, a stop sign beside it and a sign 500 m away."""
    s = Store.create(path)
    with s.stage("build-map", {}) as w:
        ids = w.add("semantic_signs", [dict(geometry=_p(4, 40), sign_class="regulatory--stop--g1", color="red",
                                            date_detected="2026-01-01", source="build-map", method="points"),
                                       dict(geometry=_p(500, 500), sign_class="regulatory--yield--g1", color="red",
                                            date_detected="2026-01-01", source="build-map", method="points")])
        w.add("temporary_signs", [dict(geometry=_p(4, 40), sign_class="regulatory--stop--g1", status="confirmed",
                                       semantic_feature_id=ids[0], evidence_count=3, n_vehicles=1, n_days=1),
                                  dict(geometry=_p(500, 500), sign_class="regulatory--yield--g1", status="confirmed",
                                       semantic_feature_id=ids[1], evidence_count=3, n_vehicles=1, n_days=1)])
    return s


def _drive(s, drive, vehicle, day, observations, start=0):
    """A drive up the street from ``start`` m (frames every 2 m, heading north) and its observations, as ingest
    and observe write."""
    with s.stage("ingest", {"drive": drive}) as w:
        w.add("drives", [dict(drive=drive, vehicle=vehicle, start_time=f"{day}T10:00:00.000Z")])
        w.add("frames", [dict(geometry=_p(0, n, 1.4), drive=drive, frame_index=k, time=f"{day}T10:00:{k:02d}.000Z",
                              image=f"x/{k}.jpg", heading_deg=0.0) for k, n in enumerate(range(start, 100, 2))])
    with s.stage("observe", {"drive": drive, "model": None}) as w:
        w.add("realtime_observations", [dict(geometry=_p(e, n), drive=drive, vehicle=vehicle, time=f"{day}T10:00:05Z",
                                             sign_class=c, n_frames=20, method="triangulated", distance_min=2.0,
                                             distance_max=25.0, expected_error_m=0.8) for e, n, c in observations])


def test_added_sign_waits_for_two_vehicles_on_two_days_then_becomes_permanent(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [(4.5, 40.5, "regulatory--stop--g1"), (-4, 70, "regulatory--no-entry--g1")])
    r = detect_changes_mod.run(s, "a")
    assert r["events"] == {"added": 1} and r["confirmed"] == 1
    # the yield sign 500 m away was never passed: never reported removed
    assert r["in_corridor"] == 1
    ch = s.read("changes")
    assert list(ch["change_type"]) == ["added"] and list(ch["status"]) == ["pending"]
    assert s.read("cautionary_areas").geometry.iloc[0].contains(ch.geometry.iloc[0])
    assert promote_mod.run(s)["waiting"] == 1
    assert "regulatory--no-entry--g1" not in set(s.read("semantic_signs")["sign_class"])
    _drive(s, "b", "v2", "2026-02-03", [(4.2, 39.8, "regulatory--stop--g1"), (-3.6, 69.5, "regulatory--no-entry--g1")])
    r = detect_changes_mod.run(s, "b")
    assert r["events"] == {} and r["evidence"] == {"supports": 1}
    ch = s.read("changes")
    assert (ch["n_vehicles"].iloc[0], ch["n_days"].iloc[0]) == (2, 2)
    before = s.head()
    p = promote_mod.run(s)
    assert p["promoted"] == {"added": 1}
    sem = s.read("semantic_signs")
    assert "regulatory--no-entry--g1" in set(sem["sign_class"])
    assert s.read("changes")["status"].iloc[0] == "permanent"
    assert set(s.read("temporary_signs")["status"]) == {"confirmed"}
    # map vendors see exactly the promotion
    d = s.diff(before)
    assert len(d["semantic_signs"].added) == 1 and not d["semantic_signs"].removed


def test_removal_contradicted_by_a_later_drive_is_rejected(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [])
    r = detect_changes_mod.run(s, "a")
    assert r["events"] == {"removed": 1}
    assert s.read("temporary_signs")["status"].value_counts()["pending_removed"] == 1
    _drive(s, "b", "v2", "2026-02-02", [(3.8, 40.2, "regulatory--stop--g1")])
    r = detect_changes_mod.run(s, "b")
    assert r["evidence"] == {"contradicts": 1}
    p = promote_mod.run(s, min_vehicles=1, min_days=1)
    assert p["rejected"] == 1 and not p["promoted"]
    assert s.read("changes")["status"].iloc[0] == "rejected"
    assert set(s.read("temporary_signs")["status"]) == {"confirmed"}
    assert len(s.read("semantic_signs")) == 2


def test_replaced_and_moved(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [(4.4, 40.3, "regulatory--yield--g1")])
    r = detect_changes_mod.run(s, "a")
    assert r["events"] == {"replaced": 1}
    c = s.read("changes").iloc[0]
    assert (c["sign_class"], c["old_class"]) == ("regulatory--yield--g1", "regulatory--stop--g1")
    s2 = _street_store(tmp_path / "m2.gpkg")
    _drive(s2, "a", "v1", "2026-02-01", [(-4, 80, "regulatory--stop--g1")])   # 40 m further up: beyond R
    r = detect_changes_mod.run(s2, "a")
    assert r["events"] == {"moved": 1}
    c = s2.read("changes").iloc[0]
    assert c["from_lon"] == pytest.approx(_p(4, 40).x) and c["from_lat"] == pytest.approx(_p(4, 40).y)
    promote_mod.run(s2, min_vehicles=1, min_days=1)
    sem = s2.read("semantic_signs")
    stop = sem[sem["sign_class"] == "regulatory--stop--g1"]
    assert len(stop) == 1 and stop.geometry.iloc[0].distance(_p(-4, 80)) < 1e-9   # moved, same identity
    assert int(stop["feature_id"].iloc[0]) == 1


def test_a_replacement_and_an_addition_of_the_old_type_further_on_are_no_move(tmp_path):
    # the stop sign replaced by a yield sign at its place, and a stop sign added 50 m on: the yield sign at
    # the old place makes it a replacement, and the new stop sign an addition (taken first, it once read as
    # the stop sign moved and the yield sign added)
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [(-4, 90, "regulatory--stop--g1"), (4.4, 40.3, "regulatory--yield--g1")])
    r = detect_changes_mod.run(s, "a")
    assert r["events"] == {"replaced": 1, "added": 1}
    ch = s.read("changes").set_index("change_type")
    assert (ch.loc["replaced", "sign_class"], ch.loc["replaced", "old_class"]) == ("regulatory--yield--g1",
                                                                                   "regulatory--stop--g1")
    assert ch.loc["added", "sign_class"] == "regulatory--stop--g1"


def test_a_replacement_beside_the_start_of_a_drive_is_seen_by_its_observation(tmp_path):
    # the drive starts 2 m short of the stop sign: its GPS corridor never has the sign in view, yet the drive
    # observed a yield sign where the stop sign stood, so it saw that place
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [(4.4, 40.3, "regulatory--yield--g1")], start=38)
    r = detect_changes_mod.run(s, "a")
    assert r["in_corridor"] == 0 and r["events"] == {"replaced": 1}
    c = s.read("changes").iloc[0]
    assert (c["sign_class"], c["old_class"]) == ("regulatory--yield--g1", "regulatory--stop--g1")
    # with nothing observed there, the sign it never had in view is not reported removed
    s2 = _street_store(tmp_path / "m2.gpkg")
    _drive(s2, "a", "v1", "2026-02-01", [], start=38)
    assert detect_changes_mod.run(s2, "a")["events"] == {}


@pytest.mark.parametrize("engine", ["grid", "geopandas", "dask"])
def test_join_engines_agree_with_the_geopackage_rtree(tmp_path, engine):
    rng = np.random.default_rng(3)
    s = Store.create(tmp_path / "j.gpkg")
    signs = [dict(geometry=_p(*rng.uniform(-500, 500, 2)), sign_class="s", status="confirmed") for _ in range(600)]
    with s.stage("build-map", {}) as w:
        w.add("temporary_signs", signs)
    temp = s.read("temporary_signs")
    obs = gpd.GeoDataFrame(geometry=[_p(*rng.uniform(-520, 520, 2)) for _ in range(3000)], crs="EPSG:4326")
    ref = joins.candidate_pairs(s, obs, temp, 20.0, "gpkg")
    assert len(ref) > 100
    assert joins.candidate_pairs(s, obs, temp, 20.0, engine) == ref
    # and a brute-force check of the radius itself
    d = np.array([p[2] for p in ref])
    assert d.max() <= 20.0
    if engine == "dask":
        # many spatial partitions on both sides (only pairs of nearby partitions are joined), and a
        # scheduler given by its address, as in production
        from distributed import LocalCluster

        with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
            got = joins.join_dask(obs, temp, 20.0, scheduler=cluster.scheduler_address, rows_per_partition=400).tolist()
        assert got == ref


def test_the_join_with_type_equality_is_the_join_filtered_by_type(tmp_path):
    """`same_class`: only pairs of one class, and all of them, by every engine; distances as without."""
    rng = np.random.default_rng(5)
    classes = ["regulatory--stop--g1", "regulatory--yield--g1", "warning--curve-left--g1"]
    s = Store.create(tmp_path / "j.gpkg")
    with s.stage("build-map", {}) as w:
        w.add("temporary_signs", [dict(geometry=_p(*rng.uniform(-300, 300, 2)), sign_class=str(rng.choice(classes)),
                                       status="confirmed") for _ in range(400)])
    temp = s.read("temporary_signs")
    obs = gpd.GeoDataFrame({"sign_class": rng.choice(classes, 2000)},
                           geometry=[_p(*rng.uniform(-320, 320, 2)) for _ in range(2000)], crs="EPSG:4326")
    every = joins.candidate_pairs(s, obs, temp, 25.0, "gpkg")
    cls = dict(zip(temp["feature_id"], temp["sign_class"]))
    want = [p for p in every if cls[p[1]] == obs["sign_class"].iloc[p[0]]]
    assert 50 < len(want) < len(every)
    for engine in ("grid", "gpkg", "geopandas", "dask"):
        assert joins.candidate_pairs(s, obs, temp, 25.0, engine, same_class=True) == want, engine


def test_the_plane_distance_of_nearby_points_is_the_geodesic_one():
    """The grid's distances stand in for pyproj's Geod.inv within 100 m: to a micrometre, at any latitude
    and across the antimeridian."""
    from mapstore.geo import GEOD

    rng = np.random.default_rng(2)
    for lat in (0.0, 35.0, 52.5, 70.0, 85.0, -60.0):
        lon1, lat1 = rng.uniform(-180, 180, 5000), lat + rng.uniform(-1, 1, 5000)
        lon2, lat2, _ = GEOD.fwd(lon1, lat1, rng.uniform(0, 360, 5000), rng.uniform(0, 100, 5000))
        exact = GEOD.inv(lon1, lat1, lon2, lat2)[2]
        assert np.abs(joins.near_distance_m(lon1, lat1, lon2, lat2) - exact).max() < 1e-6, lat


def test_the_grid_join_at_high_latitude_and_on_a_tiny_map():
    """Cells stay at least R wide where degrees of longitude are short; one sign and one observation."""
    from mapstore.geo import GEOD

    lon, lat = 25.0, 78.2   # Svalbard
    rng = np.random.default_rng(4)
    slon, slat, _ = GEOD.fwd(np.full(300, lon), np.full(300, lat), rng.uniform(0, 360, 300), rng.uniform(0, 2000, 300))
    olon, olat, _ = GEOD.fwd(np.full(3000, lon), np.full(3000, lat), rng.uniform(0, 360, 3000), rng.uniform(0, 2000,
                                                                                                            3000))
    signs = gpd.GeoDataFrame({"feature_id": np.arange(300) + 1, "sign_class": ["s"] * 300},
                             geometry=gpd.points_from_xy(slon, slat), crs="EPSG:4326")
    obs = gpd.GeoDataFrame({"sign_class": ["s"] * 3000}, geometry=gpd.points_from_xy(olon, olat), crs="EPSG:4326")
    got = joins.candidate_pairs(None, obs, signs, 30.0, "grid")
    assert got == joins.candidate_pairs(None, obs, signs, 30.0, "geopandas") and len(got) > 30
    few = obs.iloc[:100]   # fewer observations than signs: the observations query
    assert joins.candidate_pairs(None, few, signs, 30.0, "grid") == joins.candidate_pairs(None, few, signs, 30.0,
                                                                                          "geopandas")
    one = joins.candidate_pairs(None, obs.iloc[:1], signs.iloc[:1], 1e7, "grid")
    assert len(one) == 1 and one[0][:2] == (0, 1)
    assert joins.candidate_pairs(None, obs.iloc[:0], signs, 30.0, "grid") == []


def test_bad_inputs_leave_the_store_as_it_was(tmp_path, run_cli):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [])
    with s.stage("ingest", {"drive": "b"}) as w:
        w.add("drives", [dict(drive="b", vehicle="v9")])
        w.add("frames", [dict(geometry=_p(0, 0), drive="b", frame_index=0, time="2026-02-02T00:00:00Z", image="x")])
    head = s.head()
    s.close()
    p = str(tmp_path / "m.gpkg")
    for args, msg in ((["--radius", "0"], "--radius"), (["--radius", "-5"], "--radius")):
        r = run_cli("detect-changes", p, "--drive", "a", *args)
        assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output   # a usage error
    r = run_cli("detect-changes", p, "--drive", "b")
    assert r.exit_code == 8 and "not been observed" in r.output
    r = run_cli("detect-changes", p, "--drive", "zz")
    assert r.exit_code == 8 and "Error: no drive 'zz' in m.gpkg; ingest it first" in r.output
    empty = Store.create(tmp_path / "e.gpkg")
    _drive(empty, "a", "v1", "2026-02-01", [])
    empty.close()
    r = run_cli("detect-changes", str(tmp_path / "e.gpkg"), "--drive", "a")
    assert r.exit_code == 8 and "the map of e.gpkg is empty; run mapstore build-map first" in r.output
    with Store.open(p) as s:
        assert s.head() == head


def test_whole_pipeline_changes_against_truth(observed, small_world, tmp_path, run_cli):
    path = copy_store(observed[0], tmp_path / "p")
    r = run_cli("detect-changes", str(path), "--drive", "day2")
    assert r.exit_code == 0, r.output
    r = run_cli("promote", str(path), "--min-vehicles", "1", "--min-days", "1")
    assert r.exit_code == 0, r.output
    with Store.open(path) as s:
        ev = eval_report.evaluate(s, small_world)
    c = ev["changes"]
    assert c["f1"] >= 0.95, c
    r = run_cli("evaluate", str(path), "--truth", str(small_world))
    assert r.exit_code == 0 and "confusion matrix" in r.output and "F1" in r.output


def test_observations_of_an_older_model_are_refused(observed, tmp_path):
    path = copy_store(observed[0], tmp_path / "o")
    with Store.open(path, write=True) as s:
        m = s.read("geometric_models")
        with s.stage("reconstruct", {}) as w:   # a new model (same content, new identity)
            w.replace_all("geometric_models", m.drop(columns=["feature_id"]))
        head = s.head()
        with pytest.raises(BadInput, match="another geometric model"):
            detect_changes_mod.run(s, "day2")
        assert s.head() == head


def test_each_confirmation_refines_the_map_sign_and_a_far_one_pulls_little(tmp_path):
    from mapstore.geometry.aggregate import robust_mean

    s = _street_store(tmp_path / "m.gpkg")     # the map put the stop sign at (4, 40); say it stands at (5, 41)
    stop = int(s.read("semantic_signs")["feature_id"].iloc[0])
    seen = [(5.3, 40.8), (4.8, 41.3), (5.1, 40.9), (13.0, 45.0)]   # the last: a poor estimate 9 m off
    for k, (e, n) in enumerate(seen):
        _drive(s, f"d{k}", f"v{k % 2}", f"2026-02-0{k + 1}", [(e, n, "regulatory--stop--g1")])
        r = detect_changes_mod.run(s, f"d{k}")
        assert r["refined"] == 1 and r["events"] == {}
    sem = s.read("semantic_signs").set_index("feature_id").loc[stop]
    e, n, _ = F.to_local(sem.geometry.x, sem.geometry.y, sem.geometry.z)
    assert float(np.hypot(e - 5, n - 41)) < 0.6 < float(np.hypot(4 - 5, 40 - 41))   # closer than the map's own
    assert (sem.n_observations, sem.last_seen) == (4, "2026-02-04")
    assert 0 < sem.position_error_m < 0.8
    ob = s.read("sign_observations")
    assert sorted(ob["source"]) == ["drive"] * 4 + ["map"] and set(ob["semantic_feature_id"]) == {stop}
    # the belief the next drive is joined with is the refined position
    t = s.read("temporary_signs").set_index("semantic_feature_id").loc[stop]
    assert t.geometry.equals(sem.geometry)
    # the far estimate moved the sign by a bounded amount (Huber), not by its share of a plain mean
    xyz = np.array([[4, 40, 2.0], [5.3, 40.8, 2], [4.8, 41.3, 2], [5.1, 40.9, 2], [13, 45, 2]])
    mean, _, w = robust_mean(xyz, [0.8] * 5)
    assert w[-1] < 0.1 and np.hypot(*(mean[:2] - [5, 41])) < np.hypot(*(xyz.mean(0)[:2] - [5, 41]))
    # detect-changes run again for a drive replaces its observation, it does not count it twice
    detect_changes_mod.run(s, "d3")
    assert s.read("semantic_signs").set_index("feature_id").loc[stop].n_observations == 4


def test_a_sign_edited_by_hand_is_not_moved_by_drives(tmp_path):
    from mapstore.store import edits

    s = _street_store(tmp_path / "m.gpkg")
    stop = int(s.read("semantic_signs")["feature_id"].iloc[0])
    target = _p(4.2, 40.2)
    edits.edit(s, "semantic_signs", stop, move=(target.x, target.y))
    before = s.read("semantic_signs").set_index("feature_id").loc[stop].geometry
    _drive(s, "a", "v1", "2026-02-01", [(5.0, 41.0, "regulatory--stop--g1")])
    r = detect_changes_mod.run(s, "a")
    assert r["kept_edited"] == [stop] and r["refined"] == 0
    assert s.read("semantic_signs").set_index("feature_id").loc[stop].geometry.equals(before)


def _segmented_drive(s, drive, day, truck):
    """A drive up the street that sees nothing, with every frame segmented as a 640x360 camera of focal
    400 px would: a vehicle where the stop sign at (4, 40) would be (``truck``), else buildings."""
    import json

    from mapstore.store.blobs import pack_probs
    from mapstore.taxonomy import SEG_CLASSES

    _drive(s, drive, "v9", day, [])
    with s.stage("detect", {"drive": drive}) as w:
        w.update("drives", [dict(s.read("drives", where="drive = ?", args=(drive,)).iloc[0].to_dict(),
                                 width=640, height=360)])
        rows = []
        for k, n in enumerate(range(0, 100, 2)):
            p = np.zeros((len(SEG_CLASSES), 90, 160), np.float32)
            p[SEG_CLASSES.index("building")] = 1.0
            de, dn = 4.0, 40.0 - n
            if truck and dn > 2:
                u = 320 + 400 * de / dn                # the sign's column, its rows above the horizon
                half = 400 * 2.5 / dn
                c0, c1 = int(max(0, (u - half) / 4)), int(min(160, (u + half) / 4 + 1))
                p[:, 20:46, c0:c1] = 0.0
                p[SEG_CLASSES.index("vehicle"), 20:46, c0:c1] = 1.0
            rows.append(dict(drive=drive, frame_index=k, image=f"x/{k}.jpg", classes=json.dumps(SEG_CLASSES),
                             width=160, height=90, probs=pack_probs(p)))
        w.add("frame_segmentations", rows)
    with s.stage("observe", {"drive": drive, "model": None}) as w:
        w.report = {"focal_px": 400.0}


def test_a_sign_hidden_behind_a_vehicle_is_not_reported_removed(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _segmented_drive(s, "hidden", "2026-02-01", truck=True)
    r = detect_changes_mod.run(s, "hidden")
    stop = int(s.read("temporary_signs").iloc[0]["feature_id"])
    assert r["occluded"] == [stop] and r["events"] == {}, r
    # the same drive with the sign in plain view and not there: it is gone
    _segmented_drive(s, "open", "2026-02-02", truck=False)
    r = detect_changes_mod.run(s, "open")
    assert r["occluded"] == [] and r["events"] == {"removed": 1}, r


def test_a_second_drive_that_misses_a_pending_removal_supports_it_once(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [])
    assert detect_changes_mod.run(s, "a")["events"] == {"removed": 1}
    _drive(s, "b", "v2", "2026-02-02", [])
    r = detect_changes_mod.run(s, "b")
    assert r["events"] == {} and r["evidence"] == {"supports": 1}, r
    ch = s.read("changes")
    assert len(ch) == 1 and (ch["n_vehicles"].iloc[0], ch["n_days"].iloc[0]) == (2, 2)
    assert promote_mod.run(s)["promoted"] == {"removed": 1}
    assert "regulatory--stop--g1" not in set(s.read("semantic_signs")["sign_class"])
    assert len(s.read("temporary_signs")) == 1     # the yield sign far away: the stop sign's belief is gone


def test_a_pending_addition_a_later_drive_misses_is_contradicted_not_removed(tmp_path):
    s = _street_store(tmp_path / "m.gpkg")
    _drive(s, "a", "v1", "2026-02-01", [(4.5, 40.5, "regulatory--stop--g1"), (-4, 70, "regulatory--no-entry--g1")])
    assert detect_changes_mod.run(s, "a")["events"] == {"added": 1}
    _drive(s, "b", "v2", "2026-02-02", [(4.5, 40.5, "regulatory--stop--g1")])
    r = detect_changes_mod.run(s, "b")
    assert r["events"] == {} and r["evidence"] == {"contradicts": 1}, r
    assert promote_mod.run(s)["rejected"] == 1 and len(s.read("changes")) == 1


def test_the_rtree_join_asks_the_index_once_per_envelope(tmp_path):
    """The gpkg engine's plan: envelopes outside, the R-tree by its box constraints, the row by its id (a
    plan that scans the envelopes for every map sign made 20,000 signs take minutes)."""
    s = Store.create(tmp_path / "j.gpkg")
    with s.stage("build-map", {}) as w:
        w.add("temporary_signs", [dict(geometry=_p(float(k), 0.0), sign_class="s",
                                       status="confirmed") for k in range(50)])
    s.envelope_candidates("temporary_signs", [0.0], [1.0], [0.0], [1.0])   # makes the temporary table
    plan = [r[-1] for r in s._conn.execute("EXPLAIN QUERY PLAN " + s.envelope_sql(s.layer("temporary_signs")))]
    assert plan[0].startswith("SCAN e"), plan
    assert plan[1].startswith("SCAN r VIRTUAL TABLE INDEX") and ":B" in plan[1], plan   # box constraints used
    assert "INTEGER PRIMARY KEY" in plan[2], plan


def test_points_without_coordinates_pair_with_nothing():
    """An observation or sign with an empty or missing geometry is in no pair, and the others keep theirs."""
    from shapely.geometry import Point

    signs = gpd.GeoDataFrame({"feature_id": [1, 2, 3], "sign_class": ["s"] * 3},
                             geometry=[_p(0, 0), Point(), _p(30, 0)], crs="EPSG:4326")
    obs = gpd.GeoDataFrame({"sign_class": ["s"] * 4}, geometry=[_p(1, 0), None, Point(), _p(29, 0)], crs="EPSG:4326")
    for engine in ("grid", "geopandas"):
        got = joins.candidate_pairs(None, obs, signs, 5.0, engine)
        assert [(i, f) for i, f, _ in got] == [(0, 1), (3, 3)], engine


def test_two_changes_at_one_place_are_each_paired_with_their_own_record(tmp_path):
    """A sign replaced on day 3 and removed on day 6 at the same place: the removal's record lies nearer to
    the replacement's true place, yet each true change is paired with the record of its own type."""
    import json

    from mapstore.evaluation import changes as eval_changes

    world = tmp_path / "w"
    (world / "truth").mkdir(parents=True)
    lon, lat, _ = F.to_wgs84(4.0, 40.0, 2.0)
    feats = [dict(type="Feature", id=i, geometry=dict(type="Point", coordinates=[float(lon), float(lat)]),
                  properties=dict(change_type=t, sign_class="regulatory--stop--g1", day=d))
             for i, (t, d) in enumerate((("replaced", 3), ("removed", 6)), 1)]
    (world / "truth" / "changes.geojson").write_text(json.dumps(dict(type="FeatureCollection", features=feats)))
    s = Store.create(tmp_path / "m.gpkg")
    with s.stage("promote", {}) as w:
        w.add("changes", [dict(geometry=_p(4.5, 40.1), change_type="replaced", status="permanent",
                               sign_class="regulatory--stop--g1"),
                          dict(geometry=_p(4.3, 40.1), change_type="removed", status="permanent",
                               sign_class="regulatory--stop--g1")])
    r = eval_changes.evaluate(s, world, statuses=("permanent",))
    assert r["correct"] == 2 and r["f1"] == 1.0, r["pairs"]
    assert sorted((p["change_type"], p["found"]) for p in r["pairs"]) == [("removed", "removed"),
                                                                         ("replaced", "replaced")]
    # a record of another type is still paired (a wrong type, not a miss) where none of the right type is near
    r = eval_changes.evaluate(s, world, statuses=("permanent",), until_day=3)
    assert r["true_changes"] == 1 and r["correct"] == 1 and r["found_changes"] == 2 and r["precision"] == 0.5
    s.close()


def test_a_moved_sign_is_refined_at_its_new_place_not_pulled_back_by_its_old_observations(tmp_path):
    """Drives confirm the stop sign at (4, 40) for days; then it stands 40 m up the street. Once the move
    is permanent, the next drive's confirmation refines it where it now stands, and reports no second move."""
    s = _street_store(tmp_path / "m.gpkg")
    stop = int(s.read("semantic_signs")["feature_id"].iloc[0])
    for k in range(4):   # its history at the old place
        _drive(s, f"old{k}", f"v{k % 2}", f"2026-02-0{k + 1}", [(4.1, 40.1, "regulatory--stop--g1")])
        assert detect_changes_mod.run(s, f"old{k}")["refined"] == 1
    for k, day in enumerate(("2026-02-06", "2026-02-07")):   # moved: two vehicles on two days
        _drive(s, f"new{k}", f"v{k}", day, [(-4, 80, "regulatory--stop--g1")])
        detect_changes_mod.run(s, f"new{k}")
    assert promote_mod.run(s)["promoted"] == {"moved": 1}
    assert s.read("sign_observations").empty   # the old place's observations are closed with it
    _drive(s, "after", "v0", "2026-02-08", [(-4.2, 80.3, "regulatory--stop--g1")])
    r = detect_changes_mod.run(s, "after")
    assert r["events"] == {} and r["refined"] == 1, r
    sem = s.read("semantic_signs").set_index("feature_id").loc[stop]
    e, n, _ = F.to_local(sem.geometry.x, sem.geometry.y, sem.geometry.z)
    assert float(np.hypot(e + 4, n - 80)) < 0.5, (e, n)
    t = s.read("temporary_signs").set_index("semantic_feature_id").loc[stop]
    assert t.status == "confirmed" and t.geometry.equals(sem.geometry)
    s.close()
