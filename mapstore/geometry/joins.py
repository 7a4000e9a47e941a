"""The change join: observations and map signs of one class within R, by three engines.

``gpkg`` asks the GeoPackage's own R-tree, ``geopandas`` runs ``sjoin`` with a
buffer of R, ``dask`` cuts both sides into Hilbert-curve runs and joins only the
partition pairs whose hulls come within R. All return the same pairs (tested).
"""

import geopandas as gpd
import numpy as np

from mapstore.cluster import dask_client
from mapstore.errors import BadInput
from mapstore.geo import distance_m

ENGINES = ("gpkg", "geopandas", "dask")


def _metric_frames(obs, signs):
    """Observations and signs in UTM metres (pyproj through geopandas), numbered i and j by position."""
    crs = obs.estimate_utm_crs()
    o = gpd.GeoDataFrame({"i": np.arange(len(obs))}, geometry=obs.geometry.to_crs(crs).values, crs=crs)
    s = gpd.GeoDataFrame({"j": np.arange(len(signs))}, geometry=signs.geometry.to_crs(crs).values, crs=crs)
    return crs, o, s


def _finish(obs, signs, cand, radius):
    """Exact geodesic distances of candidate pairs (every engine ends here, so they agree to the bit).
    Returns (observation index, sign feature id, metres), sorted by observation then feature id."""
    if not len(cand):
        return []
    cand = np.asarray(cand, dtype=np.int64).reshape(-1, 2)
    key = np.unique(cand[:, 0] * len(signs) + cand[:, 1])   # one 1-D sort: faster than unique rows
    i, j = key // len(signs), key % len(signs)
    ox, oy = obs.geometry.x.to_numpy()[i], obs.geometry.y.to_numpy()[i]
    sx, sy = signs.geometry.x.to_numpy()[j], signs.geometry.y.to_numpy()[j]
    d = np.asarray(distance_m(ox, oy, sx, sy), float)
    keep = d <= radius
    i, fid, d = i[keep], signs["feature_id"].to_numpy()[j[keep]].astype(np.int64), d[keep]
    order = np.lexsort((fid, i))
    return list(zip(i[order].tolist(), fid[order].tolist(), d[order].tolist()))


def join_gpkg(store, obs, signs, radius):
    """Candidates from the GeoPackage's own R-tree of temporary_signs: the observations' envelopes (R plus
    a metre, in degrees at their latitude) joined with the index in SQL."""
    lat = obs.geometry.y.to_numpy()
    x = obs.geometry.x.to_numpy()
    dlat = (radius + 1.0) / 110_000.0
    dlon = (radius + 1.0) / (110_000.0 * np.maximum(np.cos(np.radians(lat)), 1e-6))
    rows = store.envelope_candidates("temporary_signs", x - dlon, x + dlon, lat - dlat, lat + dlat)
    pos = {int(f): k for k, f in enumerate(signs["feature_id"])}
    cand = [(i, pos[f]) for i, f in rows if f in pos]
    return _finish(obs, signs, cand, radius)


def join_geopandas(obs, signs, radius):
    """Candidates with geopandas: ``sjoin`` with the ``dwithin`` predicate in UTM metres (shapely's STRtree)."""
    if not len(obs) or not len(signs):
        return []
    _, o, s = _metric_frames(obs, signs)
    j = gpd.sjoin(o, s, predicate="dwithin", distance=radius + 1.0)
    return _finish(obs, signs, np.column_stack([j["i"].to_numpy(), j["j"].to_numpy()]), radius)


PARTITION_ROWS = 250_000   # observations per Dask partition: large enough that task overhead is small


def _pair_join(o, s, radius):
    """One task: the observations of one spatial partition against the map signs of one nearby partition."""
    j = gpd.sjoin(o, s, predicate="dwithin", distance=radius)
    return np.column_stack([j["i"].to_numpy(np.int64), j["j"].to_numpy(np.int64)])


def _hilbert_partitions(client, gdf, bounds, npartitions):
    """A Dask GeoDataFrame whose partitions are runs of the Hilbert curve, so each covers a compact area.
    Sorting by the curve's distance in pandas is one argsort (dask-geopandas' spatial_shuffle would move
    every row through a shuffle to reach the same order); the runs are scattered to the workers rather
    than embedded in the task graph."""
    import dask.dataframe as dd
    import dask_geopandas  # noqa: F401  (registers GeoDataFrame partitions with dask)

    order = np.argsort(gdf.geometry.hilbert_distance(total_bounds=bounds).to_numpy(), kind="stable")
    runs = np.array_split(order, npartitions)
    futures = client.scatter([gdf.iloc[r] for r in runs])
    return dd.from_delayed(futures, meta=gdf.iloc[:0], verify_meta=False)


def join_dask(obs, signs, radius, scheduler=None, rows_per_partition=PARTITION_ROWS):
    """Candidates on Dask with dask-geopandas' spatial partitioning: observations and map signs are each
    cut into runs of one Hilbert curve, their partitions' hulls computed on the cluster, and only the
    partition pairs whose hulls come within R are joined, one task each. ``scheduler``: an address, else
    a local in-process cluster."""
    import dask


    if not len(obs) or not len(signs):
        return []
    crs, o, s = _metric_frames(obs, signs)
    bounds = np.concatenate([np.minimum(o.total_bounds[:2], s.total_bounds[:2]),
                             np.maximum(o.total_bounds[2:], s.total_bounds[2:])])
    n_o = max(1, min(256, -(-len(o) // rows_per_partition)))
    n_s = max(1, min(256, -(-len(s) // rows_per_partition)))
    with dask_client(scheduler) as client:
        do = _hilbert_partitions(client, o, bounds, n_o)
        ds = _hilbert_partitions(client, s, bounds, n_s)
        do.calculate_spatial_partitions()
        ds.calculate_spatial_partitions()
        near = gpd.sjoin(gpd.GeoDataFrame(geometry=do.spatial_partitions.values, crs=crs),
                         gpd.GeoDataFrame(geometry=ds.spatial_partitions.values, crs=crs),
                         predicate="dwithin", distance=radius + 1.0)
        po, ps = do.to_delayed(), ds.to_delayed()
        tasks = [client.compute(dask.delayed(_pair_join)(po[a], ps[b], radius + 1.0))
                 for a, b in zip(near.index.to_numpy(), near["index_right"].to_numpy())]
        parts = client.gather(tasks)
    cand = np.concatenate(parts) if parts else np.zeros((0, 2), np.int64)
    return _finish(obs, signs, cand, radius)


def candidate_pairs(store, obs, signs, radius, engine="gpkg", scheduler=None):
    """(observation index, temporary-sign feature id, metres) for every pair within ``radius``."""
    if engine == "gpkg":
        return join_gpkg(store, obs, signs, radius)
    if engine == "geopandas":
        return join_geopandas(obs, signs, radius)
    if engine == "dask":
        return join_dask(obs, signs, radius, scheduler=scheduler)
    raise BadInput(f"unknown --engine {engine!r}; use one of: {', '.join(ENGINES)}")
