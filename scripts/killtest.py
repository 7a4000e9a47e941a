"""Kill every writing stage at random points and check that the store survives each kill.

    python scripts/killtest.py [--kills 10] [--stages all|ingest,detect,...] [--work out/killtest] [--seed 0]

(the default stages: every writing stage but reconstruct, whose runs are minutes; --stages all adds it)

The pipeline runs once on a small synthetic world (mapstore synth), and the store with its frame folders
is kept as it was before each stage. Then, for each stage, the stage runs on a copy of that snapshot as a
user runs it (the mapstore command) and is SIGKILLed at random points, half of them anywhere in the run
and half inside its write transaction (while SQLite's journal exists). After each kill:

- SQLite's ``PRAGMA integrity_check`` and GDAL's GeoPackage validator are clean;
- the store is at the previous version or the previous + 1, never between: at the previous version every
  table holds exactly the rows of the snapshot, at the next one exactly the rows a run to the end wrote
  (``update``, which writes five versions, is at one of the versions a run to the end wrote, in order);
- the frame folders beside the store hold exactly the images the current frames rows name (none missing,
  none orphaned) once the store has been opened, as any next command opens it;

and the stage is started again (and killed again), until the last start runs to the end and must succeed
with the rows of a full run. It prints kills tried / survived per stage and ends with a ``result:`` line.
"""

import argparse
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from mapstore.store import gpkg
from mapstore.store import integrity as store_integrity
from mapstore.store.store import Store

VALIDATE_GPKG = Path("/usr/lib/python3/dist-packages/osgeo_utils/samples/validate_gpkg.py")
EXE = str(Path(sys.executable).parent / "mapstore")

# (name, mapstore arguments after the store): the pipeline in the demo's order
CHAIN = [
    ("ingest", ["ingest", "{map}", "{world}/day1/video.mp4", "--gps", "{world}/day1/track.gpx", "--drive", "day1",
                "--vehicle", "v1", "-q"]),
    # chunks of 50 key frames: the kills reach chunk merging and each chunk's geo-registration too
    ("reconstruct", ["reconstruct", "{map}", "--drive", "day1", "--chunk-frames", "50"]),
    ("ingest-day2", ["ingest", "{map}", "{world}/day2/video.mp4", "--gps", "{world}/day2/track.nmea", "--drive",
                     "day2", "--vehicle", "v2", "-q"]),
    ("georegister", ["georegister", "{map}", "--drive", "day2"]),
    ("detect", ["detect", "{map}", "--drive", "day1", "-q"]),
    ("build-map", ["build-map", "{map}", "-q"]),
    ("train-localizer", ["train", "localizer", "{map}", "--epochs", "4", "-q"]),
    ("detect-day2", ["detect", "{map}", "--drive", "day2", "-q"]),
    ("observe", ["observe", "{map}", "--drive", "day2", "-q"]),
    ("detect-changes", ["detect-changes", "{map}", "--drive", "day2"]),
    ("promote", ["promote", "{map}", "--min-vehicles", "1", "--min-days", "1"]),
    ("edit", ["edit", "{map}", "--layer", "drives", "--feature", "1", "--set", "camera=dashcam-a"]),
    # a later drive through the five steps of update, each its own version: a kill leaves the store at one of
    # them, and the next start carries on from there to the rows of a run without kills
    ("update", ["update", "{map}", "{world}/day2/video.mp4", "--gps", "{world}/day2/track.nmea", "--drive", "day2u",
                "--vehicle", "v3", "--min-vehicles", "1", "--min-days", "1", "-q"]),
]
# stages whose killing is the same code as another one's (the second ingest and detect)
SAME_AS = {"ingest-day2": "ingest", "detect-day2": "detect"}


def copy_store(src_dir, dst_dir):
    if dst_dir.exists():
        shutil.rmtree(dst_dir)
    shutil.copytree(src_dir, dst_dir)
    return gpkg_in(dst_dir)


def gpkg_in(folder):
    """The store of a snapshot folder (the store and its frames folder, named as they were made)."""
    (path,) = Path(folder).glob("*.gpkg")
    return path


def state(path):
    """Every table's row count and the store's versions, read with plain SQLite."""
    con = sqlite3.connect(path)
    try:
        tables = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' "
            "AND name NOT LIKE 'rtree_%' ORDER BY name")]
        counts = {t: con.execute(gpkg.ddl("SELECT count(*) FROM {t}", t=t)).fetchone()[0] for t in tables}
        versions = [r[0] for r in con.execute("SELECT command FROM versions ORDER BY id")]
        return counts, versions
    finally:
        con.close()


def frame_problems(path):
    """Images missing for current frames rows, images no current row names, and leftovers of moves."""
    with Store.open(path) as s:
        rows = s.read("frames")
        root = s.root
    named = {str((root / p).resolve()) for p in rows["image"]}
    missing = [p for p in sorted(named) if not Path(p).exists()]
    problems = [f"{len(missing)} images missing, e.g. {missing[0]}"] if missing else []
    folder = root / f"{path.stem}_frames"
    orphans = [f for f in folder.rglob("*") if f.is_file() and str(f.resolve()) not in named] if folder.exists() else []
    if orphans:
        problems.append(f"{len(orphans)} orphan images, e.g. {orphans[0].relative_to(root)}")
    if (root / f".{path.name}.folders-journal.json").exists():
        problems.append("folder journal left after open")
    return problems


def integrity(path):
    con = sqlite3.connect(path)
    try:
        ok = con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        fk = not con.execute("PRAGMA foreign_key_check").fetchall()
    finally:
        con.close()
    problems = [] if ok else ["integrity_check failed"]
    problems += [] if fk else ["foreign_key_check failed"]
    found = store_integrity.check(path, full=True)   # what mapstore info --check --full finds
    problems += found["sqlite"] + found["rtree"] + found["versions"]
    if VALIDATE_GPKG.exists():
        r = subprocess.run(["/usr/bin/python3", str(VALIDATE_GPKG), str(path)], capture_output=True, text=True)
        if r.returncode != 0:
            problems.append("validate_gpkg: " + (r.stdout + r.stderr).strip()[-300:])
    return problems


def start(args, path, world):
    argv = [EXE] + [a.format(map=path, world=world) for a in args]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def reference(args, snap, work, world):
    """A run to the end on a copy: its time, the time its write transaction held the journal, its rows."""
    path = copy_store(snap, work)
    journal = Path(str(path) + "-journal")
    t0 = time.time()
    p = start(args, path, world)
    first = last = None
    while p.poll() is None:
        if journal.exists():
            first = first or time.time()
            last = time.time()
        time.sleep(0.005)
    total = time.time() - t0
    if p.returncode != 0:
        raise SystemExit(f"{args[0]} failed on its own: {p.stderr.read().decode()[-2000:]}")
    window = (first - t0, (last - first) if first else 0.0) if first else (total * 0.9, total * 0.1)
    return total, window, state(path)


def kill_once(args, path, world, when, in_tx, window):
    """Start the stage and SIGKILL it ``when`` seconds after the start (or after its journal appears)."""
    journal = Path(str(path) + "-journal")
    p = start(args, path, world)
    t0 = time.time()
    if in_tx:
        deadline = t0 + max(60.0, 3 * window[0] + 30)
        while not journal.exists() and p.poll() is None and time.time() < deadline:
            time.sleep(0.002)
        t0 = time.time()
    while time.time() - t0 < when and p.poll() is None:
        time.sleep(0.002)
    finished = p.poll() is not None
    if not finished:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    return not finished, p.returncode


# starts of one kill that may end before it: each retry kills at most half as late as the last try did
RETRIES = 3

# stages whose full runs differ in their rows from run to run (COLMAP's threads): after a kill, the next
# version must hold rows in the same tables as a full run, not the same number of them
NONDETERMINISTIC = {"reconstruct"}


def _tables(counts):
    return {t for t, n in counts.items() if n}


def run_stage(name, args, snap, work, world, kills, rng):
    same = (lambda a, b: a == b) if name not in NONDETERMINISTIC else (lambda a, b: _tables(a) == _tables(b))
    total, window, ref = reference(args, snap, work / f"{name}-ref", world)
    before = state(gpkg_in(snap))
    steps = ref[1][len(before[1]):]       # the versions a run to the end writes (one, or update's five)
    path = copy_store(snap, work / f"{name}-kill")
    tried = survived = 0
    in_tx_hits = 0
    failures = []
    for k in range(kills):
        in_tx = k % 2 == 1
        bound = window[1] if in_tx else total
        for _ in range(RETRIES + 1):
            when = rng.uniform(0.0, bound)
            killed, rc = kill_once(args, path, world, when, in_tx, window)
            if killed:
                break
            # it ran to the end first (a less loaded core than the reference run's): the next start has
            # nothing left to do, so start again from the snapshot and kill earlier
            if rc != 0:
                failures.append(f"kill {k}: ended with exit {rc} before the kill")
            path = copy_store(snap, work / f"{name}-kill")
            bound = when / 2
        if not killed:
            continue
        tried += 1
        problems = integrity(path)
        counts, versions = state(path)
        if versions == before[1]:
            if counts != before[0]:
                problems.append("at the previous version but rows differ: "
                                + ", ".join(t for t in counts if counts[t] != before[0].get(t)))
        elif versions == ref[1]:
            in_tx_hits += 1
            if not same(counts, ref[0]):
                problems.append("at the next version but rows differ from a full run: "
                                + ", ".join(t for t in counts if counts[t] != ref[0].get(t)))
        elif not any(versions == before[1] + steps[:k] for k in range(1, len(steps))):
            problems.append(f"versions {versions[len(before[1]):]} after the kill")
        problems += frame_problems(path)
        if problems:
            failures.append(f"kill {k} ({'in the transaction' if in_tx else 'anywhere'}, {when:.2f} s): "
                            + "; ".join(problems))
        else:
            survived += 1
        if versions == ref[1]:         # it committed just before the kill: start again from the snapshot
            path = copy_store(snap, work / f"{name}-kill")
    # the last start runs to the end
    p = start(args, path, world)
    _, err = p.communicate()
    counts, versions = state(path)
    if p.returncode != 0:
        failures.append(f"the run after the kills failed: {err.decode()[-500:]}")
    elif versions != ref[1] or not same(counts, ref[0]):
        failures.append("the run after the kills wrote other rows than a full run")
    failures += [f"after the last run: {x}" for x in integrity(path) + frame_problems(path)]
    return dict(stage=name, seconds=total, kills=tried, survived=survived, committed_before_kill=in_tx_hits,
                failures=failures)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=10, help="Kills per stage.")
    ap.add_argument("--stages", default="default",
                    help="Comma-separated stage names; default: every writing stage but reconstruct (a run of it "
                         "is minutes: name it, or give all).")
    ap.add_argument("--work", type=Path, default=Path("out/killtest"))
    ap.add_argument("--world", type=Path, default=None, help="A world written by mapstore synth (default: made).")
    ap.add_argument("--seed", type=int, default=0, help="Seed of the kill times.")
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    world = a.world or a.work / "world"
    if not (world / "world.json").exists():
        subprocess.run([EXE, "synth", str(world), "--seed", "5", "--length-m", "160", "--width", "640", "--height",
                        "360", "--labels-every", "0", "-q", "--overwrite"], check=True)
    want = ([s for s, _ in CHAIN if a.stages == "all" or s != "reconstruct"] if a.stages in ("all", "default")
            else a.stages.split(","))
    unknown = [s for s in want if s not in dict(CHAIN)]
    if unknown:
        raise SystemExit(f"unknown stage(s) {', '.join(unknown)}; stages are: {', '.join(s for s, _ in CHAIN)}")
    rng = random.Random(a.seed)
    base = a.work / "chain"
    if base.exists():
        shutil.rmtree(base)
    base.mkdir()
    subprocess.run([EXE, "init", str(base / "map.gpkg")], check=True, capture_output=True)
    results = []
    last = max(i for i, (s, _) in enumerate(CHAIN) if s in want or any(SAME_AS.get(w) == s for w in want))
    for name, args in CHAIN[: last + 1]:
        if name in want and name not in SAME_AS:
            snap = a.work / f"snap-{name}"
            if snap.exists():
                shutil.rmtree(snap)
            shutil.copytree(base, snap)
            r = run_stage(name, args, snap, a.work, world, a.kills, rng)
            results.append(r)
            print(f"{name:16s} {r['seconds']:6.1f} s  kills {r['kills']:3d}  survived {r['survived']:3d}"
                  f"  (committed just before the kill: {r['committed_before_kill']})", flush=True)
            for f in r["failures"]:
                print(f"    {f}", flush=True)
        p = subprocess.run([EXE] + [x.format(map=base / "map.gpkg", world=world) for x in args],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"the chain stopped at {name}: {p.stderr[-2000:]}")
    kills = sum(r["kills"] for r in results)
    survived = sum(r["survived"] for r in results)
    clean = all(not r["failures"] for r in results)
    print(f"result: stages={len(results)} kills={kills} survived={survived} clean={int(clean)}")
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
