"""Every refusal exits with the code the docs promise, for every command that takes a store.

The list of exit codes in docs/cli.md is a contract scripts rely on (`if [ $? -eq 6 ]; then retry`),
so the codes are read from that page itself, not repeated here.
"""

import os
import re
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest
from conftest import HERE, file_digest, mapstore_exe, sign

from mapstore import errors
from mapstore.store.store import Store

ROOT = HERE.parent
WORLD = ROOT / "sample_data" / "world"

# every command that opens a store, with the least arguments that get it to open the store
READERS = {
    "info": [],
    "log": [],
    "diff": ["--since", "0"],
    "export": ["--layer", "semantic_signs", "--format", "geojson", "-o", "{tmp}/out.geojson"],
    "evaluate": ["--truth", str(WORLD / "truth")],
    "export-colmap": ["{tmp}/colmap"],
}
WRITERS = {
    "ingest": [str(WORLD / "day1" / "video.mp4"), "--gps", str(WORLD / "day1" / "track.gpx"),
               "--drive", "day1", "--vehicle", "car"],
    "edit": ["--layer", "semantic_signs", "--feature", "1", "--delete"],
    "build-map": [],
    "detect": ["--drive", "day1"],
    "observe": ["--drive", "day1"],
    "detect-changes": ["--drive", "day1"],
    "promote": [],
    "georegister": ["--drive", "day1"],
    "reconstruct": ["--drive", "day1"],
    "train localizer": [],
    "update": [str(WORLD / "day2" / "video.mp4"), "--gps", str(WORLD / "day2" / "track.nmea"),
               "--drive", "day2", "--vehicle", "car"],
}
COMMANDS = {**READERS, **WRITERS}


def documented_codes():
    """{name: code} from docs/cli.md's 'exit code (2 usage, 3 not found, ...)' sentence."""
    text = " ".join((ROOT / "docs" / "cli.md").read_text().split())
    m = re.search(r"exit code \(([^)]*)\)", text)
    assert m, "docs/cli.md no longer lists the exit codes"
    return {name.strip(): int(code) for code, name in re.findall(r"(\d+) ([A-Za-z -]+?)(?:,|$)", m.group(1))}


def test_the_docs_list_the_codes_the_code_uses():
    codes = documented_codes()
    assert codes["usage"] == errors.EXIT_USAGE == 2
    assert codes["not found"] == errors.EXIT_NOT_FOUND
    assert codes["not a mapstore GeoPackage"] == errors.EXIT_BAD_STORE
    assert codes["store too new"] == errors.EXIT_STORE_TOO_NEW
    assert codes["locked"] == errors.EXIT_LOCKED
    assert codes["read-only"] == errors.EXIT_READ_ONLY
    assert codes["bad input"] == errors.EXIT_BAD_INPUT
    assert codes["stage failed"] == errors.EXIT_STAGE_FAILED
    assert codes["store damaged"] == errors.EXIT_DAMAGED   # tests/test_integrity.py runs every command on one
    assert codes["some drives failed"] == errors.EXIT_DRIVES_FAILED   # update --manifest (tests/test_batch.py)
    assert codes["interrupted"] == errors.EXIT_INTERRUPTED
    # and every error class carries one of them (none falls back to a bare 1)
    classes = [c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, errors.MapstoreError)]
    assert {c.exit_code for c in classes if c is not errors.MapstoreError} <= set(codes.values())


def _run(run_cli, cmd, store, tmp_path):
    args = [a.replace("{tmp}", str(tmp_path)) for a in COMMANDS[cmd]]
    return run_cli(*cmd.split(), store, *args)


def _assert_refused(r, code, msg):
    assert r.exit_code == code, (r.exit_code, r.output)
    assert msg in r.output and "Traceback" not in r.output, r.output
    errors_said = [l for l in r.output.splitlines() if "Error" in l]
    assert errors_said == [r.output.strip().splitlines()[-1]], r.output   # one line, last, no stack


def _too_new(p):
    con = sqlite3.connect(p)
    con.execute("INSERT INTO mapstore_migrations VALUES ('9999_from_the_future', '2030-01-01T00:00:00Z')")
    con.commit()
    con.close()


@pytest.mark.parametrize("cmd", list(COMMANDS))
def test_store_problems_exit_with_the_readme_code_for_every_command(cmd, tmp_path, run_cli):
    codes = documented_codes()
    missing = tmp_path / "nope.gpkg"
    _assert_refused(_run(run_cli, cmd, missing, tmp_path), codes["not found"], "no store at")
    assert not missing.exists()
    text = tmp_path / "notes.gpkg"
    text.write_text("not a database\n")
    _assert_refused(_run(run_cli, cmd, text, tmp_path), codes["not a mapstore GeoPackage"], "is not a GeoPackage")
    newer = tmp_path / "newer.gpkg"
    Store.create(newer).close()
    _too_new(newer)
    _assert_refused(_run(run_cli, cmd, newer, tmp_path), codes["store too new"], "written by a newer mapstore")


@pytest.mark.parametrize("cmd", list(WRITERS))
def test_a_read_only_store_exits_7_for_every_writing_command(cmd, tmp_path, run_cli, monkeypatch):
    p = tmp_path / "map.gpkg"
    Store.create(p).close()
    real_access = os.access   # root ignores permission bits: make the check see what a user would
    monkeypatch.setattr(os, "access",
                        lambda q, mode: False if (mode & os.W_OK and Path(q) == p) else real_access(q, mode))
    _assert_refused(_run(run_cli, cmd, p, tmp_path), documented_codes()["read-only"], "is read-only")


@pytest.mark.parametrize("cmd", ["edit", "ingest"])
def test_a_store_another_process_writes_exits_6(cmd, tmp_path, run_cli, monkeypatch):
    p = tmp_path / "map.gpkg"
    Store.create(p).close()
    with Store.open(p, write=True) as s, s.stage("signs") as w:
        w.add("semantic_signs", [sign(1)])
    monkeypatch.setenv("MAPSTORE_LOCK_TIMEOUT", "0.2")
    holder = sqlite3.connect(p)
    holder.execute("BEGIN IMMEDIATE")   # another writer in the middle of its transaction
    try:
        _assert_refused(_run(run_cli, cmd, p, tmp_path), documented_codes()["locked"],
                        "is being written by another process")
    finally:
        holder.rollback()
        holder.close()
    with Store.open(p) as s:
        assert s.head() == 1 and s.count("semantic_signs") == 1


@pytest.mark.parametrize("point,ignored", [("filling", False), ("stage", False), ("stage", True)])
def test_ctrl_c_mid_stage_exits_130_and_keeps_the_previous_version(tmp_path, tmp_path_factory, point, ignored):
    """Ctrl-C while ingest decodes frames into its folder (``filling``) and inside its write transaction
    (``stage``). The stage waits at that step (folders.pause_point) until the signal comes, so the
    signal cannot land before or after the step however busy the cores are; also where the test itself
    runs with SIGINT ignored (``ignored``: a background job), which the process would inherit."""
    p = tmp_path / "map.gpkg"
    Store.create(p).close()
    before = file_digest(p)
    flag = tmp_path_factory.mktemp("pause") / "paused"
    env = dict(os.environ, MAPSTORE_PAUSE_AT=f"{point}:{flag}")
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignored else None
    proc = subprocess.Popen([mapstore_exe(), "ingest", str(p), *WRITERS["ingest"]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=ignore)
    deadline = time.time() + 300   # only a bound on a broken run: the wait ends when the stage says it waits
    while not flag.exists() or not flag.read_text():
        assert proc.poll() is None and time.time() < deadline, proc.communicate()
        time.sleep(0.02)
    assert int(flag.read_text()) == proc.pid
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == documented_codes()["interrupted"], err
    assert "Interrupted: nothing was written; the store is at its previous version." in err
    assert "Traceback" not in err
    assert file_digest(p) == before
    assert [f for f in tmp_path.rglob("*") if f.is_file()] == [p]   # no half-decoded frame, no marker
