"""update --manifest --engine dask: drives perceived in parallel on Dask worker processes, one writer
(issue 46). The workers are real processes of a local Dask cluster; one is killed mid-drive."""

import os
import signal
import threading
import time

import numpy as np
import pytest
from conftest import copy_store

from mapstore.errors import EXIT_DRIVES_FAILED, DrivesFailed
from mapstore.stages import update
from mapstore.store import folders
from mapstore.store.store import Store

# five frames a second of the small world's day 2: three drives of it, two vehicles on two days, are a batch
# the suite can afford that a worker can be killed in with drives still to come
DRIVES = [("a", "v2", "2026-03-02"), ("b", "v3", "2026-03-02"), ("c", "v2", "2026-03-03")]


def _manifest(path, world, rows, bad=None):
    day2 = world / "day2"
    lines = ["source,gps,drive,vehicle,date,fps"]
    for drive, vehicle, date in rows:
        source = bad if drive == "bad" else day2 / "video.mp4"
        lines.append(f"{source},{day2 / 'track.nmea'},{drive},{vehicle},{date},5")
    path.write_text("\n".join(lines) + "\n")
    return path


def _belief(path):
    """What a batch leaves that a serial run must equal: the changes, the map's signs and the belief, each
    as sorted (kind, class, status, east-west and north-south position in metres) rows."""
    out = {}
    with Store.open(path) as s:
        for layer, kind in (("changes", "change_type"), ("semantic_signs", "source"), ("temporary_signs", "status")):
            df = s.read(layer)
            lat0 = float(df.geometry.y.mean()) if len(df) else 0.0
            rows = [(str(r[kind]), r["sign_class"], float(r.geometry.x) * 111320 * np.cos(np.radians(lat0)),
                     float(r.geometry.y) * 110540) for _, r in df.iterrows()]
            out[layer] = sorted(rows)
        steps = [(v["command"], v["params"].get("drive") or v["params"].get("after_drive")) for v in s.versions()]
    return out, steps


def _same(a, b, tol_m=0.001):
    assert a.keys() == b.keys()
    for layer in a:
        assert len(a[layer]) == len(b[layer]), (layer, a[layer], b[layer])
        for x, y in zip(a[layer], b[layer]):
            assert x[:2] == y[:2], (layer, x, y)
            assert abs(x[2] - y[2]) < tol_m and abs(x[3] - y[3]) < tol_m, (layer, x, y)


def _kill_when_paused(flag, killed):
    """Wait for a worker to pause at the flag (it writes its pid there) and SIGKILL it."""
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if flag.exists() and flag.read_text().strip():
            pid = int(flag.read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.05)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    clusters = []

    def start(**env):
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)   # the worker processes are spawned with this process's environment
        try:
            c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        clusters.append(c)
        return c

    yield start
    for c in clusters:
        c.close()


def test_a_batch_on_two_worker_processes_equals_the_serial_run_though_a_worker_is_killed_mid_drive(
        trained, small_world, tmp_path, cluster, run_cli):
    """Three drives, two vehicles on two days: perceived in two worker processes, one of them SIGKILLed after it has
    staged and perceived its drive. The drive runs again on another worker; the store gets each drive's five
    versions once, in the manifest's order, and the same changes, signs and belief as the serial run."""
    manifest = _manifest(tmp_path / "night.csv", small_world, DRIVES)
    serial = copy_store(trained, tmp_path / "serial")
    with Store.open(serial, write=True) as s:
        update.run_manifest(s, manifest, engine="local")
    flag = tmp_path / "paused"
    c = cluster(MAPSTORE_PAUSE_AT=f"perceive:{flag}")
    par = copy_store(trained, tmp_path / "dask")
    killed = []
    killer = threading.Thread(target=_kill_when_paused, args=(flag, killed), daemon=True)
    killer.start()
    with Store.open(par, write=True) as s:
        done = update.run_manifest(s, manifest, engine="dask", scheduler=c.scheduler_address)
    killer.join(timeout=5)
    assert killed, "no worker reached the pause point"
    assert [r["drive"] for r, _ in done] == [d for d, _, _ in DRIVES]
    workers = {rep["observe"]["worker"] for _, rep in done}
    assert all(rep["observe"]["worker_peak_mb"] > 0 for _, rep in done)
    assert all(not w.endswith(f":{killed[0]}") for w in workers)   # the killed worker's drive was done again
    a, serial_steps = _belief(serial)
    b, par_steps = _belief(par)
    _same(a, b)
    assert a["changes"], "the batch found no change to compare"
    assert par_steps == serial_steps   # each drive's five versions once, in the manifest's order
    assert par_steps[-len(DRIVES) * len(update.STEPS):] == [(step, d) for d, _, _ in DRIVES for step in update.STEPS]
    # nothing half-written: no staged folder, no marker, no journal beside the store
    assert not list((tmp_path / "dask").glob(".*")) and not list(folders.frames_root(par).glob(".*"))


def test_a_bad_video_in_row_k_is_reported_and_the_rest_are_done(trained, small_world, tmp_path, run_cli):
    """Row 3 is not a video: rows 2 and 4 are done, row 3 is named with exit code 11; the same manifest again
    skips the drives done and fails row 3 again, writing nothing."""
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    manifest = _manifest(tmp_path / "night.csv", small_world, [DRIVES[0], ("bad", "v9", "2026-03-02"), DRIVES[1]],
                         bad=bad)
    path = copy_store(trained, tmp_path / "b")
    r = run_cli("update", path, "--manifest", manifest, "--engine", "dask", "--workers", "2", "-q")
    assert r.exit_code == EXIT_DRIVES_FAILED, r.output
    assert "1 of the 3 drives failed: line 3 (drive bad): bad.mp4" in r.output, r.output
    assert "update a (later drive)" in r.output and "update b (later drive)" in r.output
    with Store.open(path) as s:
        head = s.head()
        drives = set(s.read("drives")["drive"])
    assert {"a", "b"} <= drives and "bad" not in drives
    r = run_cli("update", path, "--manifest", manifest, "--engine", "dask", "--workers", "2", "-q")
    assert r.exit_code == EXIT_DRIVES_FAILED and "line 3 (drive bad)" in r.output, r.output
    assert "update a (later drive): ingest done before; detect done before; observe done before" in r.output
    with Store.open(path) as s:
        assert s.head() == head
    # the library says the same with the rows that failed
    with Store.open(path, write=True) as s, pytest.raises(DrivesFailed) as e:
        update.run_manifest(s, manifest, engine="local")
    assert [row["drive"] for row, _ in e.value.failed] == ["bad"]
    assert str(e.value).count("line 3") == 1 and "bad.mp4" in str(e.value), str(e.value)
