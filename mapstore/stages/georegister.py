"""``mapstore georegister``: geo-register the geometric layer with the GPS of several drives.

``reconstruct`` aligns the model to the GPS of the drive it was built from.
Consumer GPS carries a slow bias (metres, drifting over minutes) that is
nearly constant over one drive, so the whole map inherits that drive's bias:
the shape is right, the place is off by one common offset. Other drives of
the same street carry other, independent biases. This stage registers a
sample of each later drive's frames into the model (pose method 1 of the
real-time layer, against the nearest reference images), takes each drive's
median offset between its GPS and its registered camera centres, and moves
the model by the mean of the drives' offsets (the reconstruction's own
drives count as offset zero: the fit already absorbed theirs). With n drives
of independent bias the common error shrinks about as 1/sqrt(n).

The correction is a translation in the local east-north-up frame: the
rotation and scale come from the reconstruction's trajectory shape, which
the bias does not change. It rewrites the geometric layer (cameras, points,
the stored model) as one version, and runs before build-map, so that every
later layer is built on the refined geometry. Offsets are remembered
relative to the reconstruction's fit, so a later run with a new drive
averages over every drive so far; naming a drive again measures it anew.
"""

import json

import cv2
import numpy as np
import pycolmap
import shapely
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.geo import lon_lat_h
from mapstore.geometry.registration import PoseEstimator, Reference, quiet_colmap
from mapstore.geometry.sfm import model_columns
from mapstore.io import frames as frames_mod

MIN_REGISTERED = 5   # frames a drive needs registered for its offset to count


def drive_offsets(store, ref, drive, every=10, progress=None):
    """GPS minus registered camera centre (local ENU metres) for every ``every``-th frame of ``drive``."""
    frames = frames_mod.read(store, drive)
    gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
    first = cv2.imread(str(store.root / frames["image"].iloc[0]))
    if first is None:
        raise BadInput(f"cannot read {frames['image'].iloc[0]}; ingest the drive again with --replace")
    h, w = first.shape[:2]
    poser = PoseEstimator(ref, w, h, tracking=False, register_width=None)   # offline: every feature counts
    n = len(frames)
    picks = range(0, n, every)
    out = []
    for done, k in enumerate(picks):
        img = cv2.imread(str(store.root / frames["image"].iloc[k]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise BadInput(f"cannot read {frames['image'].iloc[k]}; ingest the drive again with --replace")
        heading = gps[min(k + 3, n - 1)] - gps[max(k - 3, 0)]
        r = poser.register(img, gps[k], heading)
        if r is not None:
            out.append(gps[k] - np.asarray(r[1], float))
        if progress:
            progress(f"georegister {drive}", done + 1, len(picks))
    return np.array(out).reshape(-1, 3)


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
    # offsets are kept relative to the reconstruction's own fit, so that a later run with a new drive
    # averages over every drive so far instead of starting again from the current position
    applied = np.array(prev.get("total_correction_enu_m", [0.0, 0.0, 0.0]), float)
    from_fit = {d: np.array(v, float) for d, v in prev.get("offsets_from_fit_enu_m", {}).items()}
    cams = store.read("geometric_cameras")
    report = dict(reconstruction_drives=built_from, drives={})
    for d in drives:
        if d in built_from:
            raise BadInput(f"{d} is a drive the model was reconstructed from; name later drives")
        off = drive_offsets(store, ref, d, every=every, progress=progress)
        entry = dict(registered=len(off))
        if len(off) >= MIN_REGISTERED:
            med = np.median(off, axis=0)
            from_fit[d] = med + applied
            entry["offset_enu_m"] = [round(float(v), 3) for v in med]
        else:
            entry["skipped"] = f"only {len(off)} frames registered (needs {MIN_REGISTERED})"
        report["drives"][d] = entry
    if not any("offset_enu_m" in e for e in report["drives"].values()):
        raise BadInput("no drive could be registered into the model often enough; is it the same street?")
    # the reconstruction's drives count as offset zero: its fit centred their residuals already
    total = np.sum(list(from_fit.values()), axis=0) / (len(built_from) + len(from_fit))
    t = total - applied
    report["correction_enu_m"] = [round(float(v), 3) for v in t]
    report["total_correction_enu_m"] = [float(v) for v in total]
    report["offsets_from_fit_enu_m"] = {d: [float(x) for x in v] for d, v in from_fit.items()}
    report["drives_used"] = len(built_from) + len(from_fit)

    # the model, its stored matrix and both geometric tables move by t
    ref.rec.transform(pycolmap.Sim3d(np.column_stack([np.eye(3), t])))
    T = np.asarray(json.loads(model["model_to_local"]), float)
    T[:, 3] += t
    frame = ref.frame
    prev_report["georegistration_refined"] = report
    row = {c: model[c] for c in model.index if c != "feature_id"}
    row.update(model_to_local=json.dumps(T.tolist()), report=json.dumps(prev_report), **model_columns(ref.rec))
    pts = store.read("geometric_points")
    moved = {}
    for name, df in (("geometric_cameras", cams), ("geometric_points", pts)):
        df = df.copy()
        for k, c in enumerate(("local_x", "local_y", "local_z")):
            df[c] = df[c] + t[k]
        lon, lat, h = frame.to_wgs84(df["local_x"].to_numpy(), df["local_y"].to_numpy(), df["local_z"].to_numpy())
        df["geometry"] = [Point(float(a), float(b), float(c)) for a, b, c in zip(lon, lat, h)]
        moved[name] = df
    params = dict(drives=list(drives), every=every, **({"with_map": True} if with_map else {}))
    with store.stage("georegister", params) as w:
        for name, df in moved.items():
            w.update(name, df)
        w.update("geometric_models", [dict(feature_id=int(model["feature_id"]), **row)])
        if with_map:
            report["map_moved"] = _move_map(w, store, frame, t)
        w.report = report
    return report


def _move_map(w, store, frame, t):
    """Translate the map's layers by ``t`` (east, north, up metres in ``frame``), hand-edited signs apart.
    Returns {layer: features moved}."""
    def shift(lon, lat, h):
        e, n, u = frame.to_local(lon, lat, h)
        return frame.to_wgs84(e + t[0], n + t[1], u + t[2])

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
