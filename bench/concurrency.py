"""Two writers and five readers on one store at once, for a minute.

    python bench/concurrency.py [--seconds 60] [--lock-timeout 1.0] [--base 200] [--work out/concurrency]

Writers are two processes that run stages in a loop, each stage one version that adds 50 signs and removes
10, holding its transaction open for 0.1-1.5 s (a long stage), so the other writer has to wait for the
lock and sometimes gives up after MAPSTORE_LOCK_TIMEOUT (exit 6 in the CLI: "being written by another
process"). Readers are the user's commands, run over and over: ``mapstore info --json``, ``mapstore
export`` (GeoJSON, and GeoPackage: from ``--base`` 5,000 signs its read goes through GDAL's Arrow
reader), ``mapstore diff --since 1 --format json``, and a QGIS render of
``semantic_signs_current`` (GDAL's ogrinfo where QGIS is missing).

Every version adds 40 signs net, so a reader that saw half a version would count a number of signs that
is not the first count plus a multiple of 40. The bench prints operations, waits and failures of each
writer and reader, the store's integrity, and ends with a ``result:`` line; it exits 1 on any half
version a locking reader saw, on a read error, or on corruption.

QGIS is counted apart. With GDAL 3.4.2 or later it opens a GeoPackage it only reads with GDAL's
``NOLOCK=ON`` (QgsOgrProviderUtils::GDALOpenWrapper), taking no SQLite lock, so that it never blocks a
writer; a render that reads pages while a stage commits may then count or draw a torn state. Such a
read is ``torn`` (the QGIS reader's count or its drawn features not a whole version): reported, not a
failure, since the store's own readers and every client that locks (ogrinfo, fiona, the CLI) never see
one, and the next render shows the committed version.
"""

import argparse
import json
import os
import random
import shutil
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyogrio
from shapely.geometry import Point

from mapstore.errors import StoreLocked
from mapstore.store.store import Store

EXE = str(Path(sys.executable).parent / "mapstore")
HERE = Path(__file__).resolve().parent
QGIS_RENDER = HERE.parent / "tests" / "helpers" / "qgis_render.py"
ADD, REMOVE, BASE = 50, 10, 200


def _signs(rng, n):
    return [dict(sign_class="regulatory--stop--g1", confidence=rng.random(),
                 geometry=Point(13.4 + rng.random() * 0.01, 52.5 + rng.random() * 0.01, 40.0)) for _ in range(n)]


def writer(path, seconds, seed):
    """One writer process: stages in a loop; prints its counts as JSON."""
    rng = random.Random(seed)
    done = waits = failures = 0
    waited = 0.0
    end = time.time() + seconds
    while time.time() < end:
        t0 = time.time()
        try:
            with Store.open(path, write=True) as s:
                with s.stage("bench-write", dict(writer=seed)) as w:
                    t_lock = time.time() - t0
                    ids = s.read("semantic_signs")["feature_id"].tolist()
                    w.remove("semantic_signs", rng.sample(ids, REMOVE))
                    w.add("semantic_signs", _signs(rng, ADD))
                    time.sleep(rng.uniform(0.1, 1.5))
            done += 1
            if t_lock > 0.05:
                waits += 1
                waited += t_lock
        except StoreLocked:
            failures += 1
        time.sleep(rng.uniform(0.0, 0.2))
    print(json.dumps(dict(done=done, waits=waits, waited_s=round(waited, 2), failures=failures)))


def _count_ok(n):
    return (n - BASE) % (ADD - REMOVE) == 0


def reader(kind, path, work, seconds, out, env):
    """One reader thread: runs a user's command in a loop and checks it saw whole versions."""
    ops = half = errors = torn = 0
    end = time.time() + seconds
    qgis = kind == "render" and os.path.exists("/usr/bin/python3") and subprocess.run(
        ["/usr/bin/python3", "-c", "import qgis.core"], capture_output=True).returncode == 0
    while time.time() < end:
        if kind == "info":
            r = subprocess.run([EXE, "info", str(path), "--json"], capture_output=True, text=True, env=env)
            n = next((l["count"] for l in json.loads(r.stdout)["layers"] if l["name"] == "semantic_signs"), None) \
                if r.returncode == 0 else None
        elif kind == "export":
            f = work / "export.geojson"
            r = subprocess.run([EXE, "export", str(path), "--layer", "semantic_signs", "--format", "geojson", "-o",
                                str(f), "--overwrite"], capture_output=True, text=True, env=env)
            n = len(json.loads(f.read_text())["features"]) if r.returncode == 0 else None
        elif kind == "gpkg":   # a GeoPackage export reads the layer through Store.read (GDAL's Arrow reader
            f = work / "export.gpkg"   # from 5,000 rows)
            r = subprocess.run([EXE, "export", str(path), "--layer", "semantic_signs", "--format", "gpkg", "-o",
                                str(f), "--overwrite"], capture_output=True, text=True, env=env)
            n = pyogrio.read_info(f)["features"] if r.returncode == 0 else None
        elif kind == "diff":
            r = subprocess.run([EXE, "diff", str(path), "--since", "1", "--format", "json", "--layer",
                                "semantic_signs"], capture_output=True, text=True, env=env)
            if r.returncode == 0:
                # a diff lists only the layers that changed: none before the first writer's commit
                d = json.loads(r.stdout)["layers"].get("semantic_signs", dict(added=[], removed=[]))
                n = BASE + len(d["added"]) - len(d["removed"])
            else:
                n = None
        elif qgis:
            png = work / "render.png"
            r = subprocess.run(["/usr/bin/python3", str(QGIS_RENDER), str(path), str(png)], capture_output=True,
                               text=True, env=dict(env, QT_QPA_PLATFORM="offscreen", XDG_RUNTIME_DIR=str(work)))
            if r.returncode == 0:
                # a sublayer list read mid-commit may lack the layer: a torn read, as a wrong count is
                lyr = json.loads(r.stdout.strip().splitlines()[-1]).get("semantic_signs_current")
                n = (lyr["features"], lyr["drawn"]) if lyr else (-1, -1)
            else:
                n = None
        else:
            r = subprocess.run(["ogrinfo", "-ro", "-so", str(path), "semantic_signs_current"], capture_output=True,
                               text=True, env=env)
            line = next((l for l in r.stdout.splitlines() if l.startswith("Feature Count:")), None)
            n = int(line.split(":")[1]) if line else None
        ops += 1
        if n is None:
            errors += 1
        elif isinstance(n, tuple):   # QGIS: its count and what it drew, read without a lock (see above)
            torn += not all(_count_ok(k) for k in n)
        elif not _count_ok(n):
            half += 1
    out[kind] = dict(ops=ops, half_versions=half, errors=errors, torn=torn, client="QGIS" if qgis else
                     ("ogrinfo" if kind == "render" else "mapstore"))


def main(argv=None):
    global BASE   # --base sets it for the readers' checks
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--lock-timeout", type=float, default=1.0, help="MAPSTORE_LOCK_TIMEOUT of the writers.")
    ap.add_argument("--work", type=Path, default=Path("out/concurrency"))
    ap.add_argument("--base", type=int, default=BASE,
                    help="signs before the writers start (from 5,000 the readers' reads go through GDAL's Arrow "
                         "reader)")
    ap.add_argument("--writer", nargs=3, metavar=("STORE", "SECONDS", "SEED"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.writer:
        writer(a.writer[0], float(a.writer[1]), int(a.writer[2]))
        return 0
    BASE = a.base
    if a.work.exists():
        shutil.rmtree(a.work)
    a.work.mkdir(parents=True)
    path = a.work / "map.gpkg"
    with Store.create(path) as s, s.stage("fill") as w:
        w.add("semantic_signs", _signs(random.Random(0), BASE))
    env = dict(os.environ, MAPSTORE_LOCK_TIMEOUT=str(a.lock_timeout))
    writers = [subprocess.Popen([sys.executable, __file__, "--writer", str(path), str(a.seconds), str(k)],
                                stdout=subprocess.PIPE, text=True, env=env) for k in (1, 2)]
    out = {}
    threads = []
    for kind in ("info", "export", "gpkg", "diff", "render"):
        d = a.work / kind
        d.mkdir()
        threads.append(threading.Thread(target=reader, args=(kind, path, d, a.seconds, out, env)))
    for t in threads:
        t.start()
    results = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in writers]
    for t in threads:
        t.join()
    for kind in ("info", "export", "gpkg", "diff", "render"):   # a reader whose thread died is an error
        out.setdefault(kind, dict(ops=0, half_versions=0, errors=1, torn=0, client="crashed"))
    con = sqlite3.connect(path)
    ok = con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    with Store.open(path) as s:
        versions = s.head()
        n = s.count("semantic_signs")
    whole = _count_ok(n) and n == BASE + (ADD - REMOVE) * (versions - 1)
    for k, r in enumerate(results, 1):
        print(f"writer {k}: {r['done']} versions written, {r['waits']} waited for the lock ({r['waited_s']} s in all), "
              f"{r['failures']} gave up after {a.lock_timeout:g} s (StoreLocked, exit 6)")
    for kind, r in out.items():
        seen = f"{r['torn']} torn (no lock, see above)" if r["client"] == "QGIS" else \
            f"{r['half_versions']} half versions seen"
        print(f"reader {kind:6s} ({r['client']}): {r['ops']} reads, {seen}, {r['errors']} errors")
    print(f"store: {versions} versions, {n} signs ({'whole' if whole else 'NOT whole'}), integrity "
          f"{'ok' if ok else 'FAILED'}")
    half = sum(r["half_versions"] for r in out.values())
    errors = sum(r["errors"] for r in out.values())
    print(f"result: seconds={a.seconds:g} writes={sum(r['done'] for r in results)} "
          f"waits={sum(r['waits'] for r in results)} writer_failures={sum(r['failures'] for r in results)} "
          f"reads={sum(r['ops'] for r in out.values())} half_versions={half} read_errors={errors} "
          f"qgis_torn={sum(r['torn'] for r in out.values())} integrity={int(ok and whole)}")
    return 0 if ok and whole and not half and not errors else 1


if __name__ == "__main__":
    sys.exit(main())
