"""What the store must survive: bad files, crashes mid-write, two writers at once."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import HERE, VALIDATE_GPKG, file_digest, run_subprocess, sign

from mapstore.errors import ReadOnlyStore, StoreLocked
from mapstore.store.store import Store

WRITER = HERE / "helpers" / "slow_writer.py"


def _start_writer(store, n, marker, pause=0.0, release=None):
    args = [str(store), str(n), str(marker), str(pause)] + ([str(release)] if release else [])
    p = subprocess.Popen([sys.executable, str(WRITER), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not marker.exists():
        if p.poll() is not None:
            raise AssertionError(p.stderr.read().decode())
        assert time.time() < deadline, "writer never started writing"
        time.sleep(0.02)
    return p


@pytest.mark.parametrize("delay", [0.0, 0.3, 1.0])
def test_sigkill_mid_write_leaves_previous_version(store_path, tmp_path, delay):
    with Store.open(store_path, write=True) as s:
        with s.stage("before") as w:
            w.add("semantic_signs", [sign(i) for i in range(10)])
    marker = tmp_path / "marker"
    p = _start_writer(store_path, 400_000, marker, pause=0.01)
    time.sleep(delay)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    with Store.open(store_path, write=True) as s:  # the first writer rolls back the hot journal
        assert s.head() == 1
        assert s.count("semantic_signs") == 10
        assert [v["command"] for v in s.versions()] == ["init", "before"]
    con = sqlite3.connect(store_path)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("SELECT count(*) FROM rtree_semantic_signs_geom").fetchone()[0] == 10
    con.close()
    if VALIDATE_GPKG.exists():
        r = subprocess.run(["/usr/bin/python3", str(VALIDATE_GPKG), str(store_path)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def test_second_writer_waits_then_fails_clearly_and_reading_works(store_path, tmp_path):
    marker = tmp_path / "marker"
    release = tmp_path / "release"
    p = _start_writer(store_path, 5_000, marker, pause=0.0, release=release)  # holds the lock until released
    try:
        # reading while another process writes sees the previous version
        r = run_subprocess("info", store_path, "--json")
        assert r.returncode == 0, r.stderr
        assert '"version": 0' in r.stdout
        t0 = time.time()
        r = subprocess.run(
            [sys.executable, "-c",
             "import sys; from mapstore.store.store import Store\n"
             "from mapstore.errors import StoreLocked\n"
             "s = Store.open(sys.argv[1], write=True)\n"
             "try:\n"
             "    with s.stage('second'): pass\n"
             "except StoreLocked as e:\n"
             "    print(e); sys.exit(e.exit_code)\n",
             str(store_path)],
            capture_output=True, text=True, env=dict(os.environ, MAPSTORE_LOCK_TIMEOUT="0.5"))
        waited = time.time() - t0
        assert r.returncode == StoreLocked.exit_code, r.stderr
        assert "is being written by another process (waited 0.5 s); run the command again" in r.stdout
        assert waited < 20
    finally:
        release.write_text("go")
        p.wait(timeout=60)
    assert p.returncode == 0, p.stderr.read().decode()
    with Store.open(store_path) as s:
        assert s.head() == 1 and s.count("semantic_signs") == 5_000


def test_not_a_geopackage_is_untouched(tmp_path, run_cli):
    bad = tmp_path / "notes.gpkg"
    bad.write_text("this is not a database\n" * 10)
    before = file_digest(bad)
    r = run_cli("info", bad)
    assert r.exit_code == 4
    assert r.output.strip() == f"Error: {bad} is not a GeoPackage; give the path of a store made by mapstore init"
    assert file_digest(bad) == before and sorted(os.listdir(tmp_path)) == ["notes.gpkg"]


def test_other_tools_geopackage_is_refused_untouched(tmp_path, run_cli):
    import geopandas as gpd
    from shapely.geometry import Point

    other = tmp_path / "qgis_made.gpkg"
    gpd.GeoDataFrame({"name": ["a"]}, geometry=[Point(1, 2)], crs="EPSG:4326").to_file(other, layer="pois")
    before = file_digest(other)
    r = run_cli("diff", other, "--since", "0")
    assert r.exit_code == 4
    assert "is a GeoPackage made by another tool (no mapstore tables); create a store with: mapstore init" in r.output
    assert file_digest(other) == before


def test_missing_path(tmp_path, run_cli):
    r = run_cli("log", tmp_path / "nope.gpkg")
    assert r.exit_code == 3
    nope = tmp_path / "nope.gpkg"
    assert r.output.strip() == f"Error: no store at {nope}; create one with: mapstore init {nope}"


def test_init_refuses_existing_file(store_path, run_cli):
    before = file_digest(store_path)
    r = run_cli("init", store_path)
    assert r.exit_code == 2 and "already exists" in r.output
    assert file_digest(store_path) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_read_only_store_nonroot(store_path):  # pragma: no cover - skipped as root, whom file modes do not stop
    os.chmod(store_path, 0o444)
    with pytest.raises(ReadOnlyStore):
        Store.open(store_path, write=True)


def test_read_only_store(store_path, run_cli, tmp_path, monkeypatch):
    # Root ignores permission bits, so make the check see a read-only file as a user would.
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p,
                        mode: False if (mode & os.W_OK and Path(p) == store_path) else real_access(p, mode))
    before = file_digest(store_path)
    with pytest.raises(ReadOnlyStore, match="is read-only; make it writable"):
        Store.open(store_path, write=True)
    r = run_cli("info", store_path)  # reading a read-only store works
    assert r.exit_code == 0 and "version 0" in r.output
    assert file_digest(store_path) == before


def test_unknown_layer_and_version(store_path, run_cli, tmp_path):
    r = run_cli("export", store_path, "--layer", "signs", "-o", tmp_path / "x.geojson")
    assert r.exit_code == 3
    assert r.output.startswith("Error: no layer 'signs' in map.gpkg; layers are: geometric_cameras, ")
    assert not (tmp_path / "x.geojson").exists()
    r = run_cli("diff", store_path, "--since", "5")
    assert r.exit_code == 3
    assert r.output.strip() == "Error: no version 5 in map.gpkg; versions are 0 to 0 (see mapstore log)"


# a version commits only after both moves
@pytest.mark.parametrize("step,committed", [("journal", False), ("old-moved", False), ("new-moved", False),
                                            ("new-moved", True)])
def test_folder_swap_killed_at_any_step_is_undone_or_finished_on_open(tmp_path, step, committed):
    """A stage that replaces a folder beside the store (ingest --replace) killed between its moves and its
    commit: the next open puts the old images back if the version did not commit, else drops them."""
    from mapstore.store import folders

    store = tmp_path / "m.gpkg"
    folder = tmp_path / "m_frames"
    final, tmp, trash = folder / "d1", folder / ".d1.new", folder / ".d1.old"
    for folder, text in ((final, "old"), (tmp, "new")):
        folder.mkdir(parents=True)
        (folder / "000000.jpg").write_text(text)
    swap = folders.Swap(str(tmp), str(final), str(trash), had_final=True)
    folders.journal_path(store).write_text(json.dumps(dict(version=3, created="t", swaps=[vars(swap)])))
    if step != "journal":
        os.replace(final, trash)
    if step == "new-moved":
        os.replace(tmp, final)
    done = folders.recover(store, lambda v, c: committed and (v, c) == (3, "t"))
    assert done == ("finished" if committed else "undone")
    assert (final / "000000.jpg").read_text() == ("new" if committed else "old")
    assert not tmp.exists() and not trash.exists() and not folders.journal_path(store).exists()



def test_two_writers_and_five_readers_never_see_half_a_version(tmp_path):
    """bench/concurrency.py for a short while: writers wait for each other or give up with StoreLocked,
    readers (info, export, diff, QGIS or ogrinfo) only ever count whole versions, and the store stays whole."""
    # 6,000 signs: the readers' reads of the current state go through GDAL's Arrow reader (Store.read)
    r = subprocess.run([sys.executable, str(HERE.parent / "bench" / "concurrency.py"), "--seconds", "12",
                        "--base", "6000", "--work", str(tmp_path / "c")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    res = dict(kv.split("=") for kv in r.stdout.strip().splitlines()[-1].split()[1:])
    assert int(res["writes"]) >= 2 and int(res["reads"]) >= 4, r.stdout
    assert res["half_versions"] == "0" and res["read_errors"] == "0" and res["integrity"] == "1", r.stdout


def test_a_ctrl_c_while_the_filling_marker_is_written_leaves_no_marker(tmp_path, monkeypatch):
    """Ctrl-C lands after the marker file exists but before its text is in (what the Ctrl-C test's
    watcher can see): the marker goes all the same; one a killed process left half written goes on open."""
    from mapstore.store import folders

    store, folder = tmp_path / "m.gpkg", tmp_path / ".d1.ingest"
    folder.mkdir()
    real = Path.write_text

    def interrupted(self, text, *a, **k):
        real(self, "", *a, **k)
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", interrupted)
    with pytest.raises(KeyboardInterrupt), folders.filling(store, folder):
        pass
    monkeypatch.undo()
    assert list(tmp_path.glob(".m.gpkg.filling-*")) == []
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    left = tmp_path / f".m.gpkg.filling-{int(dead.stdout)}-1.json"
    left.write_text("")   # killed mid-write: no JSON, the pid only in the name
    folders._clear_abandoned(store)
    assert not left.exists()


def test_a_marker_of_another_host_with_the_same_pid_is_left_alone(tmp_path):
    """Workers in containers on one shared disk often have the same pids: a marker's name carries its host's
    tag, so one machine's half-filled folder is neither overwritten by nor cleared for another's process."""
    from mapstore.store import folders

    store = tmp_path / "m.gpkg"
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    folders_of = {}
    for who in ("this", "other"):
        host = None if who == "this" else "another-machine"
        folder = tmp_path / "m_frames" / f".d1-{who}.ingest"
        folder.mkdir(parents=True)
        marker = folders._filling_marker(store, dead, 1, host)
        folders._mark(marker, dead, folder, host)
        folders_of[who] = (folder, marker)
    assert folders_of["this"][1] != folders_of["other"][1]   # the same pid and thread, two markers
    half = folders._filling_marker(store, dead, 2, "another-machine")
    half.write_text("")   # another machine's process killed mid-write: only its name says whose it was
    folders._clear_abandoned(store)
    assert not folders_of["this"][0].exists() and not folders_of["this"][1].exists()   # a dead process here
    assert folders_of["other"][0].exists() and folders_of["other"][1].exists() and half.exists()
