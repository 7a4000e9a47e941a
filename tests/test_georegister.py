"""georegister: later drives' GPS moves the whole geometric layer by the similarity that fits every drive's
GPS (heading, scale, offset), in one version."""

import json
import re

import numpy as np
import pytest
from conftest import copy_store

from mapstore.stages import ingest
from mapstore.store.colmap import load_model
from mapstore.store.store import Store


@pytest.fixture(scope="module")
def with_day2(reconstructed):
    """Day 1 reconstructed, day 2 ingested (as the demo runs them), before georegister."""
    with Store.open(reconstructed[0]) as s:
        assert set(s.read("drives")["drive"]) == {"day1", "day2"} and s.versions()[-1]["command"] == "reconstruct"
    return reconstructed[0]


def test_georegister_moves_cameras_points_and_model_together(with_day2, small_world, tmp_path, run_cli):
    path = copy_store(with_day2, tmp_path / "g")
    with Store.open(path) as s:
        head = s.head()
        cams0, pts0 = s.read("geometric_cameras"), s.read("geometric_points")
    r = run_cli("georegister", path, "--drive", "day2", "--truth", small_world, "-q")
    assert r.exit_code == 0, r.output
    assert "moved the geometric layer" in r.output and "camera position error" in r.output
    with Store.open(path) as s:
        assert s.head() == head + 1
        cams1, pts1 = s.read("geometric_cameras"), s.read("geometric_points")
        rec, frame, model = load_model(s)
        report = json.loads(model["report"])["georegistration_refined"]
    day2 = report["drives"]["day2"]
    assert day2["registered"] >= 5
    t = np.array(report["correction_enu_m"])
    # two drives weigh the same, and the reconstruction's own fit left its drive (about) no offset: the model
    # moves by about half of day 2's offset, and turns and scales by a little
    assert np.linalg.norm(t[:2] - np.array(day2["offset_enu_m"][:2]) / 2) < 0.3, (t, day2)
    # (the small world's 160 m under day 1's GPS came out 1.3 % long and 0.7 degrees turned: the GPS bias drifts
    # along a drive)
    assert abs(report["correction_heading_deg"]) < 2.0 and abs(report["correction_scale"] - 1) < 0.03, report
    # and the cameras come nearer their true places (this world: 1.11 -> 0.41 m; the offset alone gave 0.55 m)
    before, after = map(float, re.search(r"camera position error median ([\d.]+) m -> ([\d.]+) m", r.output).groups())
    assert after < 0.8 * before, r.output
    M = np.array(report["correction_sim3"])
    assert len(cams1) == len(cams0) and len(pts1) == len(pts0)
    for before, after in ((cams0, cams1), (pts0, pts1)):
        x0 = before[["local_x", "local_y", "local_z"]].to_numpy()
        assert np.allclose(after[["local_x", "local_y", "local_z"]].to_numpy(), x0 @ M[:, :3].T + M[:, 3], atol=2e-3)
    xyz = ["local_x", "local_y", "local_z"]
    assert np.allclose((cams1[xyz].to_numpy() - cams0[xyz].to_numpy()).mean(0), t, atol=2e-3)
    # the cameras' heading turned with the model
    turn = (cams1["heading_deg"].to_numpy() - cams0["heading_deg"].to_numpy() + 180) % 360 - 180
    assert np.allclose(turn, report["correction_heading_deg"], atol=0.01)
    for after in (cams1, pts1):
        # WGS84 geometry follows the local coordinates
        e, n, u = frame.to_local(after.geometry.x.to_numpy(), after.geometry.y.to_numpy(),
                                 np.array([g.z for g in after.geometry]))
        assert np.allclose(np.column_stack([e, n, u]), after[["local_x", "local_y", "local_z"]].to_numpy(), atol=1e-3)
    # the stored COLMAP model moved with the tables, so later stages register against the refined model
    centres = {im.name: im.projection_center() for im in rec.images.values() if im.has_pose}
    got = np.array([centres[n] for n in cams1["image"]])
    assert np.allclose(got, cams1[["local_x", "local_y", "local_z"]].to_numpy(), atol=1e-3)
    T = np.array(json.loads(model["model_to_local"]))
    assert T.shape == (3, 4)
    # a second run with the same drive measures it again against the moved model: (almost) no further move
    r = run_cli("georegister", path, "--drive", "day2", "-q")
    assert r.exit_code == 0, r.output
    with Store.open(path) as s:
        again = json.loads(load_model(s)[2]["report"])["georegistration_refined"]
    assert np.linalg.norm(again["correction_enu_m"]) < 0.2, again
    assert abs(again["correction_heading_deg"]) < 0.1 and abs(again["correction_scale"] - 1) < 0.002, again
    assert np.allclose(again["total_correction_enu_m"], t, atol=0.2)


def test_georegister_bad_input_leaves_the_store_unchanged(with_day2, mapped, tmp_path, run_cli):
    path = copy_store(with_day2, tmp_path / "b")
    with Store.open(path) as s:
        head = s.head()
    r = run_cli("georegister", path, "--drive", "day1")
    assert r.exit_code == 8 and "reconstructed from" in r.output and "Traceback" not in r.output
    r = run_cli("georegister", path, "--drive", "day9")
    assert r.exit_code == 8 and "no drive 'day9'" in r.output
    r = run_cli("georegister", path, "--drive", "day2", "--every", "0")
    assert r.exit_code == 2 and "--every" in r.output
    with Store.open(path) as s:
        assert s.head() == head
    built = copy_store(mapped[0], tmp_path / "m")
    with Store.open(built) as s:
        head = s.head()
    r = run_cli("georegister", built, "--drive", "day2")
    assert r.exit_code == 8 and "before mapstore build-map" in r.output
    with Store.open(built) as s:
        assert s.head() == head


def _shifted_gpx(src, dst, north_m):
    """``src``'s track moved ``north_m`` metres north: a GPS with another bias than the drives the model has seen."""
    import gpxpy

    gpx = gpxpy.parse(src.read_text())
    for track in gpx.tracks:
        for seg in track.segments:
            for p in seg.points:
                p.latitude += north_m / 111_320.0
    dst.write_text(gpx.to_xml())
    return dst


def test_georegister_with_map_moves_the_map_with_the_model(observed, small_world, tmp_path, run_cli):
    """After build-map, --with-map moves the signs, the belief, the observations and what refined the signs
    by the model's correction; a sign edited by hand stays where the person put it."""
    from mapstore.stages import detect_changes
    from mapstore.store import edits

    path = copy_store(observed[0], tmp_path / "w")
    day2 = small_world / "day2"
    with Store.open(path, write=True) as s:
        detect_changes.run(s, "day2")          # the signs day 2 confirmed gather sign_observations
        # the store was geo-registered with day 2's GPS already; a drive whose GPS sits 3 m north moves it again
        ingest.run(s, day2 / "video.mp4", "north", "v3", gps=_shifted_gpx(day2 / "track.gpx", tmp_path / "n.gpx", 3.0))
        first, second = s.read("semantic_signs")["feature_id"].iloc[:2]
        g = s.read("semantic_signs").set_index("feature_id").loc[int(second)].geometry
        edits.edit(s, "semantic_signs", int(second), move=(g.x + 1e-5, g.y))
        before = {k: s.read(k) for k in ("semantic_signs", "temporary_signs", "realtime_observations")}
        ob0 = s.read("sign_observations")
        head = s.head()
    r = run_cli("georegister", path, "--drive", "north", "--with-map", "-q")
    assert r.exit_code == 0 and "moved with it:" in r.output, r.output
    with Store.open(path) as s:
        assert s.head() == head + 1
        rec, frame, model = load_model(s)
        refined = json.loads(model["report"])["georegistration_refined"]
        t = np.array(refined["correction_enu_m"])
        assert t[1] > 0.3 and abs(t[0]) < 0.3, t     # northwards, by a share of the 3 m
        M = np.array(refined["correction_sim3"])
        for layer, b in before.items():
            a = s.read(layer).set_index("feature_id")
            b = b.set_index("feature_id")
            keep = [f for f in b.index if not (layer == "semantic_signs" and f == int(second))]
            e0 = np.column_stack(frame.to_local(b.loc[keep].geometry.x, b.loc[keep].geometry.y,
                                                [p.z for p in b.loc[keep].geometry]))
            e1 = np.column_stack(frame.to_local(a.loc[keep].geometry.x, a.loc[keep].geometry.y,
                                                [p.z for p in a.loc[keep].geometry]))
            assert np.allclose(e1, e0 @ M[:, :3].T + M[:, 3], atol=2e-3), layer
        assert s.read("semantic_signs").set_index("feature_id").loc[int(second)].geometry.equals(
            before["semantic_signs"].set_index("feature_id").loc[int(second)].geometry)
        ob1 = s.read("sign_observations")
        moved = ob1[ob1["semantic_feature_id"] != int(second)]
        if len(moved):
            o0 = ob0.set_index("feature_id").loc[moved["feature_id"]]
            x1 = np.column_stack(frame.to_local(moved["lon"], moved["lat"], moved["h"]))
            x0 = np.column_stack(frame.to_local(o0["lon"], o0["lat"], o0["h"]))
            assert np.allclose(x1, x0 @ M[:, :3].T + M[:, 3], atol=2e-3)


def _turned_gpx(src, dst, degrees):
    """``src``'s track turned ``degrees`` counter-clockwise about its middle (a GPS whose bias drifted along
    the drive turns the street it traces)."""
    import gpxpy

    from mapstore.geo import LocalFrame

    gpx = gpxpy.parse(src.read_text())
    pts = [p for track in gpx.tracks for seg in track.segments for p in seg.points]
    mid = LocalFrame(float(np.mean([p.longitude for p in pts])), float(np.mean([p.latitude for p in pts])))
    e, n, _ = mid.to_local([p.longitude for p in pts], [p.latitude for p in pts])
    a = np.radians(degrees)
    lon, lat, _ = mid.to_wgs84(np.cos(a) * e - np.sin(a) * n, np.sin(a) * e + np.cos(a) * n)
    for p, x, y in zip(pts, lon, lat):
        p.longitude, p.latitude = float(x), float(y)
    dst.write_text(gpx.to_xml())
    return dst


def test_a_later_drive_whose_gps_turns_the_street_turns_the_model_by_its_share(with_day2, small_world, tmp_path):
    """The heading of a model comes from one drive's GPS; a drive whose GPS traces the street turned by 3
    degrees turns it by its share (two drives: half), and a drive's bias is not taken for an offset only."""
    from mapstore.stages import georegister

    day2 = small_world / "day2"
    turns = {}
    for name, gpx in (("plain", day2 / "track.gpx"), ("turned", _turned_gpx(day2 / "track.gpx", tmp_path / "t.gpx",
                                                                            3.0))):
        with Store.open(copy_store(with_day2, tmp_path / name), write=True) as s:
            ingest.run(s, day2 / "video.mp4", name, "v3", gps=gpx)
            turns[name] = georegister.run(s, [name])["correction_heading_deg"]
    # beside what day 2's own GPS turns it, the turned drive turns it by half of 3 degrees (the heading is
    # clockwise from north, the turn counter-clockwise)
    assert -2.2 < turns["turned"] - turns["plain"] < -0.9, turns


def test_the_similarity_weighs_each_drive_the_same_and_drops_bad_registrations():
    from mapstore.stages.georegister import fit_similarity

    rng = np.random.default_rng(0)
    a, s = np.radians(0.5), 1.004
    A = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, s]])
    t = np.array([1.0, -0.5, 0.3])

    def drive(n, bias):
        X = np.column_stack([np.linspace(-150, 150, n), rng.normal(0, 3, n), rng.normal(0, 0.2, n)])
        return X, X @ A.T + t + bias + rng.normal(0, 0.1, (n, 3))

    # a long drive 1 m east, a short one 1 m west: each counts once, so their biases cancel
    long_, short = drive(200, [1.0, 0, 0]), drive(20, [-1.0, 0, 0])
    X, G = long_
    G[:5] += [40.0, 0, 0]                    # five frames registered far off
    A1, t1, kept = fit_similarity({"long": (X, G), "short": short})
    assert kept == 215
    assert np.allclose(A1, A, atol=5e-4) and np.allclose(t1, t, atol=0.15), (A1, t1)
