"""GPS embedded in the video by the camera (issue 43): CAMM, BlackVue, Novatek through ExifTool, GoPro's GPMF."""

import csv
import datetime as dt
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REALDATA, need, need_realdata

from mapstore.errors import BadInput
from mapstore.geo import distance_m
from mapstore.io import embedded, gps, lens
from mapstore.io import video as video_mod
from mapstore.stages import ingest
from mapstore.store.store import Store

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
from embedded_gps import WRITERS  # noqa: E402


@pytest.fixture(autouse=True)
def _exiftool():
    need(embedded.exiftool(), "exiftool (Debian: libimage-exiftool-perl)")


def _fixes(world, day=1, every=5):
    """The drive's true positions every ``every`` frames as (unix time, lat, lon, h, time in the video)."""
    start = video_mod.video_start_time(world / f"day{day}" / "video.mp4")[0].timestamp()
    with open(world / "truth" / f"poses_day{day}.csv") as f:
        rows = list(csv.DictReader(f))[::every]
    out = []
    for r in rows:
        t = dt.datetime.fromisoformat(r["time"]).timestamp()
        out.append((round(t, 2), float(r["lat"]), float(r["lon"]), 40.0, round(t - start, 3)))
    return out


@pytest.mark.parametrize("kind", ["camm", "blackvue", "novatek"])
def test_embedded_track_comes_back_within_a_decimetre(tiny_world, tmp_path, kind):
    fixes = _fixes(tiny_world, every=10 if kind == "novatek" else 5)   # Novatek: one fix a second
    video = tmp_path / f"{kind}.mp4"
    WRITERS[kind](tiny_world / "day1" / "video.mp4", video, fixes)
    track = embedded.read_embedded(video)
    assert track is not None and track.source == f"embedded:{kind}.mp4"
    assert len(track) == len(fixes)
    t = np.array([f[0] for f in fixes])
    assert np.abs(track.t - t).max() < 0.011
    err = distance_m(track.lon, track.lat, np.array([f[2] for f in fixes]), np.array([f[1] for f in fixes]))
    assert err.max() < 0.1, err.max()
    # the video still plays: the writers only added boxes
    cap = cv2.VideoCapture(str(video))
    assert cap.read()[0] and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) > 100
    cap.release()


def test_video_with_a_camm_track_ingests_without_gps_as_with_the_track_file(tiny_world, tmp_path):
    fixes = _fixes(tiny_world, every=1)
    video = tmp_path / "20260504_101500.mp4"
    WRITERS["camm"](tiny_world / "day1" / "video.mp4", video, fixes)
    with Store.create(tmp_path / "a.gpkg") as s:
        own = ingest.run(s, video, "own", "v")
        a = s.read("frames").sort_values("frame_index")
    with Store.create(tmp_path / "b.gpkg") as s:
        truth = tiny_world / "truth" / "poses_day1.csv"
        given = ingest.run(s, tiny_world / "day1" / "video.mp4", "csv", "v", gps=truth)
        b = s.read("frames").sort_values("frame_index")
    assert own["gps_source"] == "embedded:20260504_101500.mp4" and own["start_time_from"] == "embedded GPS time"
    assert own["frames"] == given["frames"] and list(a["time"]) == list(b["time"])
    err = distance_m(a.geometry.x.to_numpy(), a.geometry.y.to_numpy(), b.geometry.x.to_numpy(), b.geometry.y.to_numpy())
    assert err.max() < 0.1, err.max()


def test_one_exiftool_run_gives_a_videos_track_and_its_lens(tiny_world, tmp_path, monkeypatch):
    """Ingest reads a video's embedded GPS and then the focal its metadata gives: ExifTool runs once, and
    again once the file changes."""
    video = tmp_path / "camm.mp4"
    WRITERS["camm"](tiny_world / "day1" / "video.mp4", video, _fixes(tiny_world))
    subprocess.run(["exiftool", "-q", "-XMP-exif:FocalLengthIn35mmFormat=28", "-XMP-tiff:Model=Dash 1",
                    "-overwrite_original", str(video)], check=True)
    runs = []
    real_run = subprocess.run

    def counting(args, *a, **k):
        runs.append(args)
        return real_run(args, *a, **k)

    monkeypatch.setattr(subprocess, "run", counting)
    with Store.create(tmp_path / "m.gpkg") as s:
        r = ingest.run(s, video, "d", "v")
    assert r["gps_source"] == "embedded:camm.mp4" and r["lens"]["source"] == "FocalLengthIn35mmFormat 28 mm, Dash 1"
    assert len([a for a in runs if a[0] == embedded.exiftool()]) == 1, runs
    real_run(["exiftool", "-q", "-XMP-exif:FocalLengthIn35mmFormat=35", "-overwrite_original", str(video)], check=True)
    assert embedded.cached_record(video) is None and embedded.read_embedded(video) is not None
    assert lens.read_lens(video, 640, 360)["focal_35mm"] == 35.0


def test_gps_given_comes_before_the_embedded_track(tiny_world, tmp_path):
    video = tmp_path / "n.mp4"
    WRITERS["novatek"](tiny_world / "day1" / "video.mp4", video, _fixes(tiny_world, every=10))
    with Store.create(tmp_path / "m.gpkg") as s:
        r = ingest.run(s, video, "d", "v", gps=tiny_world / "day1" / "track.gpx")
    assert r["gps_source"].endswith("track.gpx"), r["gps_source"]


def test_a_clip_with_a_corrupt_embedded_track_is_named_and_skipped(tiny_world, tmp_path, run_cli):
    """Three clips of one drive, each with its own Novatek track; the middle one's track is corrupt."""
    from test_ingest import _clips

    folder = tmp_path / "Movie"
    _clips(tiny_world, folder, gap_frames=0)
    for p in folder.glob("*_NR.mp4"):
        p.unlink()
    fixes = _fixes(tiny_world, every=10)
    clips = sorted(folder.glob("*.mp4"))
    for k, clip in enumerate(clips):
        start = video_mod.video_start_time(clip)[0].timestamp()
        tmp = clip.with_suffix(".tmp")
        clip.rename(tmp)
        mine = [f for f in fixes if start - 0.05 <= f[0] <= start + 20]
        WRITERS["novatek"](tmp, clip, mine, bad=(k == 1))
        tmp.unlink()
    store = tmp_path / "m.gpkg"
    assert run_cli("init", store).exit_code == 0
    r = run_cli("ingest", store, folder, "--drive", "d", "--vehicle", "v")
    assert r.exit_code == 0, r.output
    assert f"Warning: {clips[1].name} skipped" in r.output and "impossible coordinates" in r.output, r.output
    with Store.open(store) as s:
        rep = s.versions()[-1]["report"]
    assert [c["clip"] for c in rep["clips"]] == [clips[0].name, clips[2].name]
    assert all(c["gps"].startswith("embedded:") for c in rep["clips"])


def test_clips_without_any_gps_are_refused_and_the_store_is_unchanged(tiny_world, tmp_path, run_cli):
    from test_ingest import _clips

    folder = tmp_path / "Movie"
    _clips(tiny_world, folder, gap_frames=0)
    store = tmp_path / "m.gpkg"
    assert run_cli("init", store).exit_code == 0
    before = Store.open(store)
    head = before.head()
    before.close()
    r = run_cli("ingest", store, folder, "--drive", "d", "--vehicle", "v")
    assert r.exit_code != 0 and "carries no GPS of its own" in r.output and "Traceback" not in r.output, r.output
    with Store.open(store) as s:
        assert s.head() == head


def test_exiftool_reads_the_real_gopro_file_as_its_gpmf_parser_does(tmp_path):
    need_realdata()
    path = REALDATA / "gopro_gpmf" / "max-heromode.mp4"
    own, ext = gps.read_gpmf(path), embedded.read_exiftool(path)
    # ExifTool gives each second's GPMF payload its first fix (11 of 10.5 s), py-gpmf-parser every 18 Hz
    # sample; the two clocks differ by a fraction of a second, so each fix is matched to the nearest sample
    assert ext is not None and len(ext) >= 10 and len(own) > 150
    err = [distance_m(own.lon, own.lat, np.full(len(own), lo), np.full(len(own), la)).min()
           for la, lo in zip(ext.lat, ext.lon)]
    assert max(err) < 0.05, err
    assert abs(ext.t[0] - own.t[0]) < 1.5


def test_a_video_whose_embedded_fixes_have_no_time_is_refused(tmp_path):
    with pytest.raises(BadInput, match="no times"):
        embedded.track_from_exiftool({"Doc1:GPSLatitude": 52.5, "Doc1:GPSLongitude": 13.4}, "x.mp4")
    assert embedded.track_from_exiftool({"Main:Duration": 3.0}, "x.mp4") is None
    assert embedded._exif_time("2024:01:13 17:56:33.5+01:00") == dt.datetime(2024, 1, 13, 16, 56, 33, 500000,
                                                                               tzinfo=dt.UTC)
    assert embedded._exif_time("0000:00:00 00:00:00") is None
