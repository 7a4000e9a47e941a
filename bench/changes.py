"""The change join's time as the map grows: 10,000 / 100,000 / 1,000,000 map signs against 10x as many observations.

    python bench/joins.py [--sizes 10000,100000,1000000] [--radius 20]

Three engines in one run, on the same data: the GeoPackage's own R-tree
(``--engine gpkg``, the default of detect-changes), dask-geopandas on a
local cluster (``--engine dask``), and a plain geopandas ``sjoin`` (the
baseline). Signs are spread at city density (one per 50 m x 50 m); half the
observations fall within 5 m of a sign, half anywhere. Prints seconds per
engine, the ratio to the baseline, how time grows from one size to the
next, and checks that the engines found the same pairs.
"""

import argparse
import tempfile
import time
from pathlib import Path

import geopandas as gpd
import numpy as np
import shapely

from mapstore.geo import LocalFrame
from mapstore.geometry import joins
from mapstore.store.store import Store

F = LocalFrame(13.4, 52.5, 40.0)


def points(e, n):
    lon, lat, _ = F.to_wgs84(e, n, 0.0)
    return shapely.points(lon, lat)


def world(n_signs, rng):
    side = np.sqrt(n_signs) * 50.0
    se, sn = rng.uniform(0, side, n_signs), rng.uniform(0, side, n_signs)
    n_obs = 10 * n_signs
    k = rng.integers(0, n_signs, n_obs // 2)
    oe = np.concatenate([se[k] + rng.normal(0, 3, len(k)), rng.uniform(0, side, n_obs - len(k))])
    on = np.concatenate([sn[k] + rng.normal(0, 3, len(k)), rng.uniform(0, side, n_obs - len(k))])
    return points(se, sn), points(oe, on)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--radius", type=float, default=20.0)
    ap.add_argument("--engines", default="gpkg,dask,geopandas", help="a subset, e.g. gpkg,geopandas for the largest sizes")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    sizes = [int(x) for x in a.sizes.split(",")]
    engines = a.engines.split(",")
    if "geopandas" not in engines:
        engines.append("geopandas")  # the baseline every ratio is against
    print(f"change join benchmark: radius {a.radius} m, observations = 10 x map signs")
    print(f"{'signs':>9} {'obs':>10} {'pairs':>9} {'gpkg s':>8} {'dask s':>8} {'sjoin s':>8} "
          f"{'gpkg/sjoin':>10} {'dask/sjoin':>10} {'agree':>6}")
    prev = None
    growth = []
    for n in sizes:
        sg, og = world(n, rng)
        with tempfile.TemporaryDirectory() as tmp:
            s = Store.create(Path(tmp) / "b.gpkg")
            with s.stage("bench", {}) as w:
                w.add("temporary_signs", gpd.GeoDataFrame({"sign_class": ["s"] * n, "status": ["confirmed"] * n},
                                                          geometry=sg, crs="EPSG:4326"))
            temp = s.read("temporary_signs")
            obs = gpd.GeoDataFrame(geometry=og, crs="EPSG:4326")
            times = {}
            found = {}
            for engine in engines:
                t0 = time.perf_counter()
                found[engine] = joins.candidate_pairs(s, obs, temp, a.radius, engine)
                times[engine] = time.perf_counter() - t0
            s.close()
        agree = all(found[e] == found["geopandas"] for e in engines)
        t = {e: times.get(e, float("nan")) for e in ("gpkg", "dask", "geopandas")}
        print(f"{n:>9} {len(obs):>10} {len(found['geopandas']):>9} {t['gpkg']:>8.2f} {t['dask']:>8.2f} "
              f"{t['geopandas']:>8.2f} {t['gpkg'] / t['geopandas']:>10.2f} "
              f"{t['dask'] / t['geopandas']:>10.2f} {str(agree):>6}", flush=True)
        if prev:
            growth.append((prev[0], n, {k: times[k] / prev[1][k] for k in times}))
        prev = (n, times)
    for a_, b_, g in growth:
        print(f"{a_} -> {b_} signs ({b_ / a_:.0f}x): time x " + ", ".join(f"{k} {v:.1f}" for k, v in g.items()))


if __name__ == "__main__":
    main()
