"""The geometric layer: a real pycolmap reconstruction of a synthetic drive, geo-registered."""

import json
import sqlite3

import numpy as np
import pandas as pd
import pycolmap
import pytest

from mapstore.errors import GpsMisfit, StageFailed
from mapstore.evaluation import geometric as eval_geometric
from mapstore.geometry import chunks, sfm
from mapstore.stages import ingest
from mapstore.stages import reconstruct as reconstruct_mod
from mapstore.stages.reconstruct import ReconstructOptions as Options
from mapstore.store import blobs
from mapstore.store.colmap import load_model
from mapstore.store.store import Store


def test_reconstruction_registers_and_georegisters(reconstructed, small_world):
    path, r = reconstructed
    assert r["frames_registered"] >= 0.95 * r["frames_total"]
    assert r["mean_reprojection_error_px"] < 1.0
    # the demo fixture asks for octave 0 (conftest.demo_run); 1200 features are sift_settings' choice for
    # these 640x360 frames (the default octave there, -1: tests/test_calibration.py)
    assert (r["sift_first_octave"], r["sift_max_features"]) == (0, 1200)
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    f = r["focal"]["day1"]
    assert f["method"].startswith("field-of-view sweep")
    assert abs(f["refined_focal_px"] - true_f) / true_f < 0.03, (f, true_f)
    g = r["georegistration"]
    assert g["residual_median_m"] < 3.0 and g["residual_p90_m"] < 5.0
    assert r["truth"]["matched"] == r["frames_registered"]
    assert r["truth"]["position_error_median_m"] < 3.0  # 1.5 m GPS noise plus a 1.5 m slow bias
    cam = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]
    assert abs(g["mount_pitch_deg"]["day1"] - cam["mount_pitch_deg"]) < 1.0, g


def test_geometric_layer_in_the_store(reconstructed):
    path, r = reconstructed
    with Store.open(path) as s:
        assert [v["command"] for v in s.versions()] == ["init", "ingest", "ingest", "reconstruct"]   # the demo's order
        cams = s.read("geometric_cameras")
        pts = s.read("geometric_points")
        assert len(cams) == r["frames_registered"] and len(pts) == r["points"]
        assert cams["frame_time"].str.endswith("Z").all() and (cams["drive"] == "day1").all()
        assert cams.geometry.has_z.all() and pts.geometry.has_z.all()
        # the points lie around the cameras (a street, not a junk model)
        assert (pts.geometry.y.between(cams.geometry.y.min() - 0.001, cams.geometry.y.max() + 0.001)).mean() > 0.9
        refs = s.read("reference_features")
        assert len(refs) == len(cams)
        kp = blobs.npy_load(refs["keypoints"].iloc[0])
        desc = blobs.npy_load(refs["descriptors"].iloc[0])
        ids = blobs.npy_load(refs["point3d_ids"].iloc[0])
        assert kp.shape[1] == 2 and desc.shape == (len(kp), 128) and desc.dtype == np.uint8 and len(ids) == len(kp)
        assert set(ids) <= set(pts["feature_id"])
        model = s.read("geometric_models")
        assert len(model) == 1 and json.loads(model["drives"].iloc[0]) == ["day1"]
    con = sqlite3.connect(path)
    assert con.execute("SELECT count(*) FROM rtree_geometric_points_geom").fetchone()[0] == len(pts)


def test_picture_of_the_geometric_layer(reconstructed, small_world, tmp_path):
    from PIL import Image

    from mapstore.outputs.plots import plot_geometric

    path, _ = reconstructed
    with Store.open(path) as s:
        plot_geometric(s, tmp_path / "g.png", truth_dir=small_world)
    img = np.asarray(Image.open(tmp_path / "g.png").convert("RGB")).astype(int)
    assert img.shape[0] > 500
    # the reconstructed cameras' line and the frames' GPS dots, in their colours, drawn along the street
    # (the legend alone is a few dozen pixels of each), which the axes frame
    for colour, least in (((31, 87, 180), 800), ((255, 127, 14), 500)):
        ys, xs = np.nonzero(np.abs(img - np.array(colour)).sum(axis=2) < 40)
        assert len(xs) > least, (colour, len(xs))
        assert np.ptp(xs) > 0.2 * img.shape[1] and np.ptp(ys) > 0.3 * img.shape[0], colour


def test_export_colmap_model(reconstructed, tmp_path, run_cli):
    path, r = reconstructed
    res = run_cli("export-colmap", path, tmp_path / "txt")
    assert res.exit_code == 0, res.output
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in (tmp_path / "txt").iterdir()}
    back = pycolmap.Reconstruction(str(tmp_path / "txt"))
    assert back.num_reg_images() == r["frames_registered"] and back.num_points3D() == r["points"]
    # the exported model is in the local ENU frame: cameras a metre or two above the ground plane of the GPS
    with Store.open(path) as s:
        cams = s.read("geometric_cameras")
    c = np.array([im.projection_center() for im in back.images.values()])
    assert np.allclose(np.sort(c[:, 0]), np.sort(cams["local_x"].to_numpy()), atol=1e-6)


# The tests of matching and mapping below extract at SIFT's octave 0: the default for these 640x360 frames
# (octave -1, the frame upsampled) costs about 3x the time and is what the wide-lens calibration test and the
# GoPro test (848x480) run (sfm.sift_settings).


def test_a_video_that_says_its_focal_length_is_reconstructed_from_it(small_world, tmp_path):
    """A phone or dashcam video whose metadata gives the 35 mm equivalent focal length (written here with
    ExifTool, as a camera writes it: whole millimetres): ingest keeps it, and reconstruct starts from it
    instead of searching (issue 44); a value no lens has is no prior."""
    import math
    import shutil
    import subprocess

    from mapstore.io import lens as lens_io

    if lens_io.exiftool() is None:
        pytest.skip("ExifTool is not installed (make system-deps)")
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    assert lens_io.focal_px_of_35mm(50, 36, 24) == pytest.approx(50)   # the definition: a full frame's diagonal
    f35 = round(true_f * math.hypot(36, 24) / math.hypot(640, 360))
    video = tmp_path / "phone.mp4"
    shutil.copy(small_world / "day1" / "video.mp4", video)
    subprocess.run(["exiftool", f"-XMP-exif:FocalLengthIn35mmFormat={f35}", "-XMP-tiff:Model=Dash 1",
                    "-overwrite_original", str(video)], check=True, capture_output=True)
    s = Store.create(tmp_path / "m.gpkg")
    rep = ingest.run(s, video, "day1", "v1", gps=small_world / "day1" / "track.nmea", fps=5)
    prior = lens_io.focal_px_of_35mm(f35, 640, 360)
    assert rep["lens"]["focal_px"] == pytest.approx(prior, abs=0.01) and abs(prior / true_f - 1) < 0.02
    row = s.rows("drives")[0]
    assert row["focal_px"] == rep["lens"]["focal_px"]
    assert row["focal_source"] == f"FocalLengthIn35mmFormat {f35} mm, Dash 1"
    r = reconstruct_mod.run(s, ["day1"], Options(first_octave=0))
    f = r["focal"]["day1"]
    assert f["method"] == f"the video's metadata (FocalLengthIn35mmFormat {f35} mm, Dash 1)" and f["given"], f
    assert f["refined_focal_px"] == pytest.approx(row["focal_px"], rel=1e-6)   # held, as an EXIF focal is
    assert r["frames_registered"] >= 0.9 * r["frames_total"]
    subprocess.run(["exiftool", "-XMP-exif:FocalLengthIn35mmFormat=2000", "-overwrite_original", str(video)],
                   check=True, capture_output=True)
    assert lens_io.read_lens(video, 640, 360) is None
    assert lens_io.read_lens(small_world / "day1" / "video.mp4", 640, 360) is None   # the renderer says nothing


def test_spatial_matching_with_a_focal_hint(small_world, tmp_path):
    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, small_world / "day1" / "video.mp4", "day1", "v1", gps=small_world / "day1" / "track.nmea", fps=5)
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    # a given focal is the camera's: held where it was given, even 5 % off the truth (issue 15)
    r = reconstruct_mod.run(s, ["day1"], Options(matching="spatial", focal_px=true_f * 1.05, first_octave=0))
    assert r["focal"]["day1"]["method"] == "hint (--focal-px)"
    assert r["frames_registered"] >= 0.9 * r["frames_total"]
    assert r["focal_fixed"] and r["focal"]["day1"]["refined_focal_px"] == pytest.approx(true_f * 1.05, rel=1e-6)
    assert s.versions()[-1]["params"]["refine_focal"] is False
    # the octave asked for is the one used, and the version records what SIFT ran with
    assert (r["sift_first_octave"], r["sift_max_features"]) == (0, 1200)
    assert {k: s.versions()[-1]["params"][k] for k in ("first_octave", "max_features")} == dict(
        first_octave=0, max_features=1200)
    s.close()


def test_bad_inputs(small_world, tmp_path, run_cli):
    p = tmp_path / "m.gpkg"
    run_cli("init", p)
    r = run_cli("reconstruct", p, "--drive", "nope", "-q")
    assert r.exit_code == 8 and "no drive nope in m.gpkg (drives: none); ingest it first" in r.output
    with Store.open(p, write=True) as s:
        ingest.run(s, small_world / "day1" / "video.mp4", "short", "v1", gps=small_world / "day1" / "track.gpx",
                   fps=0.25)
    r = run_cli("reconstruct", p, "--drive", "short", "-q")
    assert r.exit_code == 9 and "too few to reconstruct" in r.output
    r = run_cli("reconstruct", p, "--drive", "short", "--matching", "vocabtree", "-q")
    assert r.exit_code == 8 and "needs a vocabulary tree" in r.output   # refused before any work
    r = run_cli("reconstruct", p, "--drive", "short", "--chunk-frames", "10", "-q")
    assert r.exit_code == 8 and "--chunk-frames must be 0 (never chunk) or at least 50" in r.output
    with Store.open(p) as s:
        assert s.head() == 1 and s.count("geometric_cameras") == 0


def test_frames_that_do_not_overlap(tmp_path):
    import cv2

    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(12):
        cv2.imwrite(str(folder / f"{i:03d}.jpg"), (rng.random((240, 320, 3)) * 255).astype(np.uint8))
    track = tmp_path / "t.csv"
    fixes = "".join(f"2024-05-01T08:00:{i:02d}Z,52.5,{13.4 + i * 1e-4}\n" for i in range(20))
    track.write_text("time,lat,lon\n" + fixes)
    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, folder, "noise", "v", gps=track, start_time="2024-05-01T08:00:00Z", fps=1)
    # matching shows it: the frames, not the focal search, are to blame
    with pytest.raises(StageFailed, match=r"the focal search found no focal length for drive noise: .* only \d+ "
                                          r"of the 12 frames match a neighbour .* do not overlap"):
        reconstruct_mod.run(s, ["noise"])
    assert s.head() == 1
    s.close()


def test_two_drives_with_different_cameras_into_one_model(small_world, tmp_path):
    s = Store.create(tmp_path / "m.gpkg")
    for day in (1, 2):
        ingest.run(s, small_world / f"day{day}" / "video.mp4", f"day{day}", f"v{day}",
                   gps=small_world / f"day{day}" / "track.gpx", fps=5)
    world = json.loads((small_world / "world.json").read_text())
    r = reconstruct_mod.run(s, ["day1", "day2"], Options(matching="custom", first_octave=0))
    r["truth"] = eval_geometric.cameras(s, small_world)
    assert r["frames_registered"] >= 0.9 * r["frames_total"]
    for day in (1, 2):
        true_f = world["cameras"][f"day{day}"]["fx"]
        assert abs(r["focal"][f"day{day}"]["refined_focal_px"] - true_f) / true_f < 0.05
    cams = s.read("geometric_cameras")
    assert set(cams["drive"]) == {"day1", "day2"} and cams.groupby("drive")["focal_px"].nunique().max() == 1
    assert r["truth"]["position_error_median_m"] < 3.0
    s.close()


def test_global_mapper(small_world, tmp_path):
    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, small_world / "day1" / "video.mp4", "day1", "v1", gps=small_world / "day1" / "track.gpx", fps=5)
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    r = reconstruct_mod.run(s, ["day1"], Options(mapper="global", focal_px=true_f, first_octave=0))
    r["truth"] = eval_geometric.cameras(s, small_world)
    assert r["mapper"] == "global" and r["frames_registered"] >= 0.9 * r["frames_total"]
    assert r["mean_reprojection_error_px"] < 1.0 and r["truth"]["position_error_median_m"] < 3.0
    s.close()


def test_chunk_ranges_cover_the_drive_with_overlap():
    from mapstore.geometry.chunks import chunk_ranges

    assert chunk_ranges(900, 300, 60) == [(0, 900)]   # up to 3 chunks: one run
    assert chunk_ranges(1000, 0, 60) == [(0, 1000)]   # 0: never chunk
    for n in (901, 1678, 2000, 2001):
        r = chunk_ranges(n, 300, 60)
        assert r[0][0] == 0 and r[-1][1] == n and all(b - a == 300 for a, b in r)
        assert all(r[k + 1][0] <= r[k][1] - 60 for k in range(len(r) - 1))   # consecutive chunks share >= 60
        assert len(r) == -(-(n - 60) // 240)


def test_a_drive_mapped_in_chunks_is_one_consistent_model(small_world, tmp_path):
    """Overlapping chunks of the small world's drive (50 frames each, the smallest allowed), each
    geo-registered, merged: one model as good as a single mapping run's, every keypoint observing at
    most one point."""
    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, small_world / "day1" / "video.mp4", "day1", "v1", gps=small_world / "day1" / "track.gpx")
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    r = reconstruct_mod.run(s, ["day1"], Options(focal_px=true_f, chunk_frames=50, first_octave=0))
    r["truth"] = eval_geometric.cameras(s, small_world)
    assert len(r["chunks"]) >= 2 and not any("failed" in c for c in r["chunks"]), r["chunks"]
    assert all(c["shared"] >= 8 for c in r["chunks"][1:]), r["chunks"]
    assert r["frames_registered"] >= 0.95 * r["frames_total"]
    # every frame a chunk added is in the model, but those reconstruct then left out far from their GPS (a
    # mapping run is a draw of COLMAP's threads: a busy machine can place a stretch wrong)
    dropped = r.get("off_gps_dropped", {}).get("frames", 0)
    assert sum(c["added"] for c in r["chunks"]) == r["frames_registered"] + dropped
    assert r["mean_reprojection_error_px"] < 1.0
    assert r["georegistration"]["residual_median_m"] < 3.0
    assert r["truth"]["position_error_median_m"] < 3.0, r["truth"]
    assert r["focal"]["day1"]["refined_focal_px"] == pytest.approx(true_f, rel=1e-6)

    from mapstore.store.colmap import load_model

    rec, _, _ = load_model(s)
    assert rec.num_reg_images() == r["frames_registered"] and rec.num_cameras() == 1
    for pid, p in rec.points3D.items():
        assert p.track.length() >= 2 or len({e.image_id for e in p.track.elements}) == 1
        for e in p.track.elements:
            assert rec.image(e.image_id).point2D(e.point2D_idx).point3D_id == pid
    seen = [(i, k) for i, im in rec.images.items() for k, p in enumerate(im.points2D) if p.has_point3D()]
    assert len(seen) == sum(p.track.length() for p in rec.points3D.values())
    s.close()


def test_a_split_drive_is_merged_with_each_part_on_its_gps(small_world, tmp_path):
    """The two halves of a drive mapped as two models (as a drive the mapper splits): the second,
    geo-registered on its own GPS, joins the first, and the residual is over both."""
    from mapstore.geo import LocalFrame, lon_lat_h
    from mapstore.geometry import focal
    from mapstore.io import frames as frames_mod

    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, small_world / "day1" / "video.mp4", "day1", "v1", gps=small_world / "day1" / "track.gpx")
    frames = sfm.keyframes(frames_mod.read(s, ["day1"]), 1.0, every_turn_frame=True)   # as reconstruct: small frames
    lon, lat, h = lon_lat_h(frames.geometry)
    enu = np.column_stack(LocalFrame(float(np.mean(lon)), float(np.mean(lat)), float(np.mean(h))).to_local(lon, lat, h))
    db = tmp_path / "database.db"
    sfm.extract(db, s.root, frames["image"], "SIMPLE_RADIAL", 4096, None)
    sfm.match_pairs(db, "sequential", frames, enu, tmp_path)
    true_f = json.loads((small_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    focal.set_focal(db, 1, true_f, prior=True)
    names = list(frames["image"])
    half = len(names) // 2
    job = sfm.MappingJob(db, s.root, refine_focal=False)
    first, second = (sfm.mapping_models(job, tmp_path / tag, half, names=part)[0]
                     for tag, part in (("a", names[:half]), ("b", names[half:])))
    by_name = {n: i for i, n in enumerate(names)}
    imgs = [im for im in first.images.values() if im.has_pose]
    geo = sfm.georegister_model(first, imgs, enu[[by_name[im.name] for im in imgs]])
    n1, n2 = first.num_reg_images(), second.num_reg_images()
    report = {}
    left, geo2 = chunks.merge_split(first, [(n2, second)], frames, enu, geo, report)
    assert left == [] and report["split_models_merged"] == [n2]
    assert first.num_reg_images() == n1 + n2 >= 0.9 * len(names)
    assert geo2[1]["residual_median_m"] < 3.0 and "merged" in geo2[1]["method"]
    # a part with a camera of its own (a focal refined apart) is left out, not merged into wrong poses
    third = sfm.mapping_models(job, tmp_path / "c", half, names=names[half:])[0]
    cam = third.cameras[1]
    cam.params = np.array(cam.params) * np.array([1.05, 1, 1, 1])
    third.cameras[1] = cam   # the mapping gives a copy: set it back
    left, _ = chunks.merge_split(first, [(third.num_reg_images(), third)], frames, enu, geo2, {})
    assert left == [third.num_reg_images()] and first.num_reg_images() == n1 + n2
    s.close()


def test_a_bent_stretch_is_off_the_fit_and_a_phones_gps_noise_is_not():
    _residuals = sfm.residuals

    class Image:
        def __init__(self, c):
            self.c = c

        def projection_center(self):
            return self.c

    rng = np.random.default_rng(0)
    gps = np.column_stack([np.zeros(300), np.arange(300.0), np.zeros(300)])
    noisy = gps + rng.normal(0, 1.2, gps.shape)
    bent = noisy.copy()
    bent[220:, 0] += np.linspace(13, 30, 80)      # the last 80 frames swung 13-30 m off, as a fresh world's were
    assert _residuals([Image(c) for c in bent], gps)["aligned"] == 220
    # a phone's EXIF GPS of 10 m accuracy: far frames, but none five medians off
    phone = gps + rng.normal(0, 3.0, gps.shape)
    assert _residuals([Image(c) for c in phone], gps)["aligned"] == 300


def test_a_focal_moved_far_by_bundle_adjustment_turns_the_burden_onto_the_refined_model(reconstructed):
    with Store.open(reconstructed[0]) as s:
        rec, _, _ = load_model(s)
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    frames = pd.DataFrame(dict(image=names, drive="day1"))
    by_name = {n: i for i, n in enumerate(names)}
    f = float(next(iter(rec.cameras.values())).mean_focal_length())
    far = reconstruct_mod._far_drifts
    # an estimate of 2 % uncertainty: a model 5 % away refined it; one 12 % away left it (FAR_DRIFT times 2 %)
    assert far(rec, frames, by_name, {"day1": dict(focal_px=f / 1.05, uncertainty=0.02)}) == []
    assert [d for d, _ in far(rec, frames, by_name, {"day1": dict(focal_px=f / 1.12, uncertainty=0.02)})] == ["day1"]
    assert far(rec, frames, by_name, {"day1": dict(focal_px=f / 1.12, uncertainty=0.05)}) == []
    wins = reconstruct_mod._fixed_wins
    # near: the refined model stays unless the fixed one fits the GPS clearly better
    assert not wins(86, 1.83, 86, 1.93, far=False) and wins(86, 1.83, 86, 1.70, far=False)
    # far: the fixed one stays unless it fits clearly worse, or lost a fifth of the frames
    assert wins(86, 1.83, 86, 1.90, far=True) and not wins(86, 1.83, 86, 2.10, far=True)
    assert not wins(86, 1.83, 60, 1.50, far=True)


def test_frames_off_their_gps_are_taken_out_of_the_model_with_the_points_they_saw(reconstructed):
    with Store.open(reconstructed[0]) as s:
        rec, _, _ = load_model(s)
    imgs = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    by_name = {im.name: k for k, im in enumerate(imgs)}
    enu = np.array([im.projection_center() for im in imgs])
    # GPS where the model has its frames: nothing is off
    assert chunks.drop_off_gps(rec, enu.copy(), by_name) == (0, 0)
    # a stretch of 8 frames the GPS puts 20 m from where the model has them (as seed 519's were)
    enu[40:48, 0] += 20.0
    bad = {im.image_id for im in imgs[40:48]}
    touched = {pid for pid, p in rec.points3D.items() if any(e.image_id in bad for e in p.track.elements)}
    n_points, n_frames = rec.num_points3D(), rec.num_reg_images()
    assert chunks.drop_off_gps(rec, enu, by_name) == (8, len(touched)) and touched
    assert rec.num_reg_images() == n_frames - 8 and rec.num_points3D() == n_points - len(touched)
    assert not any(rec.images[i].has_pose for i in bad)
    assert not any(e.image_id in bad for p in rec.points3D.values() for e in p.track.elements)


def test_a_model_its_gps_cannot_align_is_the_tracks_fault_not_the_baseline(reconstructed):
    with Store.open(reconstructed[0]) as s:
        rec, _, _ = load_model(s)
    imgs = [im for im in rec.images.values() if im.has_pose]
    scattered = np.random.default_rng(0).uniform(-300, 300, (len(imgs), 3))   # a track of some other place
    with pytest.raises(GpsMisfit, match="GPS is too noisy") as e:
        sfm.georegister_model(rec, imgs, scattered)
    # a StageFailed, so the exit code is the stage's; reconstruct adds no key-frame hint to it
    assert isinstance(e.value, StageFailed) and "--min-baseline-m" not in str(e.value)
    raised = reconstruct_mod._mapping_failure(e.value, 14, 104, 1.0)
    assert raised is e.value and "--min-baseline-m" not in str(raised)
    # a mapping that built no model, from the same few key frames, is told of the baseline
    failed = reconstruct_mod._mapping_failure(StageFailed("no model could be built"), 14, 104, 1.0)
    assert str(failed).startswith("no model could be built; only 14 of the 104 frames")


def test_a_short_clip_that_does_not_map_is_told_of_the_baseline():
    # the GoPro's 11 m walk: 14 key frames of 104 at the default 1 m, which one mapping run in several fails on
    hint = reconstruct_mod._baseline_hint(14, 104, 1.0)
    assert "14 of the 104 frames" in hint and "--min-baseline-m" in hint
    # every frame a key frame, or a drive long enough: nothing to suggest
    assert reconstruct_mod._baseline_hint(12, 12, 1.0) == ""
    assert reconstruct_mod._baseline_hint(300, 3000, 1.0) == ""


def _matches_db(path, frames, pairs):
    """COLMAP's database as far as matched_frames reads it: its images, and verified pairs of frames with
    their inlier counts (COLMAP's pair id: image_id1 * 2147483647 + image_id2)."""
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT)")
    con.execute("CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY, rows INTEGER)")
    con.executemany("INSERT INTO images VALUES (?, ?)", [(i, f"{i:06d}.jpg") for i in range(1, frames + 1)])
    con.executemany("INSERT INTO two_view_geometries VALUES (?, ?)",
                    [(a * 2147483647 + b, n) for a, b, n in pairs])
    con.commit()
    con.close()
    return path


def test_a_mapping_that_fails_on_matched_frames_names_the_focal_not_the_frames(tmp_path):
    """Frames that match their neighbours and still give no model: the message names the focal the
    mapping had, how it was found, and --focal-px; it never blames overlap or texture."""
    chain = _matches_db(tmp_path / "chain.db", 10, [(i, i + 1, 200) for i in range(1, 10)])
    assert sfm.matched_frames(chain) == (10, 10)
    e = sfm.no_model(chain)
    assert e.frames_match and "though 10 of the 10 frames match their neighbours" in str(e)
    estimated = {"day1": dict(method="field-of-view sweep on 40 frames around the drive's sharpest turn",
                              focal_px=1108.5, width=1280, given=False)}
    msg = str(reconstruct_mod._mapping_failure(e, 257, 257, 1.0, estimated))
    assert "the focal length is the likely cause" in msg and "which the focal search estimated" in msg
    assert "1108 px (a 60-degree field of view)" in msg and "--focal-px" in msg
    assert "overlap or have too little texture" not in msg and "do not overlap" not in msg
    given = {"day1": dict(method="hint (--focal-px)", focal_px=900.0, width=1280, given=True)}
    assert "mapped with 900 px (a 71-degree field of view) from its hint (--focal-px): check it" in str(
        reconstruct_mod._mapping_failure(e, 257, 257, 1.0, given))
    # frames that match too little (a few pairs, or too few inliers): the frames are to blame after all
    sparse = _matches_db(tmp_path / "sparse.db", 10, [(1, 2, 200), (3, 4, 9), (5, 6, 14)])
    assert sfm.matched_frames(sparse) == (2, 10)
    e = sfm.no_model(sparse)
    assert not e.frames_match and "only 2 of the 10 frames match a neighbour" in str(e)
    assert "do not overlap or have too little texture" in str(reconstruct_mod._mapping_failure(e, 257, 257, 1.0,
                                                                                               estimated))


def test_a_mapping_beside_the_caller_gives_its_result_its_error_or_stops_when_cancelled():
    import threading

    assert reconstruct_mod.Beside(lambda progress: 42).result() == 42
    with pytest.raises(StageFailed, match="no model"):
        reconstruct_mod.Beside(lambda progress: (_ for _ in ()).throw(StageFailed("no model"))).result()
    started, ticks = threading.Event(), []

    def mapping(progress):   # a mapper that would register frames for ever, calling progress after each
        started.set()
        while True:
            progress("map", len(ticks), 10)
            ticks.append(1)

    b = reconstruct_mod.Beside(mapping)
    started.wait()
    b.cancel()   # returns once the run has stopped
    with pytest.raises(reconstruct_mod._Cancelled):
        b.result()


def test_a_database_copy_for_another_mapper_holds_what_is_still_in_the_write_ahead_log(tmp_path):
    con = sqlite3.connect(tmp_path / "database.db")
    con.execute("PRAGMA journal_mode=WAL")   # COLMAP's mode
    con.execute("CREATE TABLE cameras (camera_id INTEGER, focal REAL)")
    con.execute("INSERT INTO cameras VALUES (1, 877.0)")
    con.commit()   # still in database.db-wal while this connection is open
    assert (tmp_path / "database.db-wal").stat().st_size > 0
    copy = sfm.copy_database(tmp_path / "database.db", tmp_path / "copy.db")
    assert sqlite3.connect(copy).execute("SELECT * FROM cameras").fetchall() == [(1, 877.0)]
    con.close()


def _corner_drive(step_m=0.8, radius_m=15.0, straight_m=60.0, fps=10):
    """Frames of a drive along a straight, a 90-degree corner and a straight, ``step_m`` apart."""
    import geopandas as gpd

    from mapstore.geo import LocalFrame

    pts = [(0.0, y) for y in np.arange(0.0, straight_m, step_m)]
    for a in np.arange(0.0, np.pi / 2, step_m / radius_m):
        pts.append((radius_m - radius_m * np.cos(a), straight_m + radius_m * np.sin(a)))
    pts += [(radius_m + x, straight_m + radius_m) for x in np.arange(0.0, straight_m, step_m)]
    e, n = np.array(pts).T
    lon, lat, _ = LocalFrame(13.4, 52.5).to_wgs84(e, n, np.zeros_like(e))
    t0 = np.datetime64("2026-05-04T13:31:00.000")
    times = [str(t0 + np.timedelta64(int(k * 1000 / fps), "ms")) + "Z" for k in range(len(e))]
    return gpd.GeoDataFrame(dict(drive="d", image=[f"{k:06d}.jpg" for k in range(len(e))], time=times),
                            geometry=gpd.points_from_xy(lon, lat), crs="EPSG:4326"), np.array(pts)


def test_key_frames_in_a_turn_are_a_few_degrees_apart_and_small_frames_keep_every_one():
    frames, enu = _corner_drive()
    few = sfm.keyframes(frames, 1.0)
    every = sfm.keyframes(frames, 1.0, every_turn_frame=True)
    assert len(few) < len(every) < len(frames)
    idx = few["image"].str[:6].astype(int).to_numpy()
    # on the straights a key frame a metre or more on; in the corner at most the turn's few degrees apart
    d = np.diff(idx)
    assert d.max() <= 2
    heading = np.degrees(np.unwrap(np.arctan2(*np.diff(enu[idx], axis=0).T[::-1])))
    assert np.abs(np.diff(heading)).max() <= sfm.KEY_TURN_DEG + 3
    # every frame of the corner and near it stays a key frame of small frames
    corner = slice(int(60 / 0.8), int(60 / 0.8) + int(np.pi / 2 * 15 / 0.8))
    assert set(frames["image"][corner]) <= set(every["image"])


def test_the_same_frames_give_the_same_matches(small_world, tmp_path):
    """Matching (its CPU matcher on one thread, its geometric verification seeded) is a function of the
    frames: run twice on a drive's frames, every pair has the same matches and the same inliers. On two
    threads COLMAP's matcher gave a few pairs of such a drive other matches from run to run."""
    import cv2

    from mapstore.perception.datasets import video_frames

    root = tmp_path / "frames"
    root.mkdir()
    names = []
    for i, img in video_frames(small_world / "day1" / "video.mp4"):
        if i % 2 == 0 and len(names) < 80:
            names.append(f"{i:05d}.jpg")
            cv2.imwrite(str(root / names[-1]), img)

    def matched(tag):
        db = tmp_path / f"{tag}.db"
        sfm.extract(db, root, names, "SIMPLE_RADIAL", 1200, None, -1)
        sfm.match_pairs(db, "sequential", pd.DataFrame(dict(image=names)), None, tmp_path)
        con = sqlite3.connect(db)
        try:
            name = dict(con.execute("SELECT image_id, name FROM images"))
            out = {}
            queries = {"matches": "SELECT pair_id, data FROM matches",
                       "two_view_geometries": "SELECT pair_id, data FROM two_view_geometries"}
            for table, query in queries.items():
                for pair, blob in con.execute(query):
                    a, b = divmod(pair, 2147483647)
                    m = np.frombuffer(blob or b"", np.uint32).reshape(-1, 2)
                    if name[a] > name[b]:   # the same pair whichever image COLMAP numbered first
                        a, b, m = b, a, m[:, ::-1]
                    out[table, name[a], name[b]] = sorted(map(tuple, m.tolist()))
            return out
        finally:
            con.close()

    first, second = matched("a"), matched("b")
    assert len(first) > 100 and first.keys() == second.keys()
    assert [k for k in first if first[k] != second[k]] == []
