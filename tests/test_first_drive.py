"""A fresh store, a user's first drive and a later one: one `mapstore update` command each (issue 43)."""

import json

from mapstore.stages import update
from mapstore.store.store import Store


def test_a_fresh_store_takes_a_first_and_a_later_drive_with_one_update_each(tiny_world, tmp_path, run_cli):
    store = tmp_path / "street.gpkg"
    assert run_cli("init", store).exit_code == 0
    focal = json.loads((tiny_world / "world.json").read_text())["cameras"]["day1"]["fx"]
    day1, day2 = tiny_world / "day1", tiny_world / "day2"
    r = run_cli("update", store, day1 / "video.mp4", "--gps", day1 / "track.gpx", "--drive", "d1", "--vehicle", "car1",
                "--focal-px", focal, "--fps", 5, "--localizer-epochs", 2, "-q")
    assert r.exit_code == 0, r.output
    assert "update d1 (first drive, the map built from it)" in r.output, r.output
    with Store.open(store) as s:
        assert update.has_map(s)
        first = [v["command"] for v in s.versions()]
        assert s.count("geometric_cameras") > 0
    assert first[-5:] == ["ingest", "reconstruct", "detect", "build-map", "train-localizer"], first
    r = run_cli("update", store, day2 / "video.mp4", "--gps", day2 / "track.nmea", "--drive", "d2", "--vehicle", "car2",
                "--fps", 5, "-q")
    assert r.exit_code == 0, r.output
    assert "update d2 (later drive" in r.output, r.output
    with Store.open(store) as s:
        later = [v["command"] for v in s.versions()][len(first):]
        # observe ran on the later drive and placed its detections; how many signs a 100 m street at 320x180
        # gives (one sign class, tracked over a handful of frames) is the real-time tests' business
        assert s.count("realtime_detections") > 0
        assert set(s.read("realtime_detections")["drive"]) == {"d2"}
    assert later == ["ingest", "detect", "observe", "detect-changes", "promote"], later
