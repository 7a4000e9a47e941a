"""Ingest of video and image drives with their GPS, and the synthetic world it is measured on."""

import csv
import datetime as dt
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from conftest import REALDATA, mapstore_exe, need, need_realdata

from mapstore.errors import BadInput, StoreExists
from mapstore.geo import distance_m
from mapstore.io import video as video_mod
from mapstore.io.gps import read_exif
from mapstore.stages import ingest
from mapstore.store import gpkg
from mapstore.store.store import Store

DATA = Path(__file__).parent / "data"


def _poses(world, day):
    with open(world / "truth" / f"poses_day{day}.csv") as f:
        return list(csv.DictReader(f))


def test_synth_layout_and_truth(tiny_world):
    w = tiny_world
    for rel in ["day1/video.mp4", "day1/track.gpx", "day1/track.nmea", "day2/video.mp4", "day2/track.gpx",
                "day2/track.nmea", "truth/signs_day1.geojson", "truth/signs_day2.geojson", "truth/changes.geojson",
                "truth/poses_day1.csv", "truth/poses_day2.csv", "world.json"]:
        assert (w / rel).is_file(), rel
    world = json.loads((w / "world.json").read_text())
    assert world["seed"] == 3 and set(world["cameras"]) == {"day1", "day2"}
    assert world["cameras"]["day1"]["fx"] != world["cameras"]["day2"]["fx"]  # intrinsics differ by day
    rows = _poses(w, 1)
    assert list(rows[0]) == ["time", "lat", "lon", "height", "qw", "qx", "qy", "qz"]
    assert len(rows) == world["cameras"]["day1"]["frames"]
    q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    signs = json.loads((w / "truth" / "signs_day1.geojson").read_text())["features"]
    assert len(signs) >= 4 and all(f["properties"]["sign_class"].count("--") >= 2 for f in signs)
    changes = json.loads((w / "truth" / "changes.geojson").read_text())["features"]
    for f in changes:
        p = f["properties"]
        assert p["change_type"] in ("added", "removed", "replaced", "moved")
        if p["change_type"] == "replaced":
            assert p["old_class"] != p["sign_class"]
        if p["change_type"] == "moved":
            g = f["geometry"]["coordinates"]
            assert distance_m(p["from_lon"], p["from_lat"], g[0], g[1]) > world["change_radius_m"]
    # an added or moved-to sign stands clear of every other change, so each event has one reading
    spots = [(f["geometry"]["coordinates"][:2], f["properties"]) for f in changes]
    spots += [((f["properties"]["from_lon"], f["properties"]["from_lat"]), f["properties"]) for f in changes
              if "from_lon" in f["properties"]]
    for (a, pa) in spots:
        if pa["change_type"] != "added":
            continue
        for (b, pb) in spots:
            if pb is not pa:
                assert distance_m(a[0], a[1], b[0], b[1]) > world["change_radius_m"]


@pytest.mark.parametrize("track", ["track.gpx", "track.nmea"])
def test_synth_drive_ingests_with_true_times_and_gps_within_noise(tiny_world, tmp_path, track):
    store = Store.create(tmp_path / "m.gpkg")
    r = ingest.run(store, tiny_world / "day1" / "video.mp4", "day1", "car-1", gps=tiny_world / "day1" / track)
    assert r["start_time_from"] == "container creation time"
    truth = _poses(tiny_world, 1)
    frames = store.read("frames")
    assert r["frames"] == len(frames) == len(truth) and r["dropped"] == 0
    assert list(frames["time"]) == [row["time"] for row in truth]  # the same frame, the same time
    err = distance_m(frames.geometry.x.to_numpy(), frames.geometry.y.to_numpy(),
                     np.array([float(t["lon"]) for t in truth]), np.array([float(t["lat"]) for t in truth]))
    gps = json.loads((tiny_world / "world.json").read_text())["gps"]
    limit = gps["noise_m"] + gps["bias_m"]
    assert np.median(err) < limit and np.percentile(err, 95) < 2.5 * limit, (np.median(err), err.max())
    imgs = sorted((tmp_path / "m_frames" / "day1").iterdir())
    assert len(imgs) == len(frames) and frames["image"].iloc[0] == "m_frames/day1/000000.jpg"
    d = store.read("drives")
    assert d["vehicle"].tolist() == ["car-1"] and d["width"].tolist() == [320]
    store.close()


def test_same_drive_twice_is_refused_unless_replaced(tiny_world, tmp_path):
    store = Store.create(tmp_path / "m.gpkg")
    args = (tiny_world / "day2" / "video.mp4", "d2", "car-2")
    ingest.run(store, *args, gps=tiny_world / "day2" / "track.gpx", fps=5)
    with pytest.raises(StoreExists, match="already in m.gpkg; pass --replace"):
        ingest.run(store, *args, gps=tiny_world / "day2" / "track.gpx")
    n5 = store.count("frames")
    ingest.run(store, *args, gps=tiny_world / "day2" / "track.gpx", fps=10, replace=True)
    assert store.count("frames") == 2 * n5 or abs(store.count("frames") - 2 * n5) <= 1
    assert store.count("drives") == 1 and store.head() == 2
    assert len(list((tmp_path / "m_frames" / "d2").iterdir())) == store.count("frames")
    assert not [p for p in (tmp_path / "m_frames").iterdir() if p.name.startswith(".")]
    store.close()


def test_track_covering_part_or_none_of_the_video(tiny_world, tmp_path):
    store = Store.create(tmp_path / "m.gpkg")
    video = tiny_world / "day1" / "video.mp4"
    n = len(_poses(tiny_world, 1))
    with pytest.raises(BadInput, match="covers none of the .* frames.*--gps-offset"):
        ingest.run(store, video, "d", "v", gps=tiny_world / "day1" / "track.gpx", gps_offset=3600)
    assert store.head() == 0 and not (tmp_path / "m_frames" / "d").exists()
    r = ingest.run(store, video, "d", "v", gps=tiny_world / "day1" / "track.gpx", gps_offset=n / 20)
    assert 0 < r["frames"] < n and r["dropped"] == n - r["frames"]
    assert any("dropped" in w for w in r["warnings"])
    store.close()


def test_cli_bad_inputs_say_what_to_do(tiny_world, tmp_path, run_cli):
    s = tmp_path / "m.gpkg"
    run_cli("init", s)
    (tmp_path / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + os.urandom(2000))
    r = run_cli("ingest", s, tmp_path / "broken.mp4", "--gps", tiny_world / "day1" / "track.gpx", "--drive", "a",
                "--vehicle", "v", "--start-time", "2026-05-04T08:00:00Z", "-q")
    assert r.exit_code == 8 and "broken.mp4: OpenCV cannot open this video" in r.output
    r = run_cli("ingest", s, tiny_world / "day1" / "video.mp4", "--gps", DATA / "phone_export.csv", "--drive", "a",
                "--vehicle", "v", "-q")
    assert r.exit_code == 8 and "covers none of the" in r.output
    (tmp_path / "notes.txt").write_text("just some notes\n")
    r = run_cli("ingest", s, tiny_world / "day1" / "video.mp4", "--gps", tmp_path / "notes.txt", "--drive", "a",
                "--vehicle", "v", "-q")
    assert r.exit_code == 8 and "unknown GPS track format" in r.output
    r = run_cli("ingest", s, tiny_world / "day1" / "video.mp4", "--drive", "a", "--vehicle", "v", "-q")
    assert r.exit_code == 8 and "carries no GPS of its own; pass --gps" in r.output
    r = run_cli("ingest", s, tiny_world / "day1" / "video.mp4", "--gps", tiny_world / "day1" / "track.gpx",
                "--drive", "../evil", "--vehicle", "v", "-q")
    assert r.exit_code == 8 and "drive name" in r.output
    r = run_cli("ingest", s, tiny_world / "world.json", "--drive", "a", "--vehicle", "v", "-q")
    assert r.exit_code == 8 and "unknown source format" in r.output
    with Store.open(s) as st:
        assert st.head() == 0
    assert not (tmp_path / "m_frames").exists() or not any((tmp_path / "m_frames").iterdir())


def _faststart(src, dst):
    """``src`` remuxed with its index (moov) before the frames, as cameras that stream write it."""
    import av

    with av.open(str(src)) as i, av.open(str(dst), "w", options={"movflags": "faststart"}) as o:
        out = o.add_stream_from_template(i.streams.video[0])
        for p in i.demux(i.streams.video[0]):
            if p.dts is not None:
                p.stream = out
                o.mux(p)


def test_truncated_video_ingests_what_it_has(tiny_world, tmp_path):
    """A clip cut short (a card pulled mid-write) whose index comes first: the frames before the cut."""
    whole = tmp_path / "whole.mp4"
    _faststart(tiny_world / "day1" / "video.mp4", whole)
    data = whole.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    gps = tiny_world / "day1" / "track.gpx"
    start = video_mod.video_start_time(tiny_world / "day1" / "video.mp4")[0].isoformat()
    with Store.create(tmp_path / "full.gpkg") as s:
        full = ingest.run(s, whole, "whole", "v", gps=gps, start_time=start)["frames"]
    with Store.create(tmp_path / "m.gpkg") as store:
        r = ingest.run(store, cut, "cut", "v", gps=gps, start_time=start)
        assert 0.25 * full < r["frames"] < 0.75 * full, (r["frames"], full)
        assert store.head() == 1 and store.count("frames") == r["frames"]


def test_truncated_video_without_its_index_is_refused(tiny_world, tmp_path):
    """A clip cut short whose index was to come at its end cannot be opened at all: said, nothing written."""
    data = (tiny_world / "day1" / "video.mp4").read_bytes()
    assert data.find(b"moov") > len(data) // 2, "the synthetic video's index is no longer at its end"
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with Store.create(tmp_path / "m.gpkg") as store:
        with pytest.raises(BadInput, match="cut.mp4"):
            ingest.run(store, cut, "cut", "v", gps=tiny_world / "day1" / "track.gpx",
                       start_time="2026-05-04T08:00:00Z")
        assert store.head() == 0 and store.count("frames") == 0


def _late_gappy_track(world, day, path):
    """The day's GPS with its first fixes, a 6 s stretch in the middle and its last fixes lost."""
    from mapstore.io.gps import read_track

    tr = read_track(world / f"day{day}" / "track.gpx")
    t = tr.t
    t0 = video_mod.video_start_time(world / f"day{day}" / "video.mp4")[0].timestamp()
    t1 = t0 + _video_frames(world / f"day{day}" / "video.mp4")[0].__len__() / 10.0
    assert t[0] <= t0 and t1 - t0 >= 14, "the tiny world's drive is too short for this test"
    gap = (t > t0 + 4.5) & (t < t0 + 10.5)
    keep = (t >= t0 + 1.5) & ~gap & (t <= t1 - 1.5)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "lat", "lon"])
        for k in np.flatnonzero(keep):
            when = dt.datetime.fromtimestamp(t[k], dt.UTC).isoformat().replace("+00:00", "Z")
            w.writerow([when, f"{tr.lat[k]:.8f}", f"{tr.lon[k]:.8f}"])
    return path


def _video_frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            return out, cap.get(cv2.CAP_PROP_FPS)
        out.append(img)


def _as_stored(img):
    """A frame as ingest stores it: JPEG quality 95, decoded again."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _source_index(frames, start, fps):
    t = pd.to_datetime(frames["time"], utc=True)
    return np.rint((t - pd.Timestamp(start)).dt.total_seconds().to_numpy() * fps).astype(int)


def test_frames_dropped_at_start_middle_and_end_keep_their_own_images(tiny_world, tmp_path):
    """Issue 20: each kept row's image is, pixel for pixel, the video's frame at that row's time."""
    video = tiny_world / "day1" / "video.mp4"
    track = _late_gappy_track(tiny_world, 1, tmp_path / "late.csv")
    store = Store.create(tmp_path / "m.gpkg")
    r = ingest.run(store, video, "d1", "car", gps=track)
    src, fps = _video_frames(video)
    frames = store.read("frames").sort_values("frame_index")
    k = _source_index(frames, r["start_time"], fps)
    # frames went at the start, in the middle and at the end
    assert k[0] > 0 and k[-1] < len(src) - 1 and np.diff(k).max() > 30, (k[0], k[-1], np.diff(k).max())
    assert r["dropped"] == len(src) - len(frames) and r["frames"] == len(frames)
    assert list(frames["frame_index"]) == list(range(len(frames)))
    folder = tmp_path / "m_frames" / "d1"
    assert sorted(p.name for p in folder.iterdir()) == sorted(Path(p).name for p in frames["image"])
    for row, ki in zip(frames.itertuples(), k):
        got = cv2.imread(str(store.root / row.image))
        assert np.array_equal(got, _as_stored(src[ki])), (row.frame_index, row.image, ki)
    # the same after --replace
    ingest.run(store, video, "d1", "car", gps=track, replace=True)
    again = store.read("frames").sort_values("frame_index")
    assert list(again["image"]) == list(frames["image"]) and list(again["time"]) == list(frames["time"])
    store.close()


def test_store_with_misnamed_frames_is_refused_then_repaired(tiny_world, tmp_path, run_cli):
    """A store written by the buggy ingest (rows naming the pre-renumbering files) is caught and repaired."""
    from mapstore.io import frames as frames_mod

    video = tiny_world / "day1" / "video.mp4"
    s = tmp_path / "m.gpkg"
    with Store.create(s) as store:
        r = ingest.run(store, video, "d1", "car", gps=_late_gappy_track(tiny_world, 1, tmp_path / "late.csv"))
        good = store.read("frames").sort_values("frame_index")
        _, fps = _video_frames(video)
        k = _source_index(good, r["start_time"], fps)
        bad = good.copy()   # what mapstore wrote before the fix: the decoded names
        bad["image"] = [str(Path(p).parent / f"{ki:06d}.jpg") for p, ki in zip(good["image"], k)]
        with store.stage("ingest", {}) as w:
            w.update("frames", bad)
        with pytest.raises(BadInput, match=r"point at the wrong image .*info m.gpkg --check --repair"):
            frames_mod.read(store, "d1")
        head = store.head()
    res = run_cli("info", s, "--check")
    assert res.exit_code == 8 and "drive 'd1': " in res.output and "point at the wrong image" in res.output
    with Store.open(s) as store:
        assert store.head() == head   # --check alone writes nothing
    res = run_cli("info", s, "--check", "--repair")
    assert res.exit_code == 0 and "repaired" in res.output
    with Store.open(s) as store:
        assert store.head() == head + 1 and store.versions()[-1]["command"] == "repair-frames"
        fixed = frames_mod.read(store, "d1")
        assert list(fixed["image"]) == list(good["image"])
    res = run_cli("info", s, "--check")
    assert res.exit_code == 0 and "check: " in res.output and "each names the image that holds it" in res.output


def test_gopro_video_with_embedded_gps(tmp_path):
    need_realdata()
    store = Store.create(tmp_path / "m.gpkg")
    r = ingest.run(store, REALDATA / "gopro_gpmf" / "max-heromode.mp4", "gopro", "cam", fps=10)
    assert r["start_time_from"] == "embedded GPS time" and r["gps_source"].startswith("gpmf:")
    assert r["source_fps"] == pytest.approx(29.97, abs=0.01)
    assert 100 <= r["frames"] <= 106
    f = store.read("frames").sort_values("frame_index")
    assert f.geometry.y.between(33.12, 33.13).all()
    assert (np.diff(f["frame_index"]) == 1).all()
    # issue 20: its first frame comes before the first GPS fix; every row still names its own image
    assert r["dropped"] >= 1 and all((store.root / p).is_file() for p in f["image"])
    src, fps = _video_frames(REALDATA / "gopro_gpmf" / "max-heromode.mp4")
    k = np.rint((pd.to_datetime(f["time"], utc=True) - pd.Timestamp(r["start_time"])).dt.total_seconds() * fps)
    for row, ki in list(zip(f.itertuples(), k.astype(int)))[::10]:
        assert np.array_equal(cv2.imread(str(store.root / row.image)), _as_stored(src[ki])), row.frame_index
    # and the geometric layer is built from them, the focal found from the clip itself (issue 15: a given
    # --focal-px is now held fixed, and the 450 px this test once gave is far from the ~759 px the clip fits)
    from mapstore.stages import reconstruct

    rep = reconstruct.run(store, ["gopro"], reconstruct.ReconstructOptions(min_baseline_m=0.3))
    assert rep["frames_registered"] >= 0.8 * rep["frames_total"] >= 20, rep
    assert store.count("geometric_cameras") == rep["frames_registered"]
    store.close()


def test_image_folders_with_exif_gps(tmp_path):
    need_realdata()
    store = Store.create(tmp_path / "m.gpkg")
    lund = REALDATA / "opensfm_lund" / "images"
    r = ingest.run(store, lund, "lund", "phone", start_time="2020-01-01T10:00:00Z", fps=1)
    assert r["frames"] == 29 and r["gps_source"] == "exif:images"
    sony = tmp_path / "sony"
    sony.mkdir()
    for n in ("DSC00001.JPG", "DSC00497.JPG"):
        shutil.copy(REALDATA / "mapillary_tools_samples" / n, sony / n)
    r = ingest.run(store, sony, "sony", "action-cam")
    assert r["frames"] == 2 and r["start_time"] == "2018-06-08T20:24:11.000Z"
    assert r["start_time_from"] == "EXIF GPS time"
    store.close()


def test_photos_without_capture_times_are_placed_by_their_own_gps(tmp_path, run_cli):
    """Issue 19: 29 real phone photos (EXIF GPS, no capture time) ingest as they are and reconstruct.

    One mapping run of these photos registered 29/29 in 7 of 10 runs; with reconstruct's retries on other
    seeds, 8 of 8 runs registered 29/29 (docs/measurements.md).
    """
    need_realdata()
    s = tmp_path / "m.gpkg"
    run_cli("init", s)
    lund = REALDATA / "opensfm_lund" / "images"
    r = run_cli("ingest", s, lund, "--drive", "lund", "--vehicle", "phone", "-q")
    assert r.exit_code == 0, r.output
    assert "29 frames (0 dropped), no capture times (each image placed by its own EXIF position)" in r.output
    with Store.open(s) as store:
        f = store.read("frames").sort_values("frame_index")
        assert f["time"].isna().all() and store.read("drives")["start_time"].isna().all()
        # each frame at its image's own EXIF position, with the heading Mapillary's app recorded
        first = read_exif(sorted(lund.iterdir())[0])
        assert f.geometry.iloc[0].x == pytest.approx(first["lon"])
        assert f.geometry.iloc[0].y == pytest.approx(first["lat"])
        assert f["heading_deg"].iloc[0] == pytest.approx(first["heading"]) and f["heading_deg"].notna().all()
        # the camera's own JPEG, EXIF and all (COLMAP reads its focal length)
        assert (store.root / f["image"].iloc[0]).read_bytes() == sorted(lund.iterdir())[0].read_bytes()
    r = run_cli("reconstruct", s, "--drive", "lund", "-q", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    # the attempts and warnings say why a run fell short. COLMAP's threads make runs differ, and frames of a
    # stretch bent beyond the phone GPS's rule are left out, so the bound is three quarters of the frames
    assert rep["frames_registered"] >= 22 and rep["matching"] == "exhaustive", (
        rep["frames_registered"], rep.get("mapping_attempts"), rep.get("warnings"))
    # phone GPS (EXIF GPSDOP 10): the residual is printed, and is of the GPS's order, not the street's
    assert 0 < rep["georegistration"]["residual_median_m"] < 25


def test_image_folders_that_nothing_places_are_refused(tmp_path, tiny_world):
    bare = tmp_path / "bare"
    bare.mkdir()
    cap = cv2.VideoCapture(str(tiny_world / "day1" / "video.mp4"))
    for k in range(3):
        ok, img = cap.read()
        cv2.imwrite(str(bare / f"{k:03d}.png"), img)   # no EXIF at all
    cap.release()
    store = Store.create(tmp_path / "m.gpkg")
    with pytest.raises(BadInput, match="carry neither a capture time nor a GPS position in EXIF"):
        ingest.run(store, bare, "bare", "v")
    need_realdata()
    with pytest.raises(BadInput, match="carry no capture time, so a --gps track cannot place them"):
        ingest.run(store, REALDATA / "opensfm_lund" / "images", "lund", "p", gps=tiny_world / "day1" / "track.gpx")
    assert store.head() == 0 and not (tmp_path / "m_frames" / "lund").exists()
    store.close()


def test_sigkill_mid_ingest_leaves_previous_version(tiny_world, tmp_path):
    s = tmp_path / "m.gpkg"
    Store.create(s).close()
    p = subprocess.Popen([mapstore_exe(), "ingest", str(s), str(tiny_world / "day1" / "video.mp4"), "--gps",
                          str(tiny_world / "day1" / "track.gpx"), "--drive", "d1", "--vehicle", "v", "-q"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not any((tmp_path / "m_frames").glob(".d1.ingest-*/*.jpg")):
        assert p.poll() is None and time.time() < deadline, p.stderr.read() if p.poll() is not None else "timeout"
        time.sleep(0.01)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    with Store.open(s, write=True) as st:   # the next open removes the half-filled folder of the killed run
        assert st.head() == 0 and st.count("frames") == 0
    assert not (tmp_path / "m_frames" / "d1").exists()
    assert not list((tmp_path / "m_frames").iterdir()) and not list(tmp_path.glob(".m.gpkg.*"))


@pytest.fixture
def small_disk(tmp_path):
    """A 16 MB tmpfs (a disk that fills up); needs root, as CI has."""
    disk = tmp_path / "disk"
    disk.mkdir()
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)],
                        capture_output=True).returncode == 0
    need(ok, "a tmpfs mount (root)")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _fill(disk, leave):
    free = shutil.disk_usage(disk).free
    (disk / "filler").write_bytes(b"\0" * max(0, free - leave))


def _store_state(path):
    con = sqlite3.connect(path)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return {t: con.execute(gpkg.ddl("SELECT count(*) FROM {t}", t=t)).fetchone()[0] for t in tables}
    finally:
        con.close()


def _run(*args):
    return subprocess.run([mapstore_exe(), *map(str, args)], capture_output=True, text=True)


def test_full_disk_while_ingest_writes_images(tiny_world, small_disk):
    s = small_disk / "m.gpkg"
    Store.create(s).close()
    before = _store_state(s)
    _fill(small_disk, 400_000)
    r = _run("ingest", s, tiny_world / "day1" / "video.mp4", "--gps", tiny_world / "day1" / "track.gpx",
             "--drive", "d1", "--vehicle", "v", "-q")
    assert r.returncode == 9, r.stderr
    assert f"the disk mounted at {small_disk}" in r.stderr and "is full" in r.stderr and "Traceback" not in r.stderr
    assert _store_state(s) == before
    assert not list((small_disk / "m_frames").iterdir()) and not list(small_disk.glob(".m.gpkg.*"))


def test_full_disk_while_a_stage_writes_the_store(tiny_world, small_disk):
    s = small_disk / "m.gpkg"
    Store.create(s).close()
    assert _run("ingest", s, tiny_world / "day1" / "video.mp4", "--gps", tiny_world / "day1" / "track.gpx",
                "--drive", "d1", "--vehicle", "v", "-q").returncode == 0
    before = _store_state(s)
    _fill(small_disk, 60_000)                   # detect writes every frame's segmentation into the store
    r = _run("detect", s, "--drive", "d1", "-q")
    assert r.returncode == 9, r.stderr
    assert f"the disk mounted at {small_disk}" in r.stderr and "Traceback" not in r.stderr
    (small_disk / "filler").unlink()
    assert _store_state(s) == before
    with Store.open(s) as st:
        assert [v["command"] for v in st.versions()] == ["init", "ingest"]


@pytest.mark.parametrize("content,says", [(b"", "empty.mp4 is empty (0 bytes): it has no video frames"),
                                          (b"\x00\x01garbage" * 500, "has no video frames that can be read")])
def test_empty_or_unreadable_video_says_so_with_exit_8(tiny_world, tmp_path, content, says):
    s = tmp_path / "m.gpkg"
    Store.create(s).close()
    video = tmp_path / "empty.mp4"
    video.write_bytes(content)
    r = _run("ingest", s, video, "--gps", tiny_world / "day1" / "track.gpx", "--drive", "d1", "--vehicle", "v")
    assert r.returncode == 8 and says in r.stderr and "start time" not in r.stderr, r.stderr
    with Store.open(s) as st:
        assert st.head() == 0


def _clips(world, folder, gap_frames):
    """The day-1 video cut into consecutive clips named as a BlackVue names them (its start in the name),
    ``gap_frames`` left out before the last clip (the car parked), and a rear camera's clip beside them."""
    start = video_mod.video_start_time(world / "day1" / "video.mp4")[0]
    cap = cv2.VideoCapture(str(world / "day1" / "video.mp4"))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    third = len(frames) // 30 * 10           # whole seconds at 10 frames/s: the names say seconds
    bounds = [0, third, 2 * third, len(frames)]
    parts = [(bounds[k] + (gap_frames if k == len(bounds) - 2 else 0), bounds[k + 1]) for k in range(len(bounds) - 1)]
    folder.mkdir()
    for (a, b), side in [(p, "NF") for p in parts] + [(parts[0], "NR")]:
        name = folder / f"{(start + dt.timedelta(seconds=a / 10)):%Y%m%d_%H%M%S}_{side}.mp4"
        h, w = frames[0].shape[:2]
        out = cv2.VideoWriter(str(name), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
        for img in frames[a:b]:
            out.write(img)
        out.release()
    return len(frames), third


def test_a_folder_of_dashcam_clips_is_one_drive_in_time_order(tiny_world, tmp_path, run_cli):
    folder = tmp_path / "Record"
    total, third = _clips(tiny_world, folder, gap_frames=30)
    (folder / "20260504_999999_NF.mp4").write_bytes(b"a clip cut off at its first byte")   # damaged: skipped
    gps = tiny_world / "day1" / "track.gpx"
    whole = tmp_path / "whole.gpkg"
    with Store.create(whole) as s:
        full = ingest.run(s, tiny_world / "day1" / "video.mp4", "whole", "v", gps=gps)
    assert full["frames"] == total - full["dropped"]
    store = tmp_path / "m.gpkg"
    assert run_cli("init", store).exit_code == 0
    r = run_cli("ingest", store, folder, "--gps", gps, "--drive", "d", "--vehicle", "v")
    assert r.exit_code == 0, r.output
    assert "3 clips of the front camera in time order (1 of other cameras left out); gaps between clips: 3 s" \
        in r.output, r.output
    assert "Warning: 20260504_999999_NF.mp4 skipped: 20260504_999999_NF.mp4: OpenCV cannot open this video" \
        in r.output, r.output
    with Store.open(store) as s:
        rep = s.versions()[-1]["report"]
        fr = s.read("frames").sort_values("frame_index")
    assert [c["frames"] for c in rep["clips"]] == [third, third, total - 2 * third - 30]
    assert rep["gaps_s"] == [pytest.approx(3.0, abs=0.11)] and rep["source_kind"] == "clips"
    # one drive: frames numbered on across the clips, in time order, each with its own image, and no frame
    # made up for the 3 s the car stood
    assert list(fr["frame_index"]) == list(range(len(fr))) and abs(len(fr) - (full["frames"] - 30)) <= 2
    steps = np.diff(pd.to_datetime(fr["time"]).to_numpy()).astype("timedelta64[ms]").astype(np.int64)
    assert (steps > 0).all() and (steps > 2900).sum() == 1
    assert all((store.parent / p).exists() for p in fr["image"])
    # the frames and positions of the uncut video, within a frame: every clip frame is one of its frames
    with Store.open(whole) as s:
        uncut = s.read("frames")
    at = np.array([pd.Timestamp(t).timestamp() for t in uncut["time"]])
    for r_ in fr.itertuples():
        k = int(np.argmin(np.abs(at - pd.Timestamp(r_.time).timestamp())))
        assert abs(at[k] - pd.Timestamp(r_.time).timestamp()) <= 0.1   # one frame at 10 frames/s
        assert distance_m(r_.geometry.x, r_.geometry.y, uncut.geometry.iloc[k].x, uncut.geometry.iloc[k].y) < 1.0
    r = run_cli("ingest", store, folder, "--gps", gps, "--drive", "rear", "--vehicle", "v", "--side", "rear")
    assert r.exit_code == 0 and "1 clips of the rear camera" in r.output, r.output
