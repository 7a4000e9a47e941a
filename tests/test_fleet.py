"""A fleet world (mapstore synth --vehicles) and the map a fleet's drives keep (mapstore update)."""

import inspect
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import copy_store
from shapely.geometry import Point

from mapstore.evaluation import truth as truth_mod
from mapstore.stages import detect_changes, update
from mapstore.store.store import Store
from mapstore.synth.fleet import FleetPlan, Video, fleet
from mapstore.synth.scene import MOVE_RADIUS, make_changes
from mapstore.synth.world import street, synth


def test_fleet_world_layout_and_truth(tmp_path):
    w = tmp_path / "f"
    out = fleet(w, seed=3, length_m=120, plan=FleetPlan(days=5, vehicles=3, drives_per_day=2, change_days=(3,),
                                                        occlusions=1, knockdown=True),
                video=Video(width=320, height=180, fps=5))
    names = [d["drive"] for d in out["drives"]]
    assert names[0] == "day1" and len(names) == 1 + 4 * 2 and len(set(names)) == len(names)
    assert (w / "day1" / "video.mp4").exists() and (w / "day1" / "track.gpx").exists()
    rows = update.read_manifest(w / "fleet.csv")      # the later drives, ready for mapstore update --manifest
    assert [r["drive"] for r in rows] == names[1:] and all(r["source"].exists() and r["gps"].exists() for r in rows)
    assert {r["date"] for r in rows} == {"2026-05-05", "2026-05-06", "2026-05-07", "2026-05-08"}
    # each vehicle keeps its camera; two drives a day are two vehicles
    cams = {}
    for d in out["drives"]:
        cams.setdefault(d["vehicle"], set()).add(round(d["fx"], 3))
    assert all(len(v) == 1 for v in cams.values()) and len({min(v) for v in cams.values()}) == 3
    by_day = {}
    for d in out["drives"][1:]:
        by_day.setdefault(d["day"], set()).add(d["vehicle"])
    assert all(len(v) == 2 for v in by_day.values())
    # the changes start on day 3: the signs of days 1-2 are the same, day 3's differ by them
    ch = truth_mod.changes(w)
    assert ch and {c["properties"]["day"] for c in ch} == {3}
    ids = {d: {s["id"] for s in truth_mod.read_signs(w / "truth" / f"signs_day{d}.geojson")} for d in range(1, 6)}
    k = out["knocked_down"]
    assert k["sign_id"] not in ids[k["day"]] and k["sign_id"] in ids[k["day"] + 1] and k["sign_id"] in ids[1]
    (drive, sign), = out["occluded"].items()
    day = next(d["day"] for d in out["drives"] if d["drive"] == drive)
    assert sign in ids[day]
    assert json.loads((w / "truth" / "fleet.json").read_text())["occluded"] == {drive: sign}
    assert (w / "truth" / f"poses_{drive}.csv").exists() and (w / "truth" / f"boxes_{drive}.json").exists()
    # the truth boxes say how much of a plate is in sight: the truck hides the occluded sign on its drive
    # (every frame close enough to see it well), and nothing hides it on another vehicle's drive that day
    def shares(name):
        boxes = json.loads((w / "truth" / f"boxes_{name}.json").read_text())
        return [b["visible"] for b in boxes if b["sign_id"] == sign and b["box"][3] - b["box"][1] >= 8]
    other = next(d["drive"] for d in out["drives"] if d["day"] == day and d["drive"] != drive)
    hidden, seen = shares(drive), shares(other)
    assert hidden and seen and all(0.0 <= v <= 1.0 for v in hidden + seen)
    assert max(hidden) < 0.5 and sorted(seen)[len(seen) // 2] > 0.9, (hidden, seen)


def test_a_world_is_the_same_file_for_file_each_time_it_is_made(tmp_path):
    """A seed names one world: tests and benchmarks that compare runs compare the pipeline, not the video
    encoder (x264 once gave other pixels for the same frames from run to run)."""
    made = []
    for name in ("a", "b"):
        synth(tmp_path / name, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=10)
        made.append({p.relative_to(tmp_path / name): p.read_bytes()
                     for p in sorted((tmp_path / name).rglob("*")) if p.is_file()})
    assert Path("day1/video.mp4") in made[0]
    assert made[0].keys() == made[1].keys()
    assert [k for k in made[0] if made[0][k] != made[1][k]] == []


@pytest.mark.parametrize("seed", [506, 509])
def test_an_added_sign_never_has_the_type_of_one_taken_away_nearby(seed):
    # seeds whose second day once added a sign of a removed sign's type 22 m from it: to any observer (and to
    # detect-changes) that is the sign moved, so the truth could not be found
    rng = np.random.default_rng(seed)
    _, xy, s, _, first = street(rng, seed, 300.0, "loop")
    _, changes = make_changes(rng, first, xy, s)
    gone = [(c["sign_class"], c.get("from_e", c["e"]), c.get("from_n", c["n"])) for c in changes
            if c["change_type"] in ("removed", "moved")]
    added = [c for c in changes if c["change_type"] == "added"]
    assert added and gone
    # the generator's move radius is detect-changes' default (synth may not import the stages)
    radius = inspect.signature(detect_changes.run).parameters["radius"].default
    assert MOVE_RADIUS == detect_changes.MOVE_FACTOR * radius
    for a in added:
        assert all(cls != a["sign_class"] or np.hypot(a["e"] - e, a["n"] - n) > MOVE_RADIUS for cls, e, n in gone)


def test_a_shared_offset_of_the_signs_is_told_apart_from_each_signs_own_error():
    from mapstore.evaluation.signs import evaluate_signs

    truth = [dict(sign_class="regulatory--stop--g1", lon=13.4 + i * 3e-4, lat=52.5, h=40.0) for i in range(5)]
    # every sign 1 m north of its truth (one offset: the GPS the map was registered to), and each 0.1 m east or
    # west of that (its own error)
    found = [dict(sign_class=t["sign_class"], geometry=Point(t["lon"] + (-1) ** i * 0.1 / 67800, t["lat"] + 1 / 111250,
                                                             40.0)) for i, t in enumerate(truth)]
    r = evaluate_signs(found, truth)
    assert r["found"] == 5 and r["error_median_m"] == pytest.approx(1.005, abs=0.01)
    assert r["common_offset_enu_m"][1] == pytest.approx(1.0, abs=0.01)
    assert r["error_median_offset_removed_m"] == pytest.approx(0.1, abs=0.02)


def test_the_gps_floor_is_the_mean_bias_of_the_drives_the_model_is_registered_to(mapped, small_world, tmp_path):
    from mapstore.evaluation import fleet as fleet_eval

    path = copy_store(mapped[0], tmp_path / "m")
    with Store.open(path, write=True) as s:
        before = fleet_eval.gps_floor(s, small_world)
        # day 1 reconstructed, day 2 averaged in by georegister: the map keeps the mean of their biases
        assert before["drives"] == 2 and before["floor_m"] < 3.0, before
        frames = s.read("frames")
        day2 = frames[frames["drive"] == "day2"].copy()
        lat = day2.geometry.iloc[0].y
        east = 4.0 / (111320.0 * np.cos(np.radians(lat)))    # day 2's GPS 4 m further east
        day2["geometry"] = [Point(g.x + east, g.y) for g in day2.geometry]
        with s.stage("test: day 2's GPS shifted") as w:
            w.update("frames", day2)
        after = fleet_eval.gps_floor(s, small_world)
    assert after["offset_enu_m"][0] - before["offset_enu_m"][0] == pytest.approx(2.0, abs=0.03)
    assert after["offset_enu_m"][1] == pytest.approx(before["offset_enu_m"][1], abs=0.03)
