"""Store throughput against GDAL, side by side in one run.

    python bench/store.py [--n 1000000] [--changes 1000]

Writes N point features with a few attributes into a store layer and, with
GDAL (pyogrio) into a plain GeoPackage with the same columns the store layer
holds (its 12 attributes, most of them empty here); reads both back (GDAL
both ways: pyogrio's default reader and its Arrow reader, the faster of the
two is the baseline); then times `diff --since` after a stage that changes
`--changes` features. Each is run ``--repeat`` times on fresh files, mapstore
and GDAL taking turns, and the fastest run counts. Prints features/s and the
ratio mapstore/GDAL for each (this machine is noisy: compare the ratios, not
the absolute times).
"""

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import geopandas as gpd
import numpy as np
import pyogrio

from mapstore.store.store import Store


def features(n, seed=0):
    rng = np.random.default_rng(seed)
    lon = 13.0 + rng.random(n) * 0.5
    lat = 52.0 + rng.random(n) * 0.5
    h = 30 + rng.random(n) * 10
    classes = np.array(["regulatory--stop--g1", "regulatory--yield--g1", "warning--roadworks--g1"])
    return gpd.GeoDataFrame(
        {"sign_class": classes[rng.integers(0, 3, n)], "confidence": rng.random(n),
         "evidence_count": rng.integers(1, 50, n)},
        geometry=gpd.points_from_xy(lon, lat, h), crs="EPSG:4326")


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--changes", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each; the fastest counts (this machine is noisy)")
    args = ap.parse_args()
    n = args.n
    gdf = features(n)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        t_ours_w = t_gdal_w = t_ours_r = t_gdal_r = t_gdal_ra = float("inf")
        for k in range(args.repeat):   # fresh files each time, ours and GDAL's taking turns; the fastest counts
            store = Store.create(d / f"bench{k}.gpkg")

            def write_ours():
                with store.stage("bench-write") as w:
                    w.add("semantic_signs", gdf)

            t, _ = timed(write_ours)
            t_ours_w = min(t_ours_w, t)
            rtree_ok = store._conn.execute("SELECT rtreecheck('rtree_semantic_signs_geom')").fetchone()[0]
            if k == 0:   # GDAL's file gets the columns the store layer holds, in its order
                lay = store.layer("semantic_signs")
                same = gdf.reindex(columns=[*lay.columns, "geometry"])
                for c in lay.columns:
                    if same[c].isna().all():
                        same[c] = same[c].astype("float64" if lay.types[c] in ("REAL", "INTEGER") else object)
            t, _ = timed(lambda: pyogrio.write_dataframe(same, d / f"gdal{k}.gpkg", layer="signs", driver="GPKG"))
            t_gdal_w = min(t_gdal_w, t)
            t, ours = timed(lambda: store.read("semantic_signs"))
            t_ours_r = min(t_ours_r, t)
            t, theirs = timed(lambda: pyogrio.read_dataframe(d / f"gdal{k}.gpkg", layer="signs"))
            t_gdal_r = min(t_gdal_r, t)
            t, arrow = timed(lambda: pyogrio.read_dataframe(d / f"gdal{k}.gpkg", layer="signs", use_arrow=True))
            t_gdal_ra = min(t_gdal_ra, t)
            assert len(ours) == len(theirs) == len(arrow) == n
            assert list(theirs.columns) == list(ours.columns[1:])   # the same columns (ours has feature_id)
            if k < args.repeat - 1:
                store.close()

        ids = np.random.default_rng(1).choice(ours["feature_id"].to_numpy(), args.changes, replace=False)
        changed = ours.set_index("feature_id").loc[ids].reset_index()
        changed["confidence"] = 1.0
        since = store.head()
        with store.stage("bench-edit") as w:
            w.update("semantic_signs", changed)
        t_diff, diffs = timed(lambda: store.diff(since, layers=["semantic_signs"]))
        assert len(diffs["semantic_signs"].modified) == args.changes
        store.close()
        validator = Path("/usr/lib/python3/dist-packages/osgeo_utils/samples/validate_gpkg.py")
        valid = "not run (no python3-gdal)"
        if validator.exists():
            r = subprocess.run(["/usr/bin/python3", str(validator), str(store.path)], capture_output=True, text=True)
            valid = "clean" if r.returncode == 0 and "Error" not in r.stdout + r.stderr else (r.stdout + r.stderr)[:300]

    print(f"store benchmark, {n:,} point features, {args.changes:,} changes")
    print(f"{'':<28}{'mapstore':>14}{'GDAL':>14}{'ratio':>10}")
    print(f"{'write (features/s)':<28}{n / t_ours_w:>14,.0f}{n / t_gdal_w:>14,.0f}{t_ours_w / t_gdal_w:>9.2f}x")
    print(f"{'read (features/s)':<28}{n / t_ours_r:>14,.0f}{n / t_gdal_r:>14,.0f}{t_ours_r / t_gdal_r:>9.2f}x")
    print(f"{'read, GDAL by Arrow':<28}{n / t_ours_r:>14,.0f}{n / t_gdal_ra:>14,.0f}{t_ours_r / t_gdal_ra:>9.2f}x")
    print(f"{'diff --since (s)':<28}{t_diff:>14.3f}")
    print(f"R-tree after the write: {rtree_ok} (SQLite's rtreecheck); GDAL's validator: {valid}")
    print("ratio = mapstore time / GDAL time (lower is better; the aims: writes within 1.5x, reads within 1.2x)")
    print(f"result: features={n} write_vs_gdal={t_ours_w / t_gdal_w:.2f} "
          f"read_vs_gdal={t_ours_r / min(t_gdal_r, t_gdal_ra):.2f} "
          f"diff_s={t_diff:.3f}")


if __name__ == "__main__":
    main()
