"""Change detection and map update (steps B.3, C.1 and C.2).

``detect_changes`` compares a drive's observations with the temporary layer
(the current belief) as a spatial join: a buffer of radius R around each
observation, plus equality of type.

- an observation with no sign of its type within R: **added**, or
  **replaced** when a map sign of another type that the drive did not confirm
  stands at the same place, or **moved** when a map sign of its type that the
  drive did not confirm stands within a few R;
- a map sign inside the drive's visibility corridor (within the distance
  range and field of view of enough frames) that no observation matched:
  **removed**; a sign the drive never passed is never reported removed;
- matched: **confirmed**, with their distance.

Two engines compute the join and agree: ``gpkg`` asks the GeoPackage's own
R-tree index for candidates, ``geopandas`` runs ``sjoin`` on buffers in a
metric CRS (UTM, through pyproj).

``promote`` makes a pending change permanent in the semantic layer once
enough distinct vehicles on enough distinct days support it, and rejects one
that later drives contradict more than they support.
"""

from collections import defaultdict

import geopandas as gpd
import numpy as np
import pandas as pd

from .errors import BadInput
from .geo import LocalFrame, distance_m

ENGINES = ("gpkg", "geopandas", "dask")
BELIEF = ("confirmed", "pending_added")          # statuses of signs believed to stand
PENDING_REMOVAL = "pending_removed"
MIN_VISIBLE_FRAMES = 5
HALF_FOV_DEG = 35.0
MOVE_FACTOR = 5.0        # "found again within a few R": a removal and an addition of one type this close are a move
MISREAD_M = 1.5          # one sign read as two types lands this close to itself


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

    from .cluster import dask_client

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


def visible(store, drive, signs, max_distance, min_frames=MIN_VISIBLE_FRAMES, half_fov=HALF_FOV_DEG):
    """Feature ids of the map signs inside the drive's visibility corridor (range and field of view)."""
    frames = store.read("frames", where="drive = ?", args=(drive,))
    if not len(frames) or not len(signs):
        return set()
    f0 = LocalFrame(float(frames.geometry.x.mean()), float(frames.geometry.y.mean()), 0.0)
    fe, fn, _ = f0.to_local(frames.geometry.x.to_numpy(), frames.geometry.y.to_numpy(), 0.0)
    se, sn, _ = f0.to_local(signs.geometry.x.to_numpy(), signs.geometry.y.to_numpy(), 0.0)
    hd = np.radians(frames["heading_deg"].fillna(0).to_numpy())
    out = set()
    for k, fid in enumerate(signs["feature_id"]):
        de, dn = se[k] - fe, sn[k] - fn
        dist = np.hypot(de, dn)
        ang = np.degrees(np.abs(np.angle(np.exp(1j * (np.arctan2(de, dn) - hd)))))
        if ((dist <= max_distance) & (dist >= 2.0) & (ang <= half_fov)).sum() >= min_frames:
            out.add(int(fid))
    return out


def _day(time):
    return str(time)[:10] if time else None


def detect_changes(store, drive, radius=20.0, engine="gpkg", same_place=None, move_radius=None, scheduler=None):
    """Compare ``drive``'s observations with the temporary layer; write changes, evidence, temporary signs and
    cautionary areas as one version. Returns the report."""
    if not radius or radius <= 0:
        raise BadInput("--radius must be a positive distance in metres")
    if engine not in ENGINES:
        raise BadInput(f"unknown --engine {engine!r}; use one of: {', '.join(ENGINES)}")
    same_place = same_place or radius / 4
    move_radius = move_radius or MOVE_FACTOR * radius
    if move_radius < radius:
        raise BadInput("--move-radius must be at least --radius")
    if not len(store.read("frames", where="drive = ?", args=(drive,))):
        raise BadInput(f"no drive {drive!r} in {store.path.name}; ingest it first")
    obs = store.read("realtime_observations", where="drive = ?", args=(drive,))
    runs = [v for v in store.versions() if v["command"] == "observe" and (v.get("params") or {}).get("drive") == drive]
    if not runs:
        raise BadInput(f"drive {drive!r} has not been observed yet; run mapstore observe {store.path.name} --drive {drive}")
    models = store.read("geometric_models")
    made_with = (runs[-1].get("params") or {}).get("model")
    if made_with is not None and len(models) and int(models["feature_id"].iloc[-1]) != made_with:
        raise BadInput(f"the observations of {drive!r} were made against another geometric model than the store's "
                       f"current one (reconstructed since); run mapstore observe {store.path.name} --drive {drive} again")
    temp = store.read("temporary_signs")
    if not len(temp):
        raise BadInput(f"the map of {store.path.name} is empty; run mapstore build-map first")
    believed = temp[temp["status"].isin(BELIEF + (PENDING_REMOVAL,))].reset_index(drop=True)
    vehicle = next((r["vehicle"] for r in store.rows("drives") if r["drive"] == drive), None)
    day = _day(obs["time"].min()) if len(obs) else _day(next((r["start_time"] for r in store.rows("drives")
                                                              if r["drive"] == drive), None))
    max_dist = float(obs["distance_max"].max()) if len(obs) else 25.0
    pairs = candidate_pairs(store, obs, believed, move_radius, engine, scheduler)
    cls_of = dict(zip(believed["feature_id"], believed["sign_class"]))
    status_of = dict(zip(believed["feature_id"], believed["status"]))
    change_of = dict(zip(believed["feature_id"], believed["change_feature_id"]))

    # confirmations: observations and map signs of one type paired one to one within R (nearest first),
    # so that a new sign beside an old one of its type is not taken for it
    confirmed = {}   # obs index -> (fid, d)
    taken = set()
    for i, fid, d in sorted(pairs, key=lambda p: p[2]):
        if d <= radius and cls_of[fid] == obs["sign_class"].iloc[i] and i not in confirmed and fid not in taken:
            confirmed[i] = (fid, d)
            taken.add(fid)
    confirmed_signs = set(taken)
    seen = visible(store, drive, believed, max_dist)
    # two signs of one type closer than the drive can tell apart may come out as one observation: a map sign
    # with an observation of its type at the same place is not reported removed
    ambiguous = {fid for i, fid, d in pairs if d <= same_place and cls_of[fid] == obs["sign_class"].iloc[i]}
    missing = [fid for fid in believed["feature_id"] if fid in seen and fid not in confirmed_signs
               and fid not in ambiguous]
    unmatched = [i for i in range(len(obs)) if i not in confirmed]
    # an unmatched observation on a better-seen confirmed observation of another type is a misreading of it
    conf = [(obs.geometry.iloc[i], obs["n_frames"].iloc[i]) for i in confirmed]
    events = []
    report_dups = []
    used_missing = set()
    for i in sorted(unmatched, key=lambda i: -obs["n_frames"].iloc[i]):
        g = obs.geometry.iloc[i]
        if any(distance_m(g.x, g.y, p.x, p.y) <= MISREAD_M and n > obs["n_frames"].iloc[i] for p, n in conf):
            continue
        # a second, worse estimate of a sign that another observation confirmed
        if any(j == i and d <= same_place and fid in taken and cls_of[fid] == obs["sign_class"].iloc[i]
               for j, fid, d in pairs):
            report_dups.append(i)
            continue
        cls = obs["sign_class"].iloc[i]
        near = sorted((d, fid) for j, fid, d in pairs if j == i and fid in missing and fid not in used_missing
                      and status_of[fid] != PENDING_REMOVAL)
        repl = [(d, fid) for d, fid in near if d <= same_place and cls_of[fid] != cls]
        moved = [(d, fid) for d, fid in near if cls_of[fid] == cls]
        if repl:
            used_missing.add(repl[0][1])
            events.append(dict(change_type="replaced", obs=i, old=repl[0][1], distance=repl[0][0]))
        elif moved:
            used_missing.add(moved[0][1])
            events.append(dict(change_type="moved", obs=i, old=moved[0][1], distance=moved[0][0]))
        else:
            events.append(dict(change_type="added", obs=i, old=None, distance=None))
    for fid in missing:
        if fid not in used_missing:
            events.append(dict(change_type="removed", obs=None, old=fid, distance=None))

    temp_by_fid = believed.set_index("feature_id")
    report = dict(drive=drive, radius=radius, engine=engine, pairs=len(pairs), duplicates=len(report_dups), observations=len(obs), map_signs=len(believed),
                  in_corridor=len(seen), confirmed=len(confirmed_signs), events=defaultdict(int),
                  evidence=defaultdict(int))
    with store.stage("detect-changes", dict(drive=drive, radius=radius, engine=engine, move_radius=move_radius)) as w:
        w.remove_where("change_evidence", "drive = ?", (drive,))
        evidence = []
        # confirmations speak to pending changes: a pending addition seen again supports it; a pending removal
        # seen standing contradicts it
        for i, (fid, d) in confirmed.items():
            ch = change_of.get(fid)
            if ch is not None and not pd.isna(ch):
                verdict = "supports" if status_of[fid] == "pending_added" else "contradicts"
                evidence.append(dict(change_feature_id=int(ch), drive=drive, vehicle=vehicle, day=day,
                                     verdict=verdict, observation_id=int(obs["feature_id"].iloc[i]), distance=d))
        for fid in missing:
            ch = change_of.get(fid)
            if ch is not None and not pd.isna(ch):
                verdict = "supports" if status_of[fid] == PENDING_REMOVAL else "contradicts"
                evidence.append(dict(change_feature_id=int(ch), drive=drive, vehicle=vehicle, day=day,
                                     verdict=verdict, observation_id=None, distance=None))
        updates = []
        for i, (fid, d) in confirmed.items():
            row = temp_by_fid.loc[fid]
            if status_of[fid] == "confirmed":
                updates.append(dict(feature_id=int(fid), geometry=row.geometry, sign_class=row.sign_class,
                                    status="confirmed", semantic_feature_id=row.semantic_feature_id,
                                    evidence_count=int((row.evidence_count or 0) + 1), n_vehicles=row.n_vehicles,
                                    n_days=row.n_days, first_seen=row.first_seen, last_seen=day,
                                    change_feature_id=None))
        seen_upd = set()
        updates = [u for u in updates if not (u["feature_id"] in seen_upd or seen_upd.add(u["feature_id"]))]
        if updates:
            w.update("temporary_signs", updates)
        for e in events:
            o = obs.iloc[e["obs"]] if e["obs"] is not None else None
            old = temp_by_fid.loc[e["old"]] if e["old"] is not None else None
            geom = o.geometry if o is not None else old.geometry
            row = dict(geometry=geom, change_type=e["change_type"], status="pending",
                       sign_class=o.sign_class if o is not None else old.sign_class,
                       old_class=old.sign_class if (old is not None and e["change_type"] == "replaced") else None,
                       from_lon=float(old.geometry.x) if (old is not None and e["change_type"] == "moved") else None,
                       from_lat=float(old.geometry.y) if (old is not None and e["change_type"] == "moved") else None,
                       distance=e["distance"], drive=drive, vehicle=vehicle, day=day, evidence_count=1,
                       n_vehicles=1, n_days=1, first_seen=day, last_seen=day,
                       semantic_feature_id=int(old.semantic_feature_id) if old is not None
                       and not pd.isna(old.semantic_feature_id) else None)
            cid = w.add("changes", [row])[0]
            evidence.append(dict(change_feature_id=cid, drive=drive, vehicle=vehicle, day=day, verdict="supports",
                                 observation_id=int(o.feature_id) if o is not None else None, distance=e["distance"]))
            if old is not None:
                w.update("temporary_signs", [dict(
                    feature_id=int(e["old"]), geometry=old.geometry, sign_class=old.sign_class,
                    status=PENDING_REMOVAL, semantic_feature_id=old.semantic_feature_id,
                    evidence_count=old.evidence_count, n_vehicles=old.n_vehicles, n_days=old.n_days,
                    first_seen=old.first_seen, last_seen=old.last_seen, change_feature_id=cid)])
            if o is not None:
                w.add("temporary_signs", [dict(geometry=o.geometry, sign_class=o.sign_class, status="pending_added",
                                               semantic_feature_id=None, evidence_count=1, n_vehicles=1, n_days=1,
                                               first_seen=day, last_seen=day, change_feature_id=cid)])
            r_m = float(max(3.0, 2 * (o.expected_error_m if o is not None and o.expected_error_m
                                      and np.isfinite(o.expected_error_m) else 2.0)))
            w.add("cautionary_areas", [dict(geometry=_circle(geom, r_m), change_feature_id=cid,
                                            change_type=e["change_type"], status="pending",
                                            sign_class=row["sign_class"], radius_m=r_m)])
            report["events"][e["change_type"]] += 1
        w.add("change_evidence", evidence)
        for ev in evidence:
            report["evidence"][ev["verdict"]] += 1
        _recount(w, store)
        report["events"] = dict(report["events"])
        report["evidence"] = dict(report["evidence"])
        w.report = report
    return report


def _circle(p, radius_m):
    """A polygon of ``radius_m`` metres around a WGS84 point (buffered in a local metric frame by pyproj)."""
    f = LocalFrame(p.x, p.y, 0.0)
    a = np.linspace(0, 2 * np.pi, 33)[:-1]
    lon, lat, _ = f.to_wgs84(radius_m * np.sin(a), radius_m * np.cos(a), 0.0)
    from shapely.geometry import Polygon
    return Polygon(zip(lon, lat))


def _recount(w, store):
    """Evidence counts of every pending change from the change_evidence rows (vehicles, days)."""
    sup = defaultdict(list)
    for cid, veh, day, verdict in store.stream("change_evidence", ["change_feature_id", "vehicle", "day", "verdict"]):
        if verdict == "supports":
            sup[cid].append((veh, day))
    ch = store.read("changes", where="status = 'pending'")
    upd = []
    for r in ch.itertuples():
        s = sup.get(r.feature_id, [])
        n_v, n_d = len({v for v, _ in s}), len({d for _, d in s})
        if (len(s), n_v, n_d) != (r.evidence_count, r.n_vehicles, r.n_days):
            d = r._asdict()
            d.pop("Index")
            d.update(evidence_count=len(s), n_vehicles=n_v, n_days=n_d,
                     last_seen=max([x for _, x in s if x] or [r.last_seen]))
            upd.append(d)
    if upd:
        w.update("changes", upd)


def promote(store, min_vehicles=2, min_days=2):
    """Make supported pending changes permanent in the semantic layer; reject contradicted ones. One version."""
    if min_vehicles < 1 or min_days < 1:
        raise BadInput("--min-vehicles and --min-days must be at least 1")
    ch = store.read("changes", where="status = 'pending'")
    ev = store.read("change_evidence")
    temp = store.read("temporary_signs")
    sem = store.read("semantic_signs")
    report = dict(min_vehicles=min_vehicles, min_days=min_days, pending=len(ch), promoted=defaultdict(int),
                  rejected=0, waiting=0)
    with store.stage("promote", dict(min_vehicles=min_vehicles, min_days=min_days)) as w:
        for r in ch.itertuples():
            e = ev[ev["change_feature_id"] == r.feature_id]
            sup, con = e[e["verdict"] == "supports"], e[e["verdict"] == "contradicts"]
            mine = temp[temp["change_feature_id"] == r.feature_id]
            row = {k: v for k, v in r._asdict().items() if k != "Index"}
            # as many looks against it as for it (its own first sighting included): it was a false alarm
            if len(con) >= len(sup):
                row["status"] = "rejected"
                w.update("changes", [row])
                for t in mine.itertuples():
                    if t.status == "pending_added":
                        w.remove("temporary_signs", [t.feature_id])
                    elif t.status == PENDING_REMOVAL:
                        w.update("temporary_signs", [_temp(t, status="confirmed", change_feature_id=None)])
                _area(w, store, r.feature_id, "rejected")
                report["rejected"] += 1
                continue
            if sup["vehicle"].nunique() < min_vehicles or sup["day"].nunique() < min_days:
                report["waiting"] += 1
                continue
            row["status"] = "permanent"
            w.update("changes", [row])
            for t in mine.itertuples():
                if t.status == PENDING_REMOVAL:
                    if t.semantic_feature_id is not None and not pd.isna(t.semantic_feature_id):
                        w.remove("semantic_signs", [int(t.semantic_feature_id)])
                    w.remove("temporary_signs", [t.feature_id])
            for t in mine.itertuples():
                if t.status == "pending_added":
                    old_sem = sem[sem["feature_id"] == r.semantic_feature_id] if r.change_type == "moved" else sem[:0]
                    sign = dict(geometry=t.geometry, sign_class=t.sign_class, color=_color(t.sign_class),
                                date_detected=r.first_seen, confidence=None, evidence_count=len(sup), n_points=0,
                                n_images=None, source="promote", method="promoted")
                    if len(old_sem):  # a moved sign keeps its identity
                        sid = w.add("semantic_signs", [sign], feature_ids=[int(r.semantic_feature_id)])[0]
                    else:
                        sid = w.add("semantic_signs", [sign])[0]
                    w.update("temporary_signs", [_temp(t, status="confirmed", semantic_feature_id=sid,
                                                       change_feature_id=None)])
            _area(w, store, r.feature_id, "permanent")
            report["promoted"][r.change_type] += 1
        report["promoted"] = dict(report["promoted"])
        w.report = report
    return report


def _temp(t, **kw):
    d = {k: v for k, v in t._asdict().items() if k != "Index"}
    d.update(kw)
    return d


def _area(w, store, change_id, status):
    a = store.read("cautionary_areas", where="change_feature_id = ?", args=(int(change_id),))
    if len(a):
        rows = [{k: v for k, v in r._asdict().items() if k != "Index"} for r in a.itertuples()]
        for r in rows:
            r["status"] = status
        w.update("cautionary_areas", rows)


def _color(cls):
    from .signs import SIGN_COLORS
    return SIGN_COLORS.get(cls, "unknown")


def evaluate(store, truth, match_radius=None):
    """Change detection against a synthetic world's truth/changes.geojson: confusion matrix, accuracy, P/R/F1."""
    import json
    from pathlib import Path

    p = Path(truth) / "truth" / "changes.geojson"
    if not p.exists():
        raise BadInput(f"no truth/changes.geojson in {truth}")
    tr = json.loads(p.read_text())["features"]
    ch = store.read("changes")
    ch = ch[ch["status"] != "rejected"].reset_index(drop=True)
    match_radius = match_radius or 10.0
    types = ["added", "removed", "replaced", "moved"]
    used = set()
    conf = defaultdict(int)   # (truth type or none, found type or none)
    pairs = []
    for t in tr:
        tp = t["properties"]
        lon, lat = t["geometry"]["coordinates"][:2]
        best = None
        for k, r in ch.iterrows():
            if k in used or r["sign_class"] != tp["sign_class"]:
                continue
            d = float(distance_m(lon, lat, r.geometry.x, r.geometry.y))
            if d <= match_radius and (best is None or d < best[1]):
                best = (k, d)
        if best is None:
            conf[(tp["change_type"], "none")] += 1
        else:
            used.add(best[0])
            conf[(tp["change_type"], ch.loc[best[0], "change_type"])] += 1
            pairs.append(dict(change_type=tp["change_type"], found=ch.loc[best[0], "change_type"], error_m=best[1]))
    for k, r in ch.iterrows():
        if k not in used:
            conf[("none", r["change_type"])] += 1
    per = {}
    for c in types:
        tp_ = conf[(c, c)]
        fp = sum(v for (a, b), v in conf.items() if b == c and a != c)
        fn = sum(v for (a, b), v in conf.items() if a == c and b != c)
        p_ = tp_ / (tp_ + fp) if tp_ + fp else None
        r_ = tp_ / (tp_ + fn) if tp_ + fn else None
        f1 = 2 * p_ * r_ / (p_ + r_) if p_ and r_ else (0.0 if (tp_ + fp + fn) else None)
        per[c] = dict(precision=p_, recall=r_, f1=f1, true=tp_ + fn, found=tp_ + fp)
    total_tp = sum(conf[(c, c)] for c in types)
    total_fp = sum(v for (a, b), v in conf.items() if b != "none" and a != b)
    total_fn = sum(v for (a, b), v in conf.items() if a != "none" and a != b)
    prec = total_tp / (total_tp + total_fp) if total_tp + total_fp else 1.0
    rec = total_tp / (total_tp + total_fn) if total_tp + total_fn else 1.0
    return dict(true_changes=len(tr), found_changes=len(ch), correct=total_tp,
                accuracy=total_tp / max(len(tr) + total_fp, 1), precision=prec, recall=rec,
                f1=2 * prec * rec / (prec + rec) if prec + rec else 0.0, per_type=per,
                confusion={f"{a}->{b}": v for (a, b), v in sorted(conf.items())}, pairs=pairs,
                match_radius_m=match_radius)
