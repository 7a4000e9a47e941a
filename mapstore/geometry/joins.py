"""The change join: observations and map signs within R (of one class, with ``same_class``), by four
engines.

``grid`` (the default, the fastest) sorts both sides into cells of R by class and searches the
neighbouring cells, ``gpkg`` asks the GeoPackage's own R-tree, ``geopandas`` runs ``sjoin`` with a
buffer of R, ``dask`` cuts both sides into Hilbert-curve runs and joins only the partition pairs
whose hulls come within R. All return the same pairs with the same distances (tested).
"""

from typing import NamedTuple

import geopandas as gpd
import numpy as np
import pandas as pd

from mapstore.cluster import dask_client
from mapstore.errors import BadInput
from mapstore.geo import GEOD, lon_lat

ENGINES = ("grid", "gpkg", "geopandas", "dask")
DEFAULT_ENGINE = "grid"


class Pairs(NamedTuple):
    """The join's result as arrays, sorted by observation then feature id: observation index (position
    in ``obs``), the sign's feature id, and the distance in metres."""
    i: np.ndarray
    fid: np.ndarray
    d: np.ndarray

    def tolist(self):
        return list(zip(self.i.tolist(), self.fid.tolist(), self.d.tolist()))


_A, _E2 = GEOD.a, GEOD.es      # WGS84's semi-major axis and squared eccentricity, from pyproj
BAND_M = 1e-6                  # pairs this close to R are decided by pyproj's geodesic


class _Signs(NamedTuple):
    """The map signs' side of the distance: coordinates, metres per degree of longitude (kx) and latitude
    (ky) at each sign (the WGS84 prime-vertical and meridian radii of curvature), and the derivatives of
    their logarithms by latitude in radians (gx, gy), which carry the scales to a pair's mean latitude."""
    lon: np.ndarray
    lat: np.ndarray
    kx: np.ndarray
    ky: np.ndarray
    gx: np.ndarray
    gy: np.ndarray

    @classmethod
    def of(cls, lon, lat):
        phi = np.radians(lat)
        sin, cos = np.sin(phi), np.cos(phi)
        w2 = 1.0 - _E2 * sin * sin
        w = np.sqrt(w2)
        e2sc = _E2 * sin * cos / w2
        return cls(lon, lat, np.radians(_A) * cos / w, np.radians(_A * (1.0 - _E2)) / (w2 * w),
                   e2sc - sin / cos, 3.0 * e2sc)

    def take(self, idx):
        return _Signs(*(v[idx] for v in self))


def _plane(o_lon, o_lat, s, wrap=True):
    """Squared distances in metres of each observation (``o_lon``, ``o_lat``) to its pair's sign ``s`` (a
    :class:`_Signs` of the same length): a plane with the radii of curvature at the pair's mean latitude,
    reached from the sign's by their first derivatives (the second-order term is 1e-11 of the distance
    within 100 m). Only the sign's side needs trigonometry: a map has ten times fewer signs than a day
    has observations."""
    dlon = o_lon - s.lon
    if wrap:
        far = np.flatnonzero(np.abs(dlon) > 180.0)     # across the antimeridian
        if len(far):
            dlon[far] -= 360.0 * np.round(dlon[far] / 360.0)
    dlat = o_lat - s.lat
    half = np.radians(dlat) * 0.5
    dx = dlon * s.kx * (1.0 + s.gx * half)
    dy = dlat * s.ky * (1.0 + s.gy * half)
    dx *= dx
    dy *= dy
    dx += dy
    return dx


def near_distance_m(lon1, lat1, lon2, lat2):
    """Distances in metres of nearby points (up to a few hundred metres) on the WGS84 ellipsoid: a plane
    with the radii of curvature at their mean latitude (point 2 is the map sign).

    Written out because pyproj's Geod.inv costs about 0.4 us a pair, which at a fleet's day of pairs is
    seconds; within 100 m this agrees with Geod.inv to 1e-8 m at mid latitudes and 2e-7 m at 85 degrees
    (a test holds it to a micrometre), and pairs within BAND_M of the radius are decided by Geod.inv."""
    lon1, lat1, lon2, lat2 = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (lon1, lat1, lon2, lat2)))
    return np.sqrt(_plane(lon1.copy(), lat1, _Signs.of(lon2, lat2)))


def _class_codes(obs, signs):
    """One integer code per class, shared by both sides (pandas' hash table)."""
    codes, _ = pd.factorize(pd.concat([obs["sign_class"], signs["sign_class"]], ignore_index=True), sort=False)
    return codes[:len(obs)], codes[len(obs):]


def _metric_frames(obs, signs):
    """Observations and signs in UTM metres (pyproj through geopandas), numbered i and j by position."""
    crs = obs.estimate_utm_crs()
    o = gpd.GeoDataFrame({"i": np.arange(len(obs))}, geometry=obs.geometry.to_crs(crs).values, crs=crs)
    s = gpd.GeoDataFrame({"j": np.arange(len(signs))}, geometry=signs.geometry.to_crs(crs).values, crs=crs)
    return crs, o, s


def _finish(obs, signs, cand, radius, unique=True, same_class=False):
    """Exact distances of candidate pairs (every engine ends here, so they agree to the bit).
    Returns :class:`Pairs` sorted by observation then feature id."""
    cand = np.asarray(cand, dtype=np.int64).reshape(-1, 2)
    if unique and len(cand):
        key = np.unique(cand[:, 0] * len(signs) + cand[:, 1])   # one 1-D sort: faster than unique rows
        i, j = key // len(signs), key % len(signs)
    else:
        i, j = cand[:, 0], cand[:, 1]
    if same_class and len(i):
        co, cs = _class_codes(obs, signs)
        keep = co[i] == cs[j]
        i, j = i[keep], j[keep]
    return _distances(lon_lat(obs.geometry), _Signs.of(*lon_lat(signs.geometry)), _fids(signs), i, j, radius)


def _fids(signs):
    return signs["feature_id"].to_numpy().astype(np.int64)


def _distances(o, s, fids, i, j, radius, d2=None, o_pos=None, s_pos=None):
    """The pairs (i, j) within ``radius`` as :class:`Pairs` sorted by observation then feature id. ``o``:
    the observations' (lon, lat), ``s``: the signs' :class:`_Signs`, indexed by ``o_pos``/``s_pos``
    (default ``i``/``j``: the grid's sides are in its key order); ``d2``: the squared distances if known."""
    o_pos, s_pos = (i if o_pos is None else o_pos), (j if s_pos is None else s_pos)
    if d2 is None:
        d2 = _plane(o[0][o_pos], o[1][o_pos], s.take(s_pos))
    keep = np.flatnonzero(d2 <= (radius + BAND_M) ** 2)
    i, j, o_pos, s_pos, d = i[keep], j[keep], o_pos[keep], s_pos[keep], np.sqrt(d2[keep])
    band = np.flatnonzero(d >= radius - BAND_M)
    if len(band):
        d[band] = GEOD.inv(o[0][o_pos[band]], o[1][o_pos[band]], s.lon[s_pos[band]], s.lat[s_pos[band]])[2]
        keep = d <= radius
        i, j, d = i[keep], j[keep], d[keep]
    fid = fids[j]
    if len(fid) and fid.min() >= 0 and (int(i.max()) + 1) * (int(fid.max()) + 1) < 2 ** 62:
        order = np.argsort(i * (int(fid.max()) + 1) + fid)   # one integer sort: faster than lexsort
    else:
        order = np.lexsort((fid, i))
    return Pairs(i[order], fid[order], d[order])


def _empty():
    return Pairs(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))


def join_grid(obs, signs, radius, same_class=False):
    """Candidates from a grid of cells at least R wide (R plus a metre, in degrees at the data's highest
    latitude). Each point gets one integer key for (class, cell row, cell column); the larger side is
    sorted by it, and each point of the smaller side finds, by binary search, the three runs of three
    neighbouring cells in its own and the adjacent rows. Any two points within R share a cell or touch.
    The distance every engine ends with keeps the candidates within R. Without ``same_class`` every
    class is one."""
    (olon, olat), (slon, slat) = lon_lat(obs.geometry), lon_lat(signs.geometry)
    o_ok, s_ok = np.isfinite(olon) & np.isfinite(olat), np.isfinite(slon) & np.isfinite(slat)
    if not o_ok.any() or not s_ok.any():
        return _empty()
    o_idx, s_idx = np.flatnonzero(o_ok), np.flatnonzero(s_ok)   # points without coordinates pair with nothing
    olon, olat, slon, slat = olon[o_idx], olat[o_idx], slon[s_idx], slat[s_idx]
    if max(olon.max(), slon.max()) - min(olon.min(), slon.min()) > 180:
        raise BadInput("the observations and map signs straddle the antimeridian; use --engine geopandas")
    co, cs = _class_codes(obs, signs) if same_class else (np.zeros(len(obs), np.int64), np.zeros(len(signs), np.int64))
    co, cs = co[o_idx], cs[s_idx]
    # metres per degree: at least 110,574 of latitude; of longitude 111,319 cos(latitude) at the least
    dlat = (radius + 1.0) / 110_000.0
    top = min(89.0, max(np.abs(olat).max(), np.abs(slat).max()) + dlat)
    dlon = (radius + 1.0) / (111_000.0 * np.cos(np.radians(top)))
    lon0, lat0 = min(olon.min(), slon.min()), min(olat.min(), slat.min())
    nx = int((max(olon.max(), slon.max()) - lon0) // dlon) + 3     # a free column each side
    ny = int((max(olat.max(), slat.max()) - lat0) // dlat) + 3
    if float(nx) * ny * (max(co.max(), cs.max()) + 1) > 2.0 ** 62:
        raise BadInput("the observations and map signs spread too far for one grid; join them by region")

    def keys(lon, lat, c):   # a cell a metre wider than R absorbs the rounding of the products
        return ((c * ny + ((lat - lat0) * (1.0 / dlat)).astype(np.int64) + 1) * nx
                + ((lon - lon0) * (1.0 / dlon)).astype(np.int64) + 1)

    # Both sides in key order, coordinates too, so that the searches and gathers walk memory in order
    ko, ks = keys(olon, olat, co), keys(slon, slat, cs)
    o_order, s_order = np.argsort(ko), np.argsort(ks)
    ko, ks = ko[o_order], ks[s_order]
    o_lon, o_lat, s_side = olon[o_order], olat[o_order], _Signs.of(slon[s_order], slat[s_order])
    # The smaller side queries the larger: sorted queries are the cost, so fewer of them is far quicker
    if len(ks) < len(ko):
        s_pos, o_pos = _neighbours(ks, ko, nx)
    else:
        o_pos, s_pos = _neighbours(ko, ks, nx)
    d2 = _plane(o_lon[o_pos], o_lat[o_pos], s_side.take(s_pos), wrap=False)   # no antimeridian here
    near = np.flatnonzero(d2 <= (radius + BAND_M) ** 2)
    o_pos, s_pos, d2 = o_pos[near], s_pos[near], d2[near]
    return _distances((o_lon, o_lat), s_side, _fids(signs), o_idx[o_order[o_pos]], s_idx[s_order[s_pos]], radius,
                      d2, o_pos, s_pos)


def _neighbours(kq, kh, nx):
    """Every (query, haystack) pair of positions whose keys are in neighbouring cells: for each sorted query
    key, the runs of the sorted haystack ``kh`` in the three cells of its own row and of the rows above and
    below (``nx`` keys a row)."""
    lo = np.concatenate([np.searchsorted(kh, kq + dy * nx - 1, "left") for dy in (-1, 0, 1)])
    counts = np.concatenate([np.searchsorted(kh, kq + dy * nx + 1, "right") for dy in (-1, 0, 1)]) - lo
    q = np.repeat(np.tile(np.arange(len(kq)), 3), counts)
    h = np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
    return q, h


def join_gpkg(store, obs, signs, radius, same_class=False):
    """Candidates from the GeoPackage's own R-tree of temporary_signs: the observations' envelopes (R plus
    a metre, in degrees at their latitude) joined with the index in SQL."""
    x, lat = lon_lat(obs.geometry)
    dlat = (radius + 1.0) / 110_000.0
    dlon = (radius + 1.0) / (110_000.0 * np.maximum(np.cos(np.radians(lat)), 1e-6))
    rows = store.envelope_candidates("temporary_signs", x - dlon, x + dlon, lat - dlat, lat + dlat)
    pos = {int(f): k for k, f in enumerate(signs["feature_id"])}
    cand = [(i, pos[f]) for i, f in rows if f in pos]
    return _finish(obs, signs, cand, radius, same_class=same_class)


def join_geopandas(obs, signs, radius, same_class=False):
    """Candidates with geopandas: ``sjoin`` with the ``dwithin`` predicate in UTM metres (shapely's STRtree),
    and with ``same_class`` its ``on_attribute`` equality."""
    if not len(obs) or not len(signs):
        return _finish(obs, signs, [], radius)
    _, o, s = _metric_frames(obs, signs)
    extra = {}
    if same_class:
        o["sign_class"], s["sign_class"] = obs["sign_class"].to_numpy(), signs["sign_class"].to_numpy()
        extra = dict(on_attribute="sign_class")
    j = gpd.sjoin(o, s, predicate="dwithin", distance=radius + 1.0, **extra)
    return _finish(obs, signs, np.column_stack([j["i"].to_numpy(), j["j"].to_numpy()]), radius, unique=False)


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


def join_dask(obs, signs, radius, scheduler=None, rows_per_partition=PARTITION_ROWS, same_class=False):
    """Candidates on Dask with dask-geopandas' spatial partitioning: observations and map signs are each
    cut into runs of one Hilbert curve, their partitions' hulls computed on the cluster, and only the
    partition pairs whose hulls come within R are joined, one task each. ``scheduler``: an address, else
    a local in-process cluster."""
    import dask


    if not len(obs) or not len(signs):
        return _finish(obs, signs, [], radius)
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
    return _finish(obs, signs, cand, radius, same_class=same_class)


def join(store, obs, signs, radius, engine=DEFAULT_ENGINE, scheduler=None, same_class=False):
    """:class:`Pairs` of every observation and temporary sign within ``radius`` (and of one class, with
    ``same_class``), by ``engine``."""
    if engine == "grid":
        return join_grid(obs, signs, radius, same_class=same_class)
    if engine == "gpkg":
        return join_gpkg(store, obs, signs, radius, same_class=same_class)
    if engine == "geopandas":
        return join_geopandas(obs, signs, radius, same_class=same_class)
    if engine == "dask":
        return join_dask(obs, signs, radius, scheduler=scheduler, same_class=same_class)
    raise BadInput(f"unknown --engine {engine!r}; use one of: {', '.join(ENGINES)}")


def candidate_pairs(store, obs, signs, radius, engine=DEFAULT_ENGINE, scheduler=None, same_class=False):
    """(observation index, temporary-sign feature id, metres) for every pair within ``radius``, as a list."""
    return join(store, obs, signs, radius, engine, scheduler, same_class).tolist()
