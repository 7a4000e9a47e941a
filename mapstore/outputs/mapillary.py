"""The semantic layer as Mapillary-style map features (the shape of Mapillary's API v4 ``map_features``).

Each sign is one feature: ``id`` (the stable feature_id), ``object_value`` (its
class, already in Mapillary's ``{category}--{name}--g{N}`` taxonomy),
``object_type`` ``trafficsign``, ``geometry`` (GeoJSON point, lon/lat),
``first_seen_at`` / ``last_seen_at`` (ISO 8601 UTC) and ``detections``: the
detection boxes that support it. Those are the boxes of its class that hold
the sign's projection in the model's reference images (the images build-map
clustered it from) and the later drives' per-frame detections of its class
within ``SUPPORT_RADIUS_M`` of it. Where no supporting detection has a time
(photos without capture times) the dates fall back to the map's own dates.
"""

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from mapstore.errors import BadInput, StoreExists
from mapstore.geo import distance_m, lon_lat_h
from mapstore.outputs.diff import dumps
from mapstore.store.colmap import load_model

SUPPORT_RADIUS_M = 5.0   # a later drive's detection this close to a sign, of its class, is a sighting of it
BOX_MARGIN = 0.25        # a projection this share of the box's size outside it still falls on the sign


def map_features(store, at=None):
    """The semantic layer (at version ``at``) as a list of Mapillary-style map features."""
    signs = store.read("semantic_signs", at=at)
    support = reference_support(store, signs) if len(signs) else {}
    later = later_support(store, signs) if len(signs) else {}
    temp = {int(r["semantic_feature_id"]): r for r in store.rows("temporary_signs")
            if r.get("semantic_feature_id") is not None}
    out = []
    for s in signs.itertuples():
        fid = int(s.feature_id)
        dets = support.get(fid, []) + later.get(fid, [])
        times = sorted(d["captured_at"] for d in dets if d["captured_at"])
        t = temp.get(fid, {})
        first = times[0] if times else t.get("first_seen") or s.date_detected
        last = times[-1] if times else t.get("last_seen") or s.date_detected
        confidence = None if s.confidence is None or s.confidence != s.confidence else float(s.confidence)
        out.append(dict(id=str(fid), object_value=s.sign_class, object_type="trafficsign",
                        geometry=dict(type="Point", coordinates=[round(float(s.geometry.x), 8),
                                                                 round(float(s.geometry.y), 8)]),
                        first_seen_at=first, last_seen_at=last, confidence=confidence,
                        detections=dict(data=dets)))
    return out


def export(store, out_path, at=None, overwrite=False):
    """Write ``{"data": [map features]}`` to ``out_path``; returns the number of features."""
    out_path = Path(out_path)
    if out_path.exists() and not overwrite:
        raise StoreExists(f"{out_path} exists; pass --overwrite to replace it")
    at_id = None if at is None else store.resolve_version(at)
    feats = map_features(store, at_id)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(dumps(dict(data=feats)), encoding="utf-8")
        os.replace(tmp, out_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return len(feats)


def reference_support(store, signs):
    """{sign feature_id: detections} from the reference images whose boxes of its class hold its projection."""
    try:
        rec, frame, _ = load_model(store)
    except BadInput:
        return {}
    cams = {r["image"]: r for r in store.rows("geometric_cameras")}
    boxes = defaultdict(list)
    for r in store.rows("frame_detections"):
        boxes[r["image"]].append(r)
    lon, lat, h = lon_lat_h(signs.geometry)
    local = np.column_stack(frame.to_local(lon, lat, h))
    out = defaultdict(list)
    for im in rec.images.values():
        if not im.has_pose or im.name not in boxes:
            continue
        for k, (fid, cls) in enumerate(zip(signs["feature_id"], signs["sign_class"])):
            if (im.cam_from_world() * local[k])[2] <= 0:   # behind the camera
                continue
            uv = im.project_point(local[k])
            if uv is None:
                continue
            for b in boxes[im.name]:
                mx, my = BOX_MARGIN * (b["box_x1"] - b["box_x0"]), BOX_MARGIN * (b["box_y1"] - b["box_y0"])
                if b["sign_class"] == cls and b["box_x0"] - mx <= uv[0] <= b["box_x1"] + mx \
                        and b["box_y0"] - my <= uv[1] <= b["box_y1"] + my:
                    out[int(fid)].append(_detection(b, cams.get(im.name, {}).get("frame_time"), "reference"))
    return out


def later_support(store, signs):
    """{sign feature_id: detections} of later drives, of its class, within SUPPORT_RADIUS_M of it."""
    dets = store.read("realtime_detections")
    out = defaultdict(list)
    if not len(dets):
        return out
    images = {(r["drive"], int(r["frame_index"])): r["image"] for r in store.rows("frames")}
    dets["image"] = [images.get((d, int(k))) for d, k in zip(dets["drive"], dets["frame_index"])]
    for s in signs.itertuples():
        same = dets[dets["sign_class"] == s.sign_class]
        if not len(same):
            continue
        dx, dy = same.geometry.x.to_numpy(), same.geometry.y.to_numpy()
        d = distance_m(np.full_like(dx, s.geometry.x), np.full_like(dy, s.geometry.y), dx, dy)
        for r in same[d <= SUPPORT_RADIUS_M].to_dict("records"):
            out[int(s.feature_id)].append(_detection(r, r["time"], "later drive"))
    return out


def _detection(r, when, source):
    return dict(id=f"{r['drive']}:{r['frame_index']}:{r['feature_id']}", drive=r["drive"],
                image=dict(frame_index=int(r["frame_index"]), captured_at=when, path=r.get("image")),
                captured_at=when, value=r["sign_class"], score=float(r["score"]),
                bbox=[float(r[k]) for k in ("box_x0", "box_y0", "box_x1", "box_y1")], source=source)


def read(path):
    """A Mapillary-style map features file back (for tests and tools)."""
    return json.loads(Path(path).read_text())["data"]
