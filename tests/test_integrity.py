"""A damaged store is named, never crashed on and never written to; ``info --check`` finds the damage.

Three kinds of damage, as they happen: a file cut short (a failed copy, a full disk elsewhere), pages
overwritten (a bad sector, a stray write), and a row edited by hand past the edit triggers.
"""

import hashlib
import json
import sqlite3

import numpy as np
import pytest
import shapely
from conftest import sign

from mapstore import errors
from mapstore.stages import ingest
from mapstore.store import gpkg, integrity
from mapstore.store.store import Store


@pytest.fixture
def big_store(tmp_path):
    """A store of a few MB: 20,000 points and a map of 300 signs over three versions."""
    path = tmp_path / "m.gpkg"
    rng = np.random.default_rng(5)
    with Store.create(path) as s:
        with s.stage("reconstruct") as w:
            n = 20_000
            pts = shapely.points(13.0 + rng.random(n) * 0.01, 52.0 + rng.random(n) * 0.01, np.full(n, 40.0))
            w.add("geometric_points", [dict(geometry=p, color_r=1, color_g=2, color_b=3, error=0.5, track_length=3,
                                            local_x=0.0, local_y=0.0, local_z=0.0) for p in pts])
        with s.stage("build-map") as w:
            ids = w.add("semantic_signs", [dict(sign(i), color="red", date_detected="2026-05-01", method="points")
                                           for i in range(300)])
        with s.stage("promote") as w:
            w.remove("semantic_signs", ids[:10])
    return path


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_damaged(r, path):
    assert r.exit_code == errors.EXIT_DAMAGED == 10, r.output
    lines = [l for l in r.output.splitlines() if l.startswith("Error:")]
    assert len(lines) == 1 and f"{path} is damaged" in lines[0] and "info" in lines[0] and "--check" in lines[0]
    assert "Traceback" not in r.output


def test_a_sound_store_checks_clean(big_store, run_cli):
    assert integrity.check(big_store) == dict(sqlite=[], rtree=[], versions=[],
                                              checked=["quick_check", "rtree", "versions"])
    r = run_cli("info", big_store, "--check", "--full")
    assert r.exit_code == 0 and "check: the file is sound (integrity_check, rtree, versions)" in r.output


def test_a_truncated_store_is_named_by_every_command_and_never_written(big_store, tmp_path, run_cli):
    cut = tmp_path / "cut.gpkg"
    data = big_store.read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    before = _digest(cut)
    for args in (["info"], ["log"], ["export", "--layer", "semantic_signs", "-o", tmp_path / "s.geojson"],
                 ["diff", "--since", "0"], ["promote"], ["edit", "--layer", "semantic_signs", "--feature", "20",
                                                         "--delete"]):
        r = run_cli(args[0], cut, *args[1:])
        _assert_damaged(r, cut)
        assert _digest(cut) == before, args   # nothing written, not even by opening
    r = run_cli("info", cut, "--check")
    _assert_damaged(r, cut)
    assert "check: SQLite" in r.output


def test_overwritten_pages_are_found_and_stop_every_write(big_store, tmp_path, run_cli):
    bad = tmp_path / "bad.gpkg"
    data = bytearray(big_store.read_bytes())
    page = 4096
    rng = np.random.default_rng(1)
    for k in (len(data) // page // 2, len(data) // page // 2 + 3):   # two pages in the middle of the file
        data[k * page:(k + 1) * page] = rng.integers(0, 256, page, dtype=np.uint8).tobytes()
    bad.write_bytes(bytes(data))
    found = integrity.check(bad)
    assert found["sqlite"] and all(l.startswith("SQLite") for l in found["sqlite"])
    before = _digest(bad)
    r = run_cli("info", bad, "--check")
    _assert_damaged(r, bad)
    assert "check: SQLite" in r.output
    r = run_cli("promote", bad)
    _assert_damaged(r, bad)
    assert _digest(bad) == before


def _edit_past_the_triggers(path, sql):
    """A hand edit of the versions' own columns, by a tool that writes mapstore's marker (as no client should)."""
    con = sqlite3.connect(path)
    gpkg.register_functions(con)   # the R-tree's triggers call the GeoPackage functions
    con.execute("INSERT INTO mapstore_writing (command) VALUES ('by hand')")
    con.execute(sql)
    con.execute("DELETE FROM mapstore_writing")
    con.commit()
    con.close()


def test_rows_edited_past_the_versions_rules_are_found(big_store, run_cli):
    # a removed feature alive again in the store's past; a row added at version 99
    _edit_past_the_triggers(big_store, "UPDATE semantic_signs_past SET v_removed = NULL WHERE feature_id = 1")
    _edit_past_the_triggers(big_store, "UPDATE semantic_signs SET v_added = 99 WHERE feature_id = 50")
    # a state of feature 60 in its past that overlaps its current one (both alive at version 2)
    _edit_past_the_triggers(big_store, "INSERT INTO semantic_signs_past (fid, feature_id, v_added, v_removed, "
                                       "sign_class) VALUES (100000, 60, 2, 3, 'regulatory--stop--g1')")
    found = integrity.check(big_store)
    assert found["sqlite"] == [] and found["rtree"] == []
    assert "semantic_signs: 1 row(s) added at a version the store does not have" in found["versions"]
    assert "semantic_signs: 1 state(s) in semantic_signs_past that no version ended" in found["versions"]
    assert any(l.startswith("semantic_signs: feature 60 has two states alive at once") for l in found["versions"])
    r = run_cli("info", big_store, "--check")
    _assert_damaged(r, big_store)
    assert "check: semantic_signs: 1 row(s) added at a version the store does not have" in r.output


def test_an_r_tree_missing_entries_is_found(big_store, run_cli):
    con = sqlite3.connect(big_store)
    con.execute("DELETE FROM rtree_geometric_points_geom WHERE id <= 5")
    con.commit()
    con.close()
    found = integrity.check(big_store)
    assert "geometric_points: 5 feature(s) with a geometry missing from its R-tree rtree_geometric_points_geom" \
        in found["rtree"]
    _assert_damaged(run_cli("info", big_store, "--check"), big_store)


def test_the_damage_test_is_not_blind(big_store, tmp_path):
    """The checks see what they are meant to: an untouched copy is clean, a cut copy is not."""
    copy = tmp_path / "copy.gpkg"
    copy.write_bytes(big_store.read_bytes())
    assert not any(integrity.check(copy)[k] for k in ("sqlite", "rtree", "versions"))
    copy.write_bytes(big_store.read_bytes()[:-4096 * 50])
    assert integrity.check(copy)["sqlite"]


@pytest.fixture
def ingested(small_world, tmp_path):
    """A store with one drive of a few frames, as a stranger might hand it over."""
    path = tmp_path / "s" / "m.gpkg"
    path.parent.mkdir()
    with Store.create(path) as s:
        ingest.run(s, small_world / "day1" / "video.mp4", "d1", "v1", gps=small_world / "day1" / "track.gpx", fps=1)
    return path


def _set_image(path, value):
    con = sqlite3.connect(path)
    gpkg.register_functions(con)
    con.execute("UPDATE frames SET image = ? WHERE frame_index = 2", (value,))
    con.commit()
    con.close()


@pytest.mark.parametrize("name", ["../../outside/000002.jpg", "/etc/000002.jpg", "m_frames/d1/../../000002.jpg"])
def test_a_row_naming_a_file_outside_the_store_is_refused(ingested, run_cli, name):
    _set_image(ingested, name)
    for args in (["info", ingested, "--check"], ["detect", ingested, "--drive", "d1"],
                 ["reconstruct", ingested, "--drive", "d1"]):
        r = run_cli(*args)
        assert r.exit_code == errors.EXIT_BAD_INPUT, (args, r.output)
        assert f"names the file {name}, outside its own folder m_frames/" in r.output and "Traceback" not in r.output


def test_a_link_out_of_the_frames_folder_is_refused(ingested, tmp_path, run_cli):
    outside = tmp_path / "secret.jpg"
    outside.write_bytes((ingested.parent / "m_frames" / "d1" / "000002.jpg").read_bytes())
    image = ingested.parent / "m_frames" / "d1" / "000002.jpg"
    image.unlink()
    image.symlink_to(outside)
    r = run_cli("detect", ingested, "--drive", "d1")
    assert r.exit_code == errors.EXIT_BAD_INPUT and "m_frames/d1/000002.jpg, outside its own folder" in r.output


def test_a_strangers_journal_or_marker_moves_and_removes_nothing(ingested, tmp_path, run_cli):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("mine")
    marker = ingested.with_name(f".{ingested.name}.filling-999999-1.json")   # a dead process's marker
    marker.write_text(json.dumps(dict(pid=999999, folder=str(victim))))
    r = run_cli("info", ingested)
    assert r.exit_code == errors.EXIT_BAD_INPUT and f"names {victim}, outside the store's folder" in r.output
    assert (victim / "keep.txt").read_text() == "mine" and marker.exists()
    marker.unlink()
    journal = ingested.with_name(f".{ingested.name}.folders-journal.json")
    journal.write_text(json.dumps(dict(version=99, created="x", swaps=[dict(
        tmp=str(tmp_path / "nowhere"), final=str(victim), trash=str(tmp_path / "gone"), had_final=True)])))
    r = run_cli("info", ingested)
    assert r.exit_code == errors.EXIT_BAD_INPUT and "outside the store's folder" in r.output
    assert (victim / "keep.txt").read_text() == "mine" and not (tmp_path / "gone").exists()
    journal.unlink()
    assert run_cli("info", ingested, "--check").exit_code == 0   # the store itself is sound
