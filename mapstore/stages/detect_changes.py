"""Change detection and map update (steps B.3, C.1 and C.2).

``detect_changes`` compares a drive's observations with the temporary layer
(the current belief) as a spatial join: a buffer of radius R around each
observation, plus equality of type.

- an observation with no sign of its type within R: **added**, or
  **replaced** when a map sign of another type that the drive did not confirm
  stands at the same place, or **moved** when a map sign of its type that the
  drive did not confirm stands within a few R;
- a map sign inside the drive's visibility corridor (within the distance
  range and field of view of enough frames, or where the drive observed a
  sign of another type) that no observation matched: **removed**; a sign the
  drive never passed is never reported removed;
- matched: **confirmed**, with their distance.

Two engines compute the join and agree: ``gpkg`` asks the GeoPackage's own
R-tree index for candidates, ``geopandas`` runs ``sjoin`` on buffers in a
metric CRS (UTM, through pyproj).

``promote`` makes a pending change permanent in the semantic layer once
enough distinct vehicles on enough distinct days support it, and rejects one
that later drives contradict more than they support.
"""

import json
import re
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import pandas as pd
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.geo import LocalFrame, distance_m
from mapstore.geometry.aggregate import robust_mean
from mapstore.geometry.joins import DEFAULT_ENGINE, ENGINES, candidate_pairs
from mapstore.store.blobs import unpack_probs

BELIEF = ("confirmed", "pending_added")          # statuses of signs believed to stand


PENDING_REMOVAL = "pending_removed"


MIN_VISIBLE_FRAMES = 5


HALF_FOV_DEG = 35.0


OCCLUDED_SHARE = 0.5     # a sign hidden in half the frames that should have seen it was not seen by the drive


GPS_ERROR_M = 1.5        # a consumer GPS fix's error: where a frame's position and heading put a sign is this uncertain


MOVE_FACTOR = 5.0        # "found again within a few R": a removal and an addition of one type this close are a move


MISREAD_M = 1.5          # one sign read as two types lands this close to itself


# expected error of the position build-map gives a sign, before any drive refines it: about the semantic
# layer's median error on fresh worlds never used for tuning
MAP_ERROR_M = 0.8


def visible(store, drive, signs, max_distance, min_frames=MIN_VISIBLE_FRAMES, half_fov=HALF_FOV_DEG, frames_of=None):
    """Feature ids of the map signs inside the drive's visibility corridor (range and field of view).
    ``frames_of``, a dict, receives each such sign's frames: (frame_index, distance m, angle off the
    heading in degrees, signed: positive to the right)."""
    frames = store.read("frames", where="drive = ?", args=(drive,))
    if not len(frames) or not len(signs):
        return set()
    f0 = LocalFrame(float(frames.geometry.x.mean()), float(frames.geometry.y.mean()), 0.0)
    fe, fn, _ = f0.to_local(frames.geometry.x.to_numpy(), frames.geometry.y.to_numpy(), 0.0)
    se, sn, _ = f0.to_local(signs.geometry.x.to_numpy(), signs.geometry.y.to_numpy(), 0.0)
    hd = np.radians(frames["heading_deg"].fillna(0).to_numpy())
    index = frames["frame_index"].to_numpy()
    out = set()
    for k, fid in enumerate(signs["feature_id"]):
        de, dn = se[k] - fe, sn[k] - fn
        dist = np.hypot(de, dn)
        signed = np.degrees(np.angle(np.exp(1j * (np.arctan2(de, dn) - hd))))
        ok = (dist <= max_distance) & (dist >= 2.0) & (np.abs(signed) <= half_fov)
        if ok.sum() >= min_frames:
            out.add(int(fid))
            if frames_of is not None:
                frames_of[int(fid)] = list(zip(index[ok].tolist(), dist[ok].tolist(), signed[ok].tolist()))
    return out


def occluded(store, drive, frames_of, focal_px, image_size, share=OCCLUDED_SHARE):
    """The map signs of ``frames_of`` (:func:`visible`) that something stood in front of on this drive: in at
    least ``share`` of the frames that should have seen a sign, the segmenter calls the place where it
    would be a vehicle. A sign a parked truck hid was not seen, but it was not shown to be gone either.

    The place is where the drive's GPS position and heading put the sign in the image (a pinhole of the
    drive's focal), widened by the GPS error: columns within GPS_ERROR_M of it at the sign's distance, rows
    of a sign 0.2-1.8 m above the camera."""
    width, height = image_size
    if not frames_of or not focal_px or not width:
        return set()
    wanted = sorted({f for fr in frames_of.values() for f, _, _ in fr})
    segs = {}
    for fi, classes, w, h, blob in store.stream(
            "frame_segmentations", ["frame_index", "classes", "width", "height", "probs"],
            where="drive = ? AND frame_index IN (SELECT value FROM json_each(?))", args=(drive, json.dumps(wanted))):
        names = json.loads(classes)
        if "vehicle" not in names:
            return set()
        segs[fi] = (unpack_probs(blob).argmax(axis=0) == names.index("vehicle"), w / width, h / height)
    out = set()
    for fid, fr in frames_of.items():
        hidden = 0
        for fi, dist, ang in fr:
            if fi not in segs:
                continue
            veh, sx, sy = segs[fi]
            u = width / 2 + focal_px * np.tan(np.radians(ang))
            du = focal_px * GPS_ERROR_M / dist + focal_px * 0.4 / dist
            v0, v1 = height / 2 - focal_px * 1.8 / dist, height / 2 - focal_px * 0.2 / dist
            c0, c1 = int(max(0, (u - du) * sx)), int(min(veh.shape[1], (u + du) * sx + 1))
            r0, r1 = int(max(0, v0 * sy)), int(min(veh.shape[0], v1 * sy + 1))
            if c1 > c0 and r1 > r0 and veh[r0:r1, c0:c1].mean() >= 0.5:
                hidden += 1
        if fr and hidden >= share * len(fr):
            out.add(fid)
    return out


_DAY = re.compile(r"\d{4}-\d{2}-\d{2}")


def _focal(observe_version):
    return (observe_version.get("report") or {}).get("focal_px")


def _image_size(store, drive):
    row = next((r for r in store.rows("drives") if r["drive"] == drive), None)
    return (row["width"], row["height"]) if row and row.get("width") else (0, 0)


def _day(time):
    return str(time)[:10] if time else None


@dataclass
class Events:
    """What one drive says of the map: confirmations, missing map signs, change events."""

    confirmed: dict    # observation index -> (map feature id, distance m)
    missing: list      # map feature ids in the corridor that nothing matched
    events: list       # dicts: change_type, obs (index or None), old (feature id or None), distance
    duplicates: list   # observation indices that are second estimates of a confirmed sign


def classify(obs, believed, pairs, seen, radius, same_place):
    """The change events of one drive, from its candidate pairs: pure, no store.

    ``obs``: the drive's observations; ``believed``: the temporary layer's signs believed to stand or pending
    removal; ``pairs``: (observation index, map feature id, distance m) within the move radius; ``seen``: the
    map signs inside the drive's visibility corridor. Returns :class:`Events`.
    """
    cls_of = dict(zip(believed["feature_id"], believed["sign_class"]))
    status_of = dict(zip(believed["feature_id"], believed["status"]))

    # confirmations: observations and map signs of one type paired one to one within R (nearest first),
    # so that a new sign beside an old one of its type is not taken for it
    confirmed = {}   # obs index -> (fid, d)
    taken = set()
    for i, fid, d in sorted(pairs, key=lambda p: p[2]):
        if d <= radius and cls_of[fid] == obs["sign_class"].iloc[i] and i not in confirmed and fid not in taken:
            confirmed[i] = (fid, d)
            taken.add(fid)
    confirmed_signs = set(taken)
    # two signs of one type closer than the drive can tell apart may come out as one observation: a map sign
    # with an observation of its type at the same place is not reported removed
    ambiguous = {fid for i, fid, d in pairs if d <= same_place and cls_of[fid] == obs["sign_class"].iloc[i]}
    # a map sign the drive's GPS corridor misses (the drive starts beside it, its heading is off) was still seen
    # where the drive observed another, unconfirmed sign at its place: that observation is the proof
    witnessed = {fid for i, fid, d in pairs if i not in confirmed and d <= same_place
                 and cls_of[fid] != obs["sign_class"].iloc[i]}
    missing = [fid for fid in believed["feature_id"] if (fid in seen or fid in witnessed)
               and fid not in confirmed_signs and fid not in ambiguous]
    unmatched = [i for i in range(len(obs)) if i not in confirmed]
    # an unmatched observation on a better-seen confirmed observation of another type is a misreading of it
    conf = [(obs.geometry.iloc[i], obs["n_frames"].iloc[i]) for i in confirmed]
    new = []          # the unmatched observations that are new signs: neither a misreading nor a duplicate
    report_dups = []
    for i in sorted(unmatched, key=lambda i: -obs["n_frames"].iloc[i]):
        g = obs.geometry.iloc[i]
        if any(distance_m(g.x, g.y, p.x, p.y) <= MISREAD_M and n > obs["n_frames"].iloc[i] for p, n in conf):
            continue
        # a second, worse estimate of a sign that another observation confirmed
        if any(j == i and d <= same_place and fid in taken and cls_of[fid] == obs["sign_class"].iloc[i]
               for j, fid, d in pairs):
            report_dups.append(i)
            continue
        new.append(i)
    # each new sign takes a missing one: first a sign of another type at its very place (replaced), then one of
    # its type within the move radius (moved), nearest first. Replacements go first because the place is the
    # stronger evidence: a keep-left replaced and a keep-left added 61 m on were once read, the newer sign
    # taking the old one first, as the keep-left moved and the replacement an addition
    is_new, missing_set = set(new), set(missing)
    cands = [(d, i, fid) for i, fid, d in pairs
             if i in is_new and fid in missing_set and status_of[fid] != PENDING_REMOVAL]
    kind, used_missing = {}, set()
    for change, fits in (("replaced", lambda d, i, fid: d <= same_place and cls_of[fid] != obs["sign_class"].iloc[i]),
                         ("moved", lambda d, i, fid: cls_of[fid] == obs["sign_class"].iloc[i])):
        for d, i, fid in sorted(c for c in cands if fits(*c)):
            if i not in kind and fid not in used_missing:
                kind[i] = (change, fid, d)
                used_missing.add(fid)
    events = [dict(change_type=kind[i][0], obs=i, old=kind[i][1], distance=kind[i][2]) if i in kind
              else dict(change_type="added", obs=i, old=None, distance=None) for i in new]
    for fid in missing:
        # a pending sign this drive missed is evidence on its change (supports a removal, contradicts an
        # addition), not a removal of its own
        if fid not in used_missing and status_of[fid] == "confirmed":
            events.append(dict(change_type="removed", obs=None, old=fid, distance=None))

    return Events(confirmed=confirmed, missing=missing, events=events, duplicates=report_dups)


def run(store, drive, radius=20.0, engine=DEFAULT_ENGINE, same_place=None, move_radius=None, scheduler=None, day=None):
    """Compare ``drive``'s observations with the temporary layer; write changes, evidence, temporary signs and
    cautionary areas as one version. Returns the report.

    ``day`` (YYYY-MM-DD): the day the drive counts for in promote's rule of distinct days; default the UTC date
    of its first observation (a night shift that crosses midnight is one working day: give it)."""
    if not radius or radius <= 0:
        raise BadInput("--radius must be a positive distance in metres")
    if engine not in ENGINES:
        raise BadInput(f"unknown --engine {engine!r}; use one of: {', '.join(ENGINES)}")
    same_place = same_place or radius / 4
    move_radius = move_radius or MOVE_FACTOR * radius
    if move_radius < radius:
        raise BadInput("--move-radius must be at least --radius")
    if day is not None and not _DAY.fullmatch(str(day)):
        raise BadInput(f"--date {day!r}: give the day as YYYY-MM-DD")
    if not len(store.read("frames", where="drive = ?", args=(drive,))):
        raise BadInput(f"no drive {drive!r} in {store.path.name}; ingest it first")
    obs = store.read("realtime_observations", where="drive = ?", args=(drive,))
    runs = [v for v in store.versions() if v["command"] == "observe" and (v.get("params") or {}).get("drive") == drive]
    if not runs:
        raise BadInput(f"drive {drive!r} has not been observed yet; run mapstore observe {store.path.name} --drive "
                       f"{drive}")
    models = store.read("geometric_models")
    made_with = (runs[-1].get("params") or {}).get("model")
    if made_with is not None and len(models) and int(models["feature_id"].iloc[-1]) != made_with:
        raise BadInput(f"the observations of {drive!r} were made against another geometric model than the store's "
                       f"current one (reconstructed since); run mapstore observe {store.path.name} --drive {drive} "
                       "again")
    temp = store.read("temporary_signs")
    if not len(temp):
        raise BadInput(f"the map of {store.path.name} is empty; run mapstore build-map first")
    believed = temp[temp["status"].isin(BELIEF + (PENDING_REMOVAL,))].reset_index(drop=True)
    vehicle = next((r["vehicle"] for r in store.rows("drives") if r["drive"] == drive), None)
    if day is None:
        day = _day(obs["time"].min()) if len(obs) else _day(next((r["start_time"] for r in store.rows("drives")
                                                                  if r["drive"] == drive), None))
    max_dist = float(obs["distance_max"].max()) if len(obs) else 25.0
    pairs = candidate_pairs(store, obs, believed, move_radius, engine, scheduler)
    frames_of = {}
    seen = visible(store, drive, believed, max_dist, frames_of=frames_of)
    # only a sign no observation of its type came near can be reported removed: only those need the frames
    cls_of = dict(zip(believed["feature_id"], believed["sign_class"]))
    near = {fid for i, fid, d in pairs if d <= radius and cls_of[fid] == obs["sign_class"].iloc[i]}
    hidden = occluded(store, drive, {f: v for f, v in frames_of.items() if f not in near},
                      _focal(runs[-1]), _image_size(store, drive))
    ev = classify(obs, believed, pairs, seen - hidden, radius, same_place)
    report = dict(drive=drive, radius=radius, engine=engine, pairs=len(pairs), duplicates=len(ev.duplicates),
                  observations=len(obs), map_signs=len(believed), in_corridor=len(seen),
                  occluded=sorted(int(f) for f in hidden),
                  confirmed=len(ev.confirmed), events=defaultdict(int), evidence=defaultdict(int))
    with store.stage("detect-changes", dict(drive=drive, radius=radius, engine=engine, move_radius=move_radius,
                                            day=day)) as w:
        _write(w, store, drive, vehicle, day, obs, believed, ev, report)
        w.report = report
    return report


def _write(w, store, drive, vehicle, day, obs, believed, ev, report):
    """Write the events of :func:`classify`: evidence, temporary signs, changes and cautionary areas."""
    status_of = dict(zip(believed["feature_id"], believed["status"]))
    change_of = dict(zip(believed["feature_id"], believed["change_feature_id"]))
    confirmed, missing, events = ev.confirmed, ev.missing, ev.events
    temp_by_fid = believed.set_index("feature_id")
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
    refined = _refine(w, store, drive, vehicle, day, obs, believed, confirmed, report)
    updates = []
    for fid, _ in confirmed.values():
        row = temp_by_fid.loc[fid]
        if status_of[fid] == "confirmed":
            updates.append(dict(feature_id=int(fid), geometry=refined.get(fid, row.geometry), sign_class=row.sign_class,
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


MAX_OBSERVATIONS = 50    # a sign's position is the mean of its map position and its last 50 drives' observations:
                         # more add nothing measurable (0.8 m / sqrt(50) = 0.11 m) and would make each drive's
                         # update grow with the store (bench/fleet.py)

# per sign: its map position and its latest drive observations (newest first), how many it has, its last day
_SEEN = """
SELECT semantic_feature_id, source, day, lon, lat, h, expected_error_m, k, n_drive, last_day FROM (
  SELECT semantic_feature_id, source, day, lon, lat, h, expected_error_m,
         row_number() OVER (PARTITION BY semantic_feature_id, source ORDER BY fid DESC) AS k,
         count(CASE WHEN source = 'drive' THEN 1 END) OVER (PARTITION BY semantic_feature_id) AS n_drive,
         max(CASE WHEN source = 'drive' THEN day END) OVER (PARTITION BY semantic_feature_id) AS last_day
  FROM sign_observations_current
  WHERE semantic_feature_id IN (SELECT value FROM json_each(?)))
WHERE source = 'map' OR k < ?
"""


def _refine(w, store, drive, vehicle, day, obs, believed, confirmed, report):
    """Every map sign this drive confirmed moves to the robust weighted mean of all that was seen of it
    (:func:`mapstore.geometry.aggregate.robust_mean`): the position the map first gave it and each drive's
    observation, kept in ``sign_observations``. Signs edited by hand are left where the person put them.
    Returns {temporary feature id: refined point} for the temporary layer's belief."""
    w.remove_where("sign_observations", "drive = ?", (drive,))   # this drive's earlier run, if any
    sem_of = dict(zip(believed["feature_id"], believed["semantic_feature_id"]))
    status_of = dict(zip(believed["feature_id"], believed["status"]))
    edited = store.edited_features("semantic_signs")
    mine = {}      # semantic id -> (temporary id, observation index, distance)
    for i, (fid, d) in confirmed.items():
        sid = sem_of.get(fid)
        if status_of[fid] != "confirmed" or sid is None or pd.isna(sid):
            continue
        if int(sid) in edited:
            report.setdefault("kept_edited", []).append(int(sid))
            continue
        mine[int(sid)] = (fid, i, d)
    report["refined"] = 0
    if not mine:
        return {}
    sem = store.read("semantic_signs")
    sem = sem[sem["feature_id"].isin(list(mine))]
    by_sign, count, last = defaultdict(list), defaultdict(int), {}
    for sid, source, day_, lon, lat, h, err, _k, n_drive, last_day in store.query(
            _SEEN, (json.dumps(sorted(mine)), MAX_OBSERVATIONS)):
        by_sign[sid].append(dict(source=source, day=day_, lon=lon, lat=lat, h=h, expected_error_m=err))
        count[sid], last[sid] = n_drive, last_day
    new_rows, sem_rows, out = [], [], {}
    for srow in sem.to_dict("records"):
        sid = int(srow["feature_id"])
        fid, i, d = mine[sid]
        g = srow["geometry"]
        rows = by_sign[sid]
        if not any(r["source"] == "map" for r in rows):   # the map's own position, the first estimate
            err = srow.get("position_error_m")
            rows.append(dict(semantic_feature_id=sid, source="map", sign_class=srow["sign_class"], lon=g.x, lat=g.y,
                             h=g.z if g.has_z else 0.0, day=srow.get("date_detected"),
                             expected_error_m=float(err) if err is not None and np.isfinite(err) else MAP_ERROR_M))
            new_rows.append(rows[-1])
        o = obs.iloc[i]
        e = o.expected_error_m if o.expected_error_m is not None and np.isfinite(o.expected_error_m) else 2.0
        rows.append(dict(semantic_feature_id=sid, source="drive", drive=drive, vehicle=vehicle, day=day,
                         observation_id=int(o.feature_id), sign_class=o.sign_class, lon=o.geometry.x,
                         lat=o.geometry.y, h=o.geometry.z if o.geometry.has_z else 0.0,
                         expected_error_m=float(e), n_frames=int(o.n_frames), distance=float(d)))
        new_rows.append(rows[-1])
        f = LocalFrame(g.x, g.y, g.z if g.has_z else 0.0)
        xyz = np.column_stack(f.to_local([r["lon"] for r in rows], [r["lat"] for r in rows], [r["h"] for r in rows]))
        mean, err, _ = robust_mean(xyz, [r["expected_error_m"] for r in rows])
        lon, lat, h = (float(v) for v in f.to_wgs84(*mean))
        point = Point(lon, lat, h)
        days = [x for x in (last.get(sid), day, srow.get("last_seen")) if isinstance(x, str) and x]
        sem_rows.append(dict(srow, geometry=point, n_observations=count[sid] + 1, position_error_m=err,
                             last_seen=max(days, default=None)))
        out[fid] = point
    w.add("sign_observations", new_rows)
    w.update("semantic_signs", sem_rows)
    report["refined"] = len(sem_rows)
    return out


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
