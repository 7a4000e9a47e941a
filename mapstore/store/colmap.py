"""The COLMAP model in the store: the geometric layer's rows of a reconstruction, the model's binary files
in ``geometric_models``, the reference images' features, and the model read back or exported.
"""

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pycolmap
from shapely.geometry import Point

from mapstore.errors import BadInput
from mapstore.geo import LocalFrame
from mapstore.store.blobs import npy_bytes


def reference_features(db, rec, frames, by_name):
    """Each registered image's triangulated keypoints with descriptors and 3D point ids."""
    d = pycolmap.Database.open(str(db))
    rows = []
    try:
        db_images = {im.name: im.image_id for im in d.read_all_images()}
        for im in rec.images.values():
            if not im.has_pose or im.name not in db_images:
                continue
            desc = d.read_descriptors(db_images[im.name])
            desc = np.asarray(desc.data if hasattr(desc, "data") else desc)
            pts = im.points2D
            idx = [k for k, p in enumerate(pts) if p.has_point3D()]
            if not idx:
                continue
            kp = np.array([pts[k].xy for k in idx], np.float32)
            pid = np.array([pts[k].point3D_id for k in idx], np.int64)
            cam = im.camera
            rows.append(dict(image=im.name, drive=frames["drive"].iloc[by_name[im.name]],
                             camera_params=json.dumps(dict(model=cam.model_name, width=cam.width, height=cam.height,
                                                           params=[float(v) for v in cam.params])),
                             keypoints=npy_bytes(kp), descriptors=npy_bytes(desc[idx].astype(np.uint8)),
                             point3d_ids=npy_bytes(pid)))
    finally:
        d.close()
    return rows


def orientation_columns(im):
    """The geometric_cameras columns of an image's orientation: its cam_from_world quaternion and the
    compass heading of its viewing direction (degrees from north, the model's y)."""
    R = im.cam_from_world().rotation
    q = R.quat  # x, y, z, w
    view = R.matrix().T @ np.array([0.0, 0.0, 1.0])
    return dict(qw=float(q[3]), qx=float(q[0]), qy=float(q[1]), qz=float(q[2]),
                heading_deg=float(math.degrees(math.atan2(view[0], view[1])) % 360))


def layer_rows(rec, imgs, frames, by_name, frame):
    cams = []
    C = np.array([im.projection_center() for im in imgs])
    lon, lat, h = frame.to_wgs84(C[:, 0], C[:, 1], C[:, 2])
    for k, im in enumerate(imgs):
        row = frames.iloc[by_name[im.name]]
        cam = im.camera
        cams.append(dict(
            drive=row["drive"], image=im.name, frame_time=row["time"], **orientation_columns(im),
            camera_model=cam.model_name, width=int(cam.width), height=int(cam.height),
            focal_px=float(cam.mean_focal_length()), params=json.dumps([float(v) for v in cam.params]),
            local_x=float(C[k, 0]), local_y=float(C[k, 1]), local_z=float(C[k, 2]),
            n_points=int(im.num_points3D), geometry=Point(float(lon[k]), float(lat[k]), float(h[k]))))
    pts = list(rec.points3D.items())
    if pts:
        X = np.array([p.xyz for _, p in pts])
        plon, plat, ph = frame.to_wgs84(X[:, 0], X[:, 1], X[:, 2])
    points = []
    for k, (pid, p) in enumerate(pts):
        points.append(dict(
            feature_id=int(pid), color_r=int(p.color[0]), color_g=int(p.color[1]), color_b=int(p.color[2]),
            error=float(p.error), track_length=int(p.track.length()), local_x=float(X[k, 0]), local_y=float(X[k, 1]),
            local_z=float(X[k, 2]), geometry=Point(float(plon[k]), float(plat[k]), float(ph[k]))))
    return cams, points


# COLMAP's binary model files and the geometric_models columns that hold them
MODEL_FILES = (("cameras", "cameras_bin"), ("images", "images_bin"), ("points3D", "points3d_bin"),
               ("frames", "frames_bin"), ("rigs", "rigs_bin"))


def model_columns(rec):
    """The reconstruction as geometric_models columns: each COLMAP binary file's bytes (None if absent)."""
    with tempfile.TemporaryDirectory() as tmp:
        rec.write_binary(tmp)
        return {col: (Path(tmp) / f"{name}.bin").read_bytes() if (Path(tmp) / f"{name}.bin").exists() else None
                for name, col in MODEL_FILES}


def load_model(store):
    """The stored COLMAP model (local ENU frame), its :class:`LocalFrame` and its row."""
    rows = store.read("geometric_models")
    if not len(rows):
        raise BadInput(f"{store.path.name} has no geometric model yet; run mapstore reconstruct first")
    r = rows.iloc[-1]
    with tempfile.TemporaryDirectory() as tmp:
        for name, col in MODEL_FILES:
            if r[col] is not None:
                (Path(tmp) / f"{name}.bin").write_bytes(r[col])
        rec = pycolmap.Reconstruction(tmp)
    return rec, LocalFrame(float(r["origin_lon"]), float(r["origin_lat"]), float(r["origin_h"])), r


def export_colmap(store, outdir, fmt="text"):
    """Write the stored COLMAP model (in the local ENU frame) as a COLMAP text or binary model."""
    rec, _, r = load_model(store)
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    if fmt == "text":
        rec.write_text(str(outdir))
    elif fmt == "binary":
        rec.write_binary(str(outdir))
    else:
        raise BadInput("--format must be text or binary")
    (outdir / "local_frame.json").write_text(json.dumps(dict(origin_lon=r["origin_lon"], origin_lat=r["origin_lat"],
                                                            origin_h=r["origin_h"], frame="east-north-up, metres")))
    return rec.num_reg_images(), rec.num_points3D()
