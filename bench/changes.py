"""The change join's time as the map grows: map signs against 10x as many observations, within R and of one type.

    python bench/changes.py [--sizes 10000,100000,1000000] [--radius 20] [--engines grid,gpkg,dask]
                            [--classes 24] [--workers 1,2,4]

Every engine in one run, on the same data: the sorted grid (``--engine grid``, the default of
detect-changes), the GeoPackage's own R-tree (``gpkg``), dask-geopandas on a local cluster
(``dask``), and the baseline: a plain geopandas ``sjoin`` with ``dwithin`` R and ``on_attribute``
type equality, in UTM metres. Every engine ends with the same exact distances, so their pairs are
compared bit for bit. Signs are spread at city density (one per 50 m x 50 m) over ``--classes``
types; half the observations are of a sign (within about 5 m, its type, one in twenty misread),
half anywhere with any type.

Prints, per size, seconds (the fastest of ``--repeat`` runs, the engines taking turns) and peak
memory per engine and the speed-up over sjoin (>1: faster); how time grows with size; the Dask
engine on 1, 2 and 4 local workers at the largest size up to 100,000 signs; and a last line
``result: signs=... observations=... default_vs_sjoin=...`` for the largest size.

Peak memory is the process's resident memory above its level when the join starts (sampled every
10 ms), so it counts numpy's, GEOS's and SQLite's memory alike.
"""

import argparse
import tempfile
import threading
import time
from pathlib import Path

import geopandas as gpd
import numpy as np
import psutil
import shapely

from mapstore.geo import LocalFrame
from mapstore.geometry import joins
from mapstore.store.store import Store
from mapstore.taxonomy import SIGN_CLASSES

F = LocalFrame(13.4, 52.5, 40.0)


def points(e, n):
    lon, lat, _ = F.to_wgs84(e, n, 0.0)
    return shapely.points(lon, lat)


def world(n_signs, rng, n_classes=24):
    side = np.sqrt(n_signs) * 50.0
    names = np.array((list(SIGN_CLASSES) * (1 + n_classes // max(1, len(SIGN_CLASSES))))[:n_classes])
    se, sn = rng.uniform(0, side, n_signs), rng.uniform(0, side, n_signs)
    sc = rng.integers(0, n_classes, n_signs)
    n_obs = 10 * n_signs
    k = rng.integers(0, n_signs, n_obs // 2)
    oe = np.concatenate([se[k] + rng.normal(0, 3, len(k)), rng.uniform(0, side, n_obs - len(k))])
    on = np.concatenate([sn[k] + rng.normal(0, 3, len(k)), rng.uniform(0, side, n_obs - len(k))])
    misread = rng.random(len(k)) < 0.05
    oc = np.concatenate([np.where(misread, rng.integers(0, n_classes, len(k)), sc[k]),
                         rng.integers(0, n_classes, n_obs - len(k))])
    return (points(se, sn), names[sc]), (points(oe, on), names[oc])


def timed(fn):
    """(result, seconds, peak MB): the peak is the process's resident memory above its level at the start,
    sampled every 10 ms by a thread (numpy and GEOS let it run), so it counts every library's memory."""
    proc = psutil.Process()
    start = proc.memory_info().rss
    peak = [start]
    done = threading.Event()

    def sample():
        while not done.wait(0.01):
            peak[0] = max(peak[0], proc.memory_info().rss)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    try:
        out = fn()
    finally:
        t = time.perf_counter() - t0
        done.set()
        th.join()
    peak[0] = max(peak[0], proc.memory_info().rss)
    return out, t, (peak[0] - start) / 2 ** 20


def same(a, b):
    return np.array_equal(a.i, b.i) and np.array_equal(a.fid, b.fid) and np.array_equal(a.d, b.d)


def dask_scaling(obs, temp, radius, workers):
    """The Dask engine on local clusters of 1, 2, 4 single-threaded workers: wall time and each worker's
    busy time (the sum of its tasks), which is what a real cluster would spread over more machines."""
    from distributed import Client, LocalCluster, get_task_stream

    rows = []
    for k in workers:
        with LocalCluster(n_workers=k, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
            with Client(cluster) as watcher, get_task_stream(client=watcher) as ts:
                t0 = time.perf_counter()
                joins.join_dask(obs, temp, radius, scheduler=cluster.scheduler_address, same_class=True)
                t = time.perf_counter() - t0
            busy = {}
            for task in ts.data:
                for s in task.get("startstops", ()):
                    if s.get("action") == "compute":
                        busy[task["worker"]] = busy.get(task["worker"], 0.0) + s["stop"] - s["start"]
        rows.append((k, t, max(busy.values()) if busy else float("nan"), sum(busy.values())))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--radius", type=float, default=20.0)
    ap.add_argument("--engines", default="grid,gpkg,dask", help="besides the sjoin baseline, e.g. grid for the largest")
    ap.add_argument("--classes", type=int, default=24, help="sign types the map's signs are drawn from")
    ap.add_argument("--workers", default="1,2,4", help="Dask local workers to time at the largest size up to 100,000 "
                                                       "signs ('' for none)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each engine; the fastest counts (as timeit)")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    sizes = [int(x) for x in a.sizes.split(",")]
    engines = [e for e in a.engines.split(",") if e and e != "geopandas"] + ["geopandas"]
    scaling_size = max([n for n in sizes if n <= 100_000] or sizes[:1])
    print(f"change join benchmark: radius {a.radius} m, type equality over {a.classes} types, "
          f"observations = 10 x map signs; baseline: geopandas sjoin (dwithin, on_attribute)")
    head = " ".join(f"{e + ' s':>9}" for e in engines)
    print(f"{'signs':>9} {'obs':>10} {'pairs':>9} {head} {'grid MB':>8} {'sjoin MB':>8} "
          + " ".join(f"{'sjoin/' + e:>13}" for e in engines[:-1]) + f" {'agree':>6}")
    prev, growth, last = None, [], None
    for n in sizes:
        (sg, scls), (og, ocls) = world(n, rng, a.classes)
        with tempfile.TemporaryDirectory() as tmp:
            s = Store.create(Path(tmp) / "b.gpkg")
            with s.stage("bench", {}) as w:
                w.add("temporary_signs", gpd.GeoDataFrame({"sign_class": scls, "status": ["confirmed"] * n},
                                                          geometry=sg, crs="EPSG:4326"))
            temp = s.read("temporary_signs")
            obs = gpd.GeoDataFrame({"sign_class": ocls}, geometry=og, crs="EPSG:4326")
            found, times, peaks = {}, {}, {}
            for _ in range(a.repeat):   # engines interleaved, so none alone finds the memory warm
                for engine in engines:
                    found[engine], t, peak = timed(lambda: joins.join(s, obs, temp, a.radius, engine, same_class=True))
                    times[engine] = min(t, times.get(engine, t))
                    peaks[engine] = max(peak, peaks.get(engine, 0.0))
            if a.workers and n == scaling_size and "dask" in engines:
                scaling = dask_scaling(obs, temp, a.radius, [int(k) for k in a.workers.split(",")])
            s.close()
        agree = all(same(found[e], found["geopandas"]) for e in engines)
        base = times["geopandas"]
        print(f"{n:>9} {len(obs):>10} {len(found['geopandas'].i):>9} "
              + " ".join(f"{times[e]:>9.2f}" for e in engines)
              + f" {peaks.get('grid', float('nan')):>8.0f} {peaks['geopandas']:>8.0f} "
              + " ".join(f"{base / times[e]:>13.2f}" for e in engines[:-1]) + f" {str(agree):>6}", flush=True)
        if prev:
            growth.append((prev[0], n, {k: times[k] / prev[1][k] for k in times}))
        prev = (n, times)
        last = (n, len(obs), times, peaks, agree)
    for a_, b_, g in growth:
        print(f"{a_} -> {b_} signs ({b_ / a_:.0f}x): time x " + ", ".join(f"{k} {v:.1f}" for k, v in g.items()))
    if a.workers and "dask" in engines:
        print(f"dask engine at {scaling_size} signs on local single-threaded workers (these 2 cores):")
        for k, t, busiest, total in scaling:
            print(f"  {k} workers: {t:.2f} s wall, busiest worker {busiest:.2f} s of tasks, all workers {total:.2f} s")
    n, m, times, peaks, agree = last
    default = joins.DEFAULT_ENGINE
    if default in times:
        print(f"result: signs={n} observations={m} default={default} default_s={times[default]:.2f} "
              f"sjoin_s={times['geopandas']:.2f} default_vs_sjoin={times['geopandas'] / times[default]:.2f} "
              f"default_peak_mb={peaks[default]:.0f} agree={agree}")


if __name__ == "__main__":
    main()
