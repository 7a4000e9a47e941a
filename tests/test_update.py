"""mapstore update: a later drive through the five stages of the map update, and a manifest of drives."""

import json

import pytest
from conftest import copy_store, file_digest

from mapstore.evaluation import changes as eval_changes
from mapstore.evaluation import report as eval_report
from mapstore.stages import update
from mapstore.store.store import Store


def _versions_since(path, head):
    with Store.open(path) as s:
        return [(v["command"], v["params"].get("drive") or v["params"].get("after_drive")) for v in s.versions()
                if v["id"] > head]


def test_update_runs_a_drive_through_the_five_stages_once(trained, small_world, tmp_path, run_cli):
    path = copy_store(trained, tmp_path / "u")
    with Store.open(path) as s:
        head = s.head()
    day2 = small_world / "day2"
    # the store has day 2's video ingested already (the demo's order), but never observed: a second vehicle
    args = ["update", path, day2 / "video.mp4", "--gps", day2 / "track.nmea", "--drive", "u2", "--vehicle", "v2",
            "--min-vehicles", "1", "--min-days", "1", "-q"]
    r = run_cli(*args)
    assert r.exit_code == 0, r.output
    assert "update u2 (later drive): " in r.output and "confirmed" in r.output and "promoted" in r.output
    assert _versions_since(path, head) == [(c, "u2") for c in update.STEPS]
    with Store.open(path) as s:
        c = eval_report.evaluate(s, small_world)["changes"]
        after = s.head()
    assert c["f1"] >= 0.95, c        # as the stages run one by one (test_changes)
    # the same drive again: every step is done, nothing is written
    r = run_cli(*args)
    assert r.exit_code == 0 and "ingest done before; detect done before" in r.output, r.output
    with Store.open(path) as s:
        assert s.head() == after
    # another video under a drive name the store has is refused
    r = run_cli("update", path, small_world / "day1" / "video.mp4", "--gps", small_world / "day1" / "track.gpx",
                "--drive", "u2", "--vehicle", "v2")
    assert r.exit_code == 8 and f"drive 'u2' is already in {path.name}, from" in r.output, r.output


def test_a_first_drive_builds_the_map_through_update_and_resumes_where_it_stopped(mapped, small_world, tmp_path,
                                                                                 run_cli):
    """A store with no map takes its first drive through ingest, reconstruct, detect, build-map and train
    localizer. Here the drive stopped after build-map (the demo's store at that step): the same command
    goes on with the localizer alone, and once more writes nothing."""
    path = copy_store(mapped[0], tmp_path / "f")
    with Store.open(path) as s:
        head = s.head()
        assert not update.has_map(s) and update.first_done_steps(s, "day1") == list(update.FIRST_STEPS[:4])
    day1 = small_world / "day1"
    # two epochs: the test is of the resumed steps, not of the localizer's quality (test_realtime has that)
    args = ["update", path, day1 / "video.mp4", "--gps", day1 / "track.gpx", "--drive", "day1", "--vehicle", "v1",
            "--localizer-epochs", 2, "-q"]
    r = run_cli(*args)
    assert r.exit_code == 0, r.output
    assert ("update day1 (first drive, the map built from it): ingest done before; reconstruct done before; "
            "detect done before; build-map done before; localizer trained") in r.output, r.output
    with Store.open(path) as s:
        assert [v["command"] for v in s.versions() if v["id"] > head] == ["train-localizer"]
        assert update.has_map(s)
        after = s.head()
    r = run_cli(*args)
    assert r.exit_code == 0 and "train-localizer done before" in r.output, r.output
    with Store.open(path) as s:
        assert s.head() == after
    # another video under the first drive's name is refused, as for a later drive
    r = run_cli("update", path, small_world / "day2" / "video.mp4", "--gps", small_world / "day2" / "track.nmea",
                "--drive", "day1", "--vehicle", "v1")
    assert r.exit_code == 8 and "drive 'day1' is already in" in r.output, r.output


def test_a_stopped_two_vehicle_batch_resumes_on_dask_and_promotes_on_two_days(trained, small_world, tmp_path,
                                                                               run_cli):
    """Two vehicles on two days (day 2's video driven twice): the batch stopped after the first drive's
    ingest; run again on Dask it finishes, counts no drive twice, and the second day's drive promotes the
    changes the first one found (the paper's rule: 2 vehicles, 2 days) and refines the signs both saw. With
    --georegister the batch's GPS is then averaged into the geo-registration, the map moving with it, once."""
    path = copy_store(trained, tmp_path / "b")
    day2 = small_world / "day2"
    with Store.open(path, write=True) as s:
        head = s.head()
        update.run(s, update.Drive(day2 / "video.mp4", "a", "v2", gps=day2 / "track.nmea"), steps=("ingest",))
    manifest = tmp_path / "night.csv"
    manifest.write_text("source,gps,drive,vehicle,date\n"
                        f"{day2 / 'video.mp4'},{day2 / 'track.nmea'},a,v2,2026-03-02\n"
                        f"{day2 / 'video.mp4'},{day2 / 'track.nmea'},b,v3,2026-03-03\n")
    r = run_cli("update", path, "--manifest", manifest, "--engine", "dask", "--georegister", "-q")
    assert r.exit_code == 0, r.output
    assert "update a (later drive): ingest done before;" in r.output and "2 drives of night.csv updated" in r.output
    assert "georegister: the map moved" in r.output and "(fit to 4 drives' GPS)" in r.output, r.output
    with Store.open(path) as s:
        last = s.versions()[-1]
        model = s.read("geometric_models").iloc[-1]
    assert last["command"] == "georegister" and last["params"]["drives"] == ["a", "b"] and last["params"]["with_map"]
    refined = json.loads(model["report"])["georegistration_refined"]
    assert set(refined["offsets_from_fit_enu_m"]) == {"day2", "a", "b"}   # the demo averaged day 2 in
    # the same batch again: every drive done and averaged in, nothing written
    r = run_cli("update", path, "--manifest", manifest, "--georegister", "-q")
    assert r.exit_code == 0 and "nothing moved" in r.output, r.output
    with Store.open(path) as s:
        assert s.versions()[-1]["id"] == last["id"]
    steps = [x for x in _versions_since(path, head) if x[0] != "georegister"]
    assert sorted(steps) == sorted([(c, d) for c in update.STEPS for d in "ab"])
    assert [x for x in steps if x[0] in update.MAP_STEPS] == [(c, d) for d in "ab" for c in update.MAP_STEPS]
    with Store.open(path) as s:
        ev = s.read("change_evidence")
        perm = eval_changes.evaluate(s, small_world, statuses=("permanent",))
        sem = s.read("semantic_signs")
        obs = s.read("sign_observations")
        dc = [v["params"]["day"] for v in s.versions() if v["command"] == "detect-changes"]
    assert dc == ["2026-03-02", "2026-03-03"] and set(ev["day"]) == {"2026-03-02", "2026-03-03"}
    assert perm["f1"] >= 0.95, perm                      # promoted on the second day, not before
    # every map sign both drives confirmed was refined by both: the small world's three (once a Dask run left
    # one unconfirmed; most likely its two 30 limits merged, before observe kept two an image shows apart)
    both = obs[obs["source"] == "drive"].groupby("semantic_feature_id")["drive"].agg(set)
    both = {int(k) for k, v in both.items() if v == {"a", "b"}}
    seen_twice = sem[sem["feature_id"].isin(both)]
    assert len(seen_twice) >= 3 and set(seen_twice["n_observations"]) == {2}
    assert set(seen_twice["last_seen"]) == {"2026-03-03"}


@pytest.mark.parametrize("text,msg", [
    ("source,drive,vehicle\nx.mp4,d,v\n", "no column(s) gps"),
    ("source,gps,drive,vehicle,colour\n", "unknown column(s) colour"),
    ("source,gps,drive,vehicle\n", "lists no drive"),
    ("source,gps,drive,vehicle\nnope.mp4,,d,v\n", "night.csv line 2: source"),
    ("source,gps,drive,vehicle\n{v},,d,\n", "night.csv line 2: no vehicle"),
    ("source,gps,drive,vehicle\n{v},,d,v\n{v},,d,w\n", "line 3: drive 'd' is already on line 2"),
    ("source,gps,drive,vehicle,date\n{v},,d,v,yesterday\n", "give the day as YYYY-MM-DD"),
    ("source,gps,drive,vehicle,fps\n{v},,d,v,fast\n", "fps 'fast' is not a number"),
])
def test_a_bad_manifest_is_refused_before_any_drive(text, msg, small_world, store_path, tmp_path, run_cli):
    manifest = tmp_path / "night.csv"
    manifest.write_text(text.format(v=small_world / "day1" / "video.mp4"))
    before = file_digest(store_path)
    r = run_cli("update", store_path, "--manifest", manifest)
    assert r.exit_code == 8 and msg in r.output and "Traceback" not in r.output, r.output
    assert file_digest(store_path) == before


def test_update_on_a_store_without_a_map_takes_the_first_drives_way(store_path, tmp_path, run_cli):
    with Store.open(store_path) as s:
        assert update.is_first(s, "d") and not update.has_map(s)
    r = run_cli("update", store_path, tmp_path / "missing.mp4", "--drive", "d", "--vehicle", "v")
    assert r.exit_code == 8 and "missing.mp4 does not exist" in r.output, r.output   # ingest's own refusal
    with Store.open(store_path) as s:
        assert s.head() == 0
    r = run_cli("update", store_path, "--manifest", store_path, "--drive", "d")
    assert r.exit_code == 2 and "not both" in r.output
    r = run_cli("update", store_path)
    assert r.exit_code == 2 and "--manifest" in r.output
