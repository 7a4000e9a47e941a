"""Cameras and streets the pipeline was not tuned to (issue 15): distorted synthetic lenses, a street with
gentle bends and no corner, headings from a noisy GPS track, and a given focal that stays given."""

import json
import math

import geopandas as gpd
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.geo import LocalFrame
from mapstore.geometry.focal import _shifted, _sweep_windows, track_headings
from mapstore.geometry.sfm import VIDEO_SIFT_PX, sift_image_size, sift_settings, travel_downs
from mapstore.stages import ingest
from mapstore.store.store import Store
from mapstore.synth.lens import Lens, distort, focal_for_fov
from mapstore.synth.scene import GENTLE_MAX_TURN_DEG, GENTLE_SPAN_M, gentle_polyline
from mapstore.synth.world import synth


def test_a_distorted_lens_maps_each_pixel_to_the_ray_it_sees():
    w, h = 320, 180
    f = focal_for_fov(w, 110)
    assert math.degrees(2 * math.atan(w / 2 / f)) == pytest.approx(110)
    K = np.array([[f, 0, 160.3], [0, f, 89.6], [0, 0, 1.0]])
    lens = Lens(K, w, h, k1=-0.04, k2=0.002)
    # a canvas pixel the map reads for frame pixel (u, v) is the pinhole image of the ray that the
    # distorted camera sees at (u, v): projecting that ray through the lens gives (u, v) back
    for u, v in [(0, 0), (319, 179), (160, 90), (40, 150)]:
        cx, cy = lens.map_x[v, u], lens.map_y[v, u]
        ray = np.array([[(cx - lens.canvas_K[0, 2]) / f, (cy - lens.canvas_K[1, 2]) / f, 1.0]])
        assert lens.project(ray)[0] == pytest.approx([u, v], abs=0.05)
    # barrel: the canvas is wider than the frame, and the corner ray is further out than a pinhole's
    assert lens.canvas_size[0] > w
    assert np.allclose(distort(np.array([[0.0, 0.0]]), -0.04, 0.002), 0)
    with pytest.raises(BadInput, match="folds the image over"):
        Lens(K, w, h, k1=-0.4)
    with pytest.raises(BadInput, match="out of range"):
        focal_for_fov(w, 170)


def test_the_gentle_street_has_no_corner():
    xy, s = gentle_polyline(np.random.default_rng(3), 400.0)
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    span = int(GENTLE_SPAN_M / (s[1] - s[0]))
    turns = np.degrees(np.abs(heading[span:] - heading[:-span]))
    assert turns.max() <= GENTLE_MAX_TURN_DEG
    assert turns.max() > 10  # bends, not a straight line


def _track(xy, noise_m, seed=0):
    rng = np.random.default_rng(seed)
    frame = LocalFrame(13.4, 52.5, 0.0)
    noisy = xy + rng.normal(0, noise_m, xy.shape)
    lon, lat, _ = frame.to_wgs84(noisy[:, 0], noisy[:, 1], 0.0)
    return gpd.GeoDataFrame(dict(image=[f"f{i:04d}.jpg" for i in range(len(xy))],
                                 heading_deg=rng.uniform(0, 360, len(xy))),   # a course that says nothing
                            geometry=[Point(a, b) for a, b in zip(lon, lat)], crs="EPSG:4326")


def test_turn_windows_come_from_the_track_not_from_a_noisy_course():
    # 200 frames a metre apart: straight north, a 30 degree bend at frames 120-140, straight again
    hd = np.radians(np.concatenate([np.zeros(120), np.linspace(0, 30, 20), np.full(60, 30.0)]))
    xy = np.cumsum(np.stack([np.sin(hd), np.cos(hd)], -1), 0)
    frames = _track(xy, noise_m=2.0)
    headings = track_headings(frames)
    assert abs(math.degrees(headings[180] - headings[60]) - 30) < 8
    first = _sweep_windows(frames, n_windows=3)[0]
    centre = np.mean([int(n[1:5]) for n in first])
    assert 105 <= centre <= 155, centre
    assert track_headings(frames.iloc[:5]) is None   # too short a track to say


def test_small_frames_and_photos_get_the_finer_sift_octave():
    # 640x360 frames at octave 0 biased the 120-degree world's focal by 4 % (sfm.sift_settings)
    assert sift_settings(False, [(640, 360)]) == (-1, 1200)
    assert sift_settings(False, [(1280, 720), (640, 480)]) == (-1, 1200)   # one model, one octave: the finer
    assert sift_settings(False, [(1280, 720)]) == (0, 4096)
    assert sift_settings(False, [(960, 540)]) == (0, 4096)
    assert sift_settings(True, [(640, 480)]) == (-1, 4096)   # photos: as measured on the Lund photos
    assert sift_settings(False, [(None, None)]) == (0, 4096)   # a drive of unknown size keeps the fast default
    assert sift_settings(False, [(640, 360)], max_features=3000) == (-1, 3000)   # --max-features is kept
    assert sift_settings(False, [(640, 360)], first_octave=0) == (0, 1200)   # and so is --first-octave
    # small as SIFT sees it: a 1920x1080 drive extracted at 800 px is a small frame, at 1600 px it is not
    assert sift_settings(False, [(1920, 1080)], max_image_size=800) == (-1, 1200)
    assert sift_settings(False, [(1920, 1080)], max_image_size=1600) == (0, 4096)
    # video frames are scaled down to VIDEO_SIFT_PX for SIFT unless told; photos keep their size
    assert sift_image_size(False) == VIDEO_SIFT_PX
    assert sift_image_size(False, 1600) == 1600
    assert sift_image_size(True) is None


@pytest.fixture(scope="session")
def wide_gentle_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("gentle") / "w"
    synth(out, seed=11, length_m=130, days=1, width=640, height=360, fps=10, labels_every=0, route="gentle",
          fov_deg=100, k1=-0.05)
    return out


def test_a_wide_lens_on_a_street_without_a_corner_calibrates_itself(wide_gentle_world, tmp_path, run_cli):
    world = wide_gentle_world
    cam = json.loads((world / "world.json").read_text())["cameras"]["day1"]
    assert cam["model"] == "RADIAL" and cam["k1"] == -0.05
    p = tmp_path / "m.gpkg"
    with Store.create(p) as s:
        ingest.run(s, world / "day1" / "video.mp4", "day1", "v1", gps=world / "day1" / "track.gpx")
    r = run_cli("reconstruct", p, "--drive", "day1", "--json", "-q", "--truth", world)
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output[r.output.index("{"):])
    # 640x360 frames: SIFT on the frame upsampled, 1200 features, by default (sfm.sift_settings)
    assert (rep["sift_first_octave"], rep["sift_max_features"]) == (-1, 1200)
    f = rep["focal"]["day1"]
    # a barrel lens seen as a pinhole looks narrower: the auto camera model takes RADIAL and finds k1
    assert f["method"].startswith("field-of-view sweep") and f["camera_model"] == "RADIAL", f
    # k1 and k2 trade against each other, so k1 is asked within a band, not at the truth
    assert rep["distortion_refined"] and -0.07 < f["params"][3] < -0.03, f["params"]
    # the battery (bench/calibration.py) asks 3 % of its longer worlds; this short world spreads more from run
    # to run (COLMAP's threads), and a refinement that runs away is caught by reconstruct's FAR_DRIFT rule
    assert abs(f["refined_focal_px"] - cam["fx"]) / cam["fx"] < 0.08, (f, cam["fx"])
    assert rep["frames_registered"] >= 0.85 * rep["frames_total"]
    assert rep["truth"]["position_error_median_m"] < 2.5
    assert rep["focal_check"]["kept"] in ("fixed", "refined")
    # levelled by the way the car moves: the camera's pitch on its mount found, not left in as a slope
    assert abs(rep["georegistration"]["mount_pitch_deg"]["day1"] - cam["mount_pitch_deg"]) < 1.0, rep["georegistration"]
    # a given focal is held fixed: tests/test_reconstruct.py and the battery test that; mapping this wide
    # short world with the focal fixed is not reliable enough to ask here


def test_shifted_windows_stay_on_the_drive():
    names = [f"f{i}" for i in range(100)]
    left, right = _shifted(names, names[30:70])
    assert left == names[17:57] and right == names[43:83]
    assert _shifted(names, names[:40]) == [names[13:53]]        # nothing before the start
    assert _shifted(names[:40], names[:40]) == []                # the window is the drive


def _dashcam(centres, pitch_deg, yaw_deg=0.0):
    """cam_from_world rotations of cameras looking along the track through ``centres`` (ENU, z up), pitched
    and yawed on their mount; camera axes x right, y down, z forward."""
    out = []
    f = np.gradient(centres, axis=0)
    for d in f:
        h = math.atan2(d[0], d[1]) + math.radians(yaw_deg)
        p = math.radians(pitch_deg) + math.atan2(d[2], math.hypot(d[0], d[1]))
        z = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), math.sin(p)])
        x = np.array([math.cos(h), -math.sin(h), 0.0])
        out.append(np.stack([x, np.cross(z, x), z]))
    return np.array(out)


def test_a_pitched_dashcam_is_levelled_by_the_way_it_travels():
    # a gentle bend on a flat street, every camera 2.5 degrees down and 2 degrees aside on its mount, and a
    # stop of five frames in the middle; the model frame is the street turned and tilted arbitrarily
    a = np.linspace(0, 0.6, 60)
    c = np.column_stack([80 * np.sin(a), 80 * (1 - np.cos(a)), np.zeros_like(a)])
    c = np.vstack([c[:30], np.repeat(c[30:31], 5, 0), c[30:]])
    R = _dashcam(c, -2.5, yaw_deg=2.0)
    names = [f"d/day1/{k:06d}.jpg" for k in range(len(c))]
    turn = Rot.from_rotvec([0.3, -0.2, 1.1]).as_matrix()   # model from world
    downs, pitch = travel_downs(names, R @ turn.T, c @ turn.T)
    assert pitch["d/day1"] == pytest.approx(-2.5, abs=0.05)
    world_down = np.array([0.0, 0.0, -1.0]) @ turn.T
    assert np.degrees(np.arccos(np.clip(downs @ world_down, -1, 1))).max() < 0.1
    # the cameras' own down axes are 2.5 degrees off the vertical: a model levelled by them is tilted
    own = (R @ turn.T)[:, 1, :]
    assert np.degrees(np.arccos(own @ world_down)).min() > 2.4
    # photos, each looking its own way (a sixth of them within 30 degrees of the way the walk goes): no
    # pitch of a mount, the cameras' downs kept
    rng = np.random.default_rng(0)
    Rp = np.array([Rot.from_euler("y", rng.uniform(-180, 180), degrees=True).as_matrix() @ r for r in R])
    downs, pitch = travel_downs(names, Rp, c)
    assert pitch == {} and np.allclose(downs, Rp[:, 1, :])


def test_synthetic_gps_can_be_noisier_and_carry_a_drifting_bias(tmp_path, run_cli):
    """``synth --gps-noise-m --gps-bias-m`` (issue 44's battery): the same world and drive, fixes off the
    true path by white noise plus a bias that holds over tens of seconds."""
    import pyproj

    from mapstore.io.gps import read_track

    args = ["--seed", "3", "--length-m", "400", "--days", "1", "--width", "160", "--height", "90", "--fps", "2",
            "--labels-every", "0", "-q"]
    exact, rough = tmp_path / "exact", tmp_path / "rough"
    assert run_cli("synth", exact, *args, "--gps-noise-m", "0", "--gps-bias-m", "0").exit_code == 0
    r = run_cli("synth", rough, *args, "--gps-noise-m", "3", "--gps-bias-m", "4")
    assert r.exit_code == 0, r.output
    assert (exact / "truth" / "poses_day1.csv").read_bytes() == (rough / "truth" / "poses_day1.csv").read_bytes()
    gps = json.loads((rough / "world.json").read_text())["gps"]
    assert gps == dict(rate_hz=1, noise_m=3.0, bias_m=4.0, vertical_noise_m=2.0)
    a, b = read_track(exact / "day1" / "track.gpx"), read_track(rough / "day1" / "track.gpx")
    assert np.array_equal(a.t, b.t) and len(a) >= 30, len(a)
    az, _, d = pyproj.Geod(ellps="WGS84").inv(a.lon, a.lat, b.lon, b.lat)
    e, n = d * np.sin(np.radians(az)), d * np.cos(np.radians(az))
    assert 1.5 < np.median(d) < 9, np.median(d)
    # a 20-fix mean leaves white noise of 3 m at 0.7 m: what stays is the bias
    k = np.ones(20) / 20
    drift = np.hypot(np.convolve(e, k, "valid"), np.convolve(n, k, "valid"))
    assert drift.max() > 1.5, drift.max()
    r = run_cli("synth", tmp_path / "bad", *args, "--gps-noise-m", "-1")
    assert r.exit_code == 2 and "--gps-noise-m" in r.output
