"""A fleet world (mapstore synth --vehicles) and the map a fleet's drives keep (mapstore update)."""

import inspect
import json

import numpy as np
import pytest

from mapstore.evaluation import truth as truth_mod
from mapstore.stages import detect_changes, update
from mapstore.synth.fleet import fleet
from mapstore.synth.scene import MOVE_RADIUS, make_changes
from mapstore.synth.world import street


def test_fleet_world_layout_and_truth(tmp_path):
    w = tmp_path / "f"
    out = fleet(w, seed=3, length_m=120, days=5, vehicles=3, drives_per_day=2, change_days=(3,), occlusions=1,
                knockdown=True, width=320, height=180, fps=5)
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
    assert MOVE_RADIUS == detect_changes.MOVE_FACTOR * inspect.signature(detect_changes.run).parameters["radius"].default
    for a in added:
        assert all(cls != a["sign_class"] or np.hypot(a["e"] - e, a["n"] - n) > MOVE_RADIUS for cls, e, n in gone)
