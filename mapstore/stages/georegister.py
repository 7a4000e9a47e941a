"""``mapstore georegister``: geo-register the geometric layer with the GPS of several drives.

``reconstruct`` aligns the model to the GPS of the drive it was built from. Consumer GPS carries a slow
bias (metres, drifting over minutes), so the whole map inherits that drive's bias: its place is off by
about one offset and, since the bias also drifts along the drive, its heading and scale a little too.
Other drives of the same street carry other,
independent biases. This stage registers a sample of each later drive's frames into the model (pose
method 1 of the real-time layer, against the nearest reference images), pairs each registered camera
centre with the drive's GPS at that frame, and moves the model by the similarity (heading about the
vertical, scale, offset) that fits every drive's pairs at once, each drive weighing the same; the
reconstruction's own drive takes part with its cameras and its GPS. With n drives of independent bias
the error left shrinks about as 1/sqrt(n).

It rewrites the geometric layer (cameras, points, the stored model) as one version, and runs before
build-map, so that every later layer is built on the refined geometry (or after it with ``with_map``).
The pairs are remembered in the frame of the reconstruction's fit, so a later run with a new drive fits
every drive so far; naming a drive again measures it anew.
"""

import json
import math

import cv2
import numpy as np
import pycolmap
import shapely
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.geo import lon_lat_h
from mapstore.geometry.registration import PoseEstimator, Reference, quiet_colmap
from mapstore.io import frames as frames_mod
from mapstore.store.colmap import model_columns, orientation_columns

MIN_REGISTERED = 5   # frames a drive needs registered for its offset to count


def drive_pairs(store, ref, drive, every=10, progress=None):
    """(registered camera centres, GPS positions), local ENU metres, (n, 3) each, for every ``every``-th
    frame of ``drive`` that registers into the model."""
    frames = frames_mod.read(store, drive)
    gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
    first = cv2.imread(str(store.root / frames["image"].iloc[0]))
    if first is None:
        raise BadInput(f"cannot read {frames['image'].iloc[0]}; ingest the drive again with --replace")
    h, w = first.shape[:2]
    poser = PoseEstimator(ref, w, h, tracking=False, register_width=None)   # offline: every feature counts
    n = len(frames)
    picks = range(0, n, every)
    centres, fixes = [], []
    for done, k in enumerate(picks):
        img = cv2.imread(str(store.root / frames["image"].iloc[k]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise BadInput(f"cannot read {frames['image'].iloc[k]}; ingest the drive again with --replace")
        heading = gps[min(k + 3, n - 1)] - gps[max(k - 3, 0)]
        r = poser.register(img, gps[k], heading)
        if r is not None:
            centres.append(np.asarray(r[1], float))
            fixes.append(gps[k])
        if progress:
            progress(f"georegister {drive}", done + 1, len(picks))
    return np.array(centres).reshape(-1, 3), np.array(fixes).reshape(-1, 3)


TRIM_MEDIANS = 3.0   # a pair further off the fit than 3 median residuals (at least TRIM_M) is a bad registration
TRIM_M = 3.0


def fit_similarity(pairs):
    """The similarity x -> A x + t (A = scale times a rotation about the vertical) that best fits every
    drive's pairs ``{drive: (centres, fixes)}``, each drive weighing the same whatever its number of pairs
    (the bias is one per drive); pairs far off a first fit are dropped and the fit made again. The height
    is one offset: the mean over drives of each drive's median height difference.

    Written here rather than with OpenCV's estimateAffinePartial2D: it takes no weights, and a drive of
    many frames would then count for more than one of few. Returns (A (3, 3), t (3,), pairs kept)."""
    X = np.vstack([c for c, _ in pairs.values()])
    G = np.vstack([g for _, g in pairs.values()])
    w = np.concatenate([np.full(len(c), 1.0 / len(c)) for c, _ in pairs.values()])
    keep = np.ones(len(X), bool)
    for _ in range(2):
        A2, t2 = _weighted_similarity_2d(X[keep, :2], G[keep, :2], w[keep])
        res = np.linalg.norm(X[:, :2] @ A2.T + t2 - G[:, :2], axis=1)
        keep = res <= max(TRIM_M, TRIM_MEDIANS * np.median(res))
    A = np.eye(3)
    A[:2, :2] = A2
    A[2, 2] = math.hypot(A2[0, 0], A2[1, 0])
    drive_of = np.concatenate([np.full(len(c), k) for k, (c, _) in enumerate(pairs.values())])
    dz = [np.median(G[keep & (drive_of == k), 2] - A[2, 2] * X[keep & (drive_of == k), 2])
          for k in range(len(pairs)) if np.any(keep & (drive_of == k))]
    return A, np.array([t2[0], t2[1], float(np.mean(dz))]), int(keep.sum())


def _weighted_similarity_2d(src, dst, w):
    """Weighted least-squares 2D similarity dst ~ s R src + t (Umeyama's closed form): (s R (2, 2), t (2,))."""
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd((b * w[:, None]).T @ a)
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / (w @ np.sum(a * a, axis=1)))
    return scale * R, md - scale * R @ ms


def _inverse(A, t):
    Ai = np.linalg.inv(A)
    return Ai, -Ai @ t


def _apply(A, t, X):
    return np.asarray(X, float) @ A.T + t


def registered_drives(model):
    """The drives a ``geometric_models`` row is geo-registered to: those it was reconstructed from, then
    those ``georegister`` fitted in (the report's layout is this module's)."""
    used = list(json.loads(model["drives"]))
    refined = (json.loads(model["report"]) if model["report"] else {}).get("georegistration_refined", {})
    return used + [d for d in refined.get("offsets_from_fit_enu_m", {}) if d not in used]


# what the map is made of besides the geometric layer: it moves with the model (with_map)
MAP_LAYERS = ("semantic_signs", "temporary_signs", "realtime_observations", "realtime_detections", "changes",
              "cautionary_areas")


def run(store, drives, every=10, progress=None, with_map=False):
    """Refine the geo-registration with the GPS of ``drives`` (later drives of the same street).

    Once a map is built on the model, ``with_map`` moves it along: the signs, the belief, the real-time
    observations, the changes and their areas and the refining observations of every sign move by the same
    correction, so that they stay where the model puts them (a fleet's later drives average the first
    drive's GPS bias out of the whole map). A sign edited by hand stays where the person put it."""
    if every < 1:
        raise BadInput("--every must be at least 1")
    if not drives:
        raise BadInput("name at least one drive with --drive")
    if store.count("semantic_signs") and not with_map:
        raise BadInput("the semantic layer is already built on the current geo-registration; run "
                       "mapstore georegister before mapstore build-map (or in a new store), or pass --with-map "
                       "to move the map with the model")
    quiet_colmap()
    ref = Reference(store)
    model = store.read("geometric_models").iloc[-1]
    built_from = json.loads(model["drives"])
    prev_report = json.loads(model["report"]) if model["report"] else {}
    prev = prev_report.get("georegistration_refined", {})
    # the cumulative correction so far, x -> A x + t from the reconstruction's fit (a store of before the
    # similarity knew a translation only)
    if "total_correction_sim3" in prev:
        M = np.asarray(prev["total_correction_sim3"], float)
        A0, t0 = M[:, :3], M[:, 3]
    else:
        A0, t0 = np.eye(3), np.array(prev.get("total_correction_enu_m", [0.0, 0.0, 0.0]), float)
    Ai, ti = _inverse(A0, t0)
    cams = store.read("geometric_cameras")
    # every drive's pairs in the frame of the reconstruction's fit, so that a later run fits every drive so far
    from_fit = {d: (np.asarray(v, float)[:, :3], np.asarray(v, float)[:, 3:])
                for d, v in prev.get("pairs_from_fit", {}).items()}
    # the reconstruction's drives: their cameras and their GPS
    frames = store.read("frames")
    gps_of = dict(zip(frames["image"], frames.geometry))
    for d in built_from:
        c = cams[cams["drive"] == d].iloc[::every]
        c = c[c["image"].isin(gps_of)]
        if len(c):
            X = _apply(Ai, ti, c[["local_x", "local_y", "local_z"]].to_numpy(float))
            g = [gps_of[i] for i in c["image"]]
            h = [p.z if p.has_z else 0.0 for p in g]
            from_fit[d] = (X, np.column_stack(ref.frame.to_local([p.x for p in g], [p.y for p in g], h)))
    # drives measured by a mapstore of before the similarity: known by their median offset only
    for d, v in prev.get("offsets_from_fit_enu_m", {}).items():
        if d not in from_fit and built_from[0] in from_fit:
            X = from_fit[built_from[0]][0]
            from_fit[d] = (X, X + np.asarray(v, float))
    report = dict(reconstruction_drives=built_from, drives={})
    for d in drives:
        if d in built_from:
            raise BadInput(f"{d} is a drive the model was reconstructed from; name later drives")
        centres, fixes = drive_pairs(store, ref, d, every=every, progress=progress)
        entry = dict(registered=len(centres))
        if len(centres) >= MIN_REGISTERED:
            entry["offset_enu_m"] = [round(float(v), 3) for v in np.median(fixes - centres, axis=0)]
            from_fit[d] = (_apply(Ai, ti, centres), fixes)
        else:
            entry["skipped"] = f"only {len(centres)} frames registered (needs {MIN_REGISTERED})"
        report["drives"][d] = entry
    if not any("offset_enu_m" in e for e in report["drives"].values()):
        raise BadInput("no drive could be registered into the model often enough; is it the same street?")
    A1, t1, kept = fit_similarity(from_fit)
    # this run's correction: the new total after undoing the one applied
    A, t = A1 @ Ai, A1 @ ti + t1
    C0 = cams[["local_x", "local_y", "local_z"]].to_numpy(float)
    report["correction_enu_m"] = [round(float(v), 3) for v in (_apply(A, t, C0) - C0).mean(0)]
    report["correction_sim3"] = np.column_stack([A, t]).tolist()
    report["correction_scale"] = round(float(A[2, 2]), 6)
    report["correction_heading_deg"] = round(float(-math.degrees(math.atan2(A[1, 0], A[0, 0]))), 4)
    report["total_correction_sim3"] = np.column_stack([A1, t1]).tolist()
    Cfit = _apply(Ai, ti, C0)
    report["total_correction_enu_m"] = [float(v) for v in (_apply(A1, t1, Cfit) - Cfit).mean(0)]
    report["offsets_from_fit_enu_m"] = {d: [float(x) for x in np.median(g - X, axis=0)]
                                        for d, (X, g) in from_fit.items() if d not in built_from}
    report["pairs_from_fit"] = {d: np.round(np.column_stack([X, g]), 3).tolist() for d, (X, g) in from_fit.items()
                                if d not in built_from}
    report["drives_used"] = len(from_fit)
    report["pairs_used"] = kept

    # the model, its stored matrix and both geometric tables move by the correction
    ref.rec.transform(pycolmap.Sim3d(np.column_stack([A, t])))
    T = np.asarray(json.loads(model["model_to_local"]), float)
    T = np.column_stack([A @ T[:, :3], A @ T[:, 3] + t])
    frame = ref.frame
    prev_report["georegistration_refined"] = report
    row = {c: model[c] for c in model.index if c != "feature_id"}
    row.update(model_to_local=json.dumps(T.tolist()), report=json.dumps(prev_report), **model_columns(ref.rec))
    pts = store.read("geometric_points")
    moved = {}
    for name, df in (("geometric_cameras", cams), ("geometric_points", pts)):
        df = df.copy()
        X = _apply(A, t, df[["local_x", "local_y", "local_z"]].to_numpy(float))
        for k, c in enumerate(("local_x", "local_y", "local_z")):
            df[c] = X[:, k]
        lon, lat, h = frame.to_wgs84(X[:, 0], X[:, 1], X[:, 2])
        df["geometry"] = [Point(float(a), float(b), float(c)) for a, b, c in zip(lon, lat, h)]
        moved[name] = df
    _turn_cameras(moved["geometric_cameras"], ref.rec)
    params = dict(drives=list(drives), every=every, **({"with_map": True} if with_map else {}))
    with store.stage("georegister", params) as w:
        for name, df in moved.items():
            w.update(name, df)
        w.update("geometric_models", [dict(feature_id=int(model["feature_id"]), **row)])
        if with_map:
            report["map_moved"] = _move_map(w, store, frame, A, t)
        w.report = {k: v for k, v in report.items() if k != "pairs_from_fit"}   # the pairs stay in the model's
    return report


def _turn_cameras(cams, rec):
    """The cameras' orientation columns from the moved model (its heading turned with the correction)."""
    for i, name in zip(cams.index, cams["image"]):
        im = rec.find_image_with_name(name)
        if im is None or not im.has_pose:
            continue
        cols = orientation_columns(im)
        cams.loc[i, list(cols)] = list(cols.values())


def _move_map(w, store, frame, A, t):
    """Move the map's layers by x -> A x + t (east, north, up metres in ``frame``), hand-edited signs apart.
    Returns {layer: features moved}."""
    def shift(lon, lat, h):
        X = _apply(A, t, np.column_stack(frame.to_local(lon, lat, h)))
        return frame.to_wgs84(X[:, 0], X[:, 1], X[:, 2])

    def shift_geoms(geoms):
        def f(coords):
            c = np.asarray(coords, float)
            z = c[:, 2] if c.shape[1] > 2 else np.zeros(len(c))
            lon, lat, h = shift(c[:, 0], c[:, 1], z)
            return np.column_stack([lon, lat, h][:c.shape[1]])
        return [shapely.transform(g, f, include_z=g.has_z) if g is not None else None for g in geoms]

    edited = set(store.edited_features("semantic_signs"))
    moved = {}
    for layer in MAP_LAYERS:
        df = store.read(layer)
        if layer == "semantic_signs":
            df = df[~df["feature_id"].isin(edited)]
        if not len(df):
            continue
        df = df.copy()
        df["geometry"] = shift_geoms(df.geometry)
        w.update(layer, df)
        moved[layer] = len(df)
    ob = store.read("sign_observations")
    ob = ob[~ob["semantic_feature_id"].isin(edited)]
    if len(ob):
        ob = ob.copy()
        lon, lat, h = shift(ob["lon"].to_numpy(float), ob["lat"].to_numpy(float), ob["h"].fillna(0).to_numpy(float))
        ob["lon"], ob["lat"], ob["h"] = lon, lat, h
        w.update("sign_observations", ob)
        moved["sign_observations"] = len(ob)
    return moved
