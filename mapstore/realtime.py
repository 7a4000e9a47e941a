"""``mapstore observe``: the real-time layer of a later drive (steps B.1.1, B.1.2, B.1.3 and B.2).

For every frame: a camera pose, the sign detections, and their 3D position.

Pose, method 1: the frame's SIFT features are matched (FLANN, ratio test)
with the GPS-nearest reference images, whose keypoints carry 3D point ids;
pycolmap solves the absolute pose with LO-RANSAC and refines it. The first
registrations also refine the focal length: a later drive is often another
camera. Method 2, between registrations: the position from GPS (corrected by
the offset the last registration found), the orientation propagated with
R_t = R_{t-1} R'^T_{t-1} R'_t from the nearest reference images' R'.

Localization: the 3D localization network's (lateral, height, depth) at the
box's sign pixels gives B in the camera frame, P = R^T B + C in the world.
Observations of one sign across frames are tracked (class, box, time) and
averaged within a radius; the track's box centres are also triangulated, and
each sign keeps the method with the smaller expected error.
"""

import json
import time
from collections import Counter, defaultdict

import cv2
import numpy as np
import pycolmap
from shapely.geometry import Point

from . import frames as frames_mod
from . import localizer as loc
from .detect import unpack_probs
from .errors import BadInput
from .geo import lon_lat_h
from .localize import track_detections, triangulate, triangulation_error
from .perception import for_inference
from .reconstruct import load_model, npy_load
from .synth import SEG_CLASSES, read_signs

SIGN = SEG_CLASSES.index("traffic-sign")
# prior orientation uncertainty of each pose method (degrees), for the triangulation's expected error
POSE_ANGLE_SIGMA_DEG = {"registered": 1.5, "tracked": 1.5, "propagated": 2.5}


class Reference:
    """The reference images of the geometric layer: poses, keypoints with 3D points, descriptors."""

    def __init__(self, store):
        self.rec, self.frame, _ = load_model(store)
        self.images = {im.name: im for im in self.rec.images.values() if im.has_pose}
        feats = {}
        for name, kp, desc, pid in store.stream("reference_features", ["image", "keypoints", "descriptors",
                                                                        "point3d_ids"]):
            if name in self.images:
                feats[name] = (npy_load(kp), npy_load(desc).astype(np.float32), npy_load(pid))
        if not feats:
            raise BadInput("the geometric layer has no reference features; run mapstore reconstruct again")
        self.names = sorted(feats)
        self.feats = feats
        self.centres = np.array([self.images[n].projection_center() for n in self.names])
        self.rotations = [self.images[n].cam_from_world().rotation.matrix() for n in self.names]
        self.views = np.array([R.T @ np.array([0.0, 0, 1]) for R in self.rotations])
        self.camera = self.images[self.names[0]].camera

    def nearest(self, position, heading_vec=None, k=1):
        """Indices of the ``k`` reference images nearest ``position`` (facing within 60 degrees, if given)."""
        d = np.linalg.norm(self.centres[:, :2] - np.asarray(position)[:2], axis=1)
        if heading_vec is not None:
            facing = self.views[:, :2] @ (heading_vec[:2] / max(np.linalg.norm(heading_vec[:2]), 1e-9)) > 0.5
            d = np.where(facing, d, d + 1e6)
        return np.argsort(d)[:k]


def _sift():
    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = 4096
    opts.sift.first_octave = 0
    return pycolmap.Sift(opts, device=pycolmap.Device.cpu)


def _to_uint8_scale(desc):
    # COLMAP stores SIFT descriptors as round(min(255, 512 d)); compare like with like
    return np.minimum(np.round(desc * 512.0), 255.0).astype(np.float32)


class PoseEstimator:
    """Method 1 (registration into the SfM model) and method 2 (GPS + propagated orientation)."""

    def __init__(self, ref, width, height, every=10, min_inliers=40, focal_px=None, tracking=True):
        self.ref = ref
        self.tracking = tracking
        self.every = every
        self.min_inliers = min_inliers
        c = ref.camera
        scale = width / c.width
        f = focal_px or c.mean_focal_length() * scale
        self.camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height,
                                      params=[f, width / 2.0, height / 2.0])
        self.fixed_focal = focal_px is not None
        self.focals = []
        self.sift = _sift()
        self.flann = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=48))
        self.last = None            # (R, C, reference index) of the previous frame
        self.offset = np.zeros(3)   # registered centre minus GPS, from the last registration
        self.since = None
        self.counts = defaultdict(int)
        self.track_gray = self.track_p2 = self.track_p3 = None
        self.track_start = 0

    def register(self, gray, gps, heading_vec):
        kp, desc = self.sift.extract(gray)
        if len(kp) < 20:
            return None
        desc = _to_uint8_scale(desc)
        p2, p3 = [], []
        for i in self.ref.nearest(gps, heading_vec, k=2):
            rkp, rdesc, rpid = self.ref.feats[self.ref.names[i]]
            if len(rdesc) < 2:
                continue
            for pair in self.flann.knnMatch(desc, rdesc, k=2):
                if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance:
                    p2.append(kp[pair[0].queryIdx, :2])
                    p3.append(self.ref.rec.points3D[int(rpid[pair[0].trainIdx])].xyz)
        if len(p2) < self.min_inliers:
            return None
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = 8.0
        ref_opts = pycolmap.AbsolutePoseRefinementOptions()
        refine_focal = not self.fixed_focal and len(self.focals) < 5
        ref_opts.refine_focal_length = refine_focal
        cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=self.camera.width, height=self.camera.height,
                              params=list(self.camera.params))
        r = pycolmap.estimate_and_refine_absolute_pose(np.array(p2, float), np.array(p3, float), cam, est, ref_opts)
        if r is None or r["num_inliers"] < self.min_inliers:
            return None
        if refine_focal:
            f = cam.mean_focal_length()
            if 0.5 < f / self.camera.mean_focal_length() < 2.0:
                self.focals.append(f)
                self.camera.params = [float(np.median(self.focals)), self.camera.width / 2.0, self.camera.height / 2.0]
        pose = r["cam_from_world"]
        inl = np.asarray(r["inlier_mask"], bool)
        self._keep_tracks(gray, np.array(p2, np.float32)[inl], np.array(p3, float)[inl])
        return pose.rotation.matrix(), pose.inverse().translation, int(r["num_inliers"])

    def _keep_tracks(self, gray, p2, p3):
        self.track_gray, self.track_p2, self.track_p3 = gray, p2, p3
        self.track_start = len(p2)

    def track(self, gray):
        """Pose by following the last registration's 2D-3D inliers with optical flow (KLT), then PnP.

        Beyond the paper: between registrations the 3D points stay known, so
        every frame gets a pose from the model instead of from the GPS.
        """
        if self.track_gray is None or len(self.track_p2) < self.min_inliers:
            return None
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(self.track_gray, gray, self.track_p2.reshape(-1, 1, 2), None,
                                              winSize=(21, 21), maxLevel=3)
        ok = st.ravel() == 1
        if ok.sum() < self.min_inliers:
            return None
        p2, p3 = nxt.reshape(-1, 2)[ok], self.track_p3[ok]
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.ransac.max_error = 4.0
        r = pycolmap.estimate_and_refine_absolute_pose(p2.astype(float), p3, self.camera, est)
        if r is None or r["num_inliers"] < self.min_inliers:
            return None
        inl = np.asarray(r["inlier_mask"], bool)
        self.track_gray, self.track_p2, self.track_p3 = gray, p2[inl].astype(np.float32), p3[inl]
        pose = r["cam_from_world"]
        return pose.rotation.matrix(), pose.inverse().translation, int(r["num_inliers"])

    def pose(self, frame_i, gray, gps, heading_vec):
        """(R cam-from-world, C centre, method, inliers) of one frame; ``gps`` in the local frame."""
        due = self.last is None or self.since is None or frame_i - self.since >= self.every
        if due:
            self.counts["method1_tried"] += 1
            got = self.register(gray, gps, heading_vec)
            if got is not None:
                R, C, n = got
                self.offset = C - gps
                self.since = frame_i
                self.last = (R, C, self.ref.nearest(C, R.T[2], 1)[0])
                self.counts["method1"] += 1
                return R, C, "registered", n
            self.counts["method1_failed"] += 1
        if self.last is None:
            self.counts["no_pose"] += 1
            return None
        if self.tracking:
            got = self.track(gray)
            if got is not None:
                R, C, n = got
                self.offset = C - gps
                self.last = (R, C, self.ref.nearest(C, R.T[2], 1)[0])
                self.counts["tracked"] += 1
                if n < 0.3 * self.track_start:  # the followed points are running out: register next frame
                    self.since = None
                return R, C, "tracked", n
            self.counts["tracking_lost"] += 1
            self.track_gray = None
        R_prev, _, j_prev = self.last
        C = gps + self.offset
        j = self.ref.nearest(C, R_prev.T[2], 1)[0]
        # R_t = R_{t-1} R'^T_{t-1} R'_t: the reference images' relative rotation carried over
        R = R_prev @ self.ref.rotations[j_prev].T @ self.ref.rotations[j]
        self.last = (R, C, j)
        self.counts["method2"] += 1
        return R, C, "propagated", 0


def box_support(sign_prob, box, width, height):
    """Share of a box's cells that the segmenter calls sign (a red car read as a stop sign is a vehicle)."""
    h, w = sign_prob.shape
    x0, x1 = int(box[0] * w / width), int(np.ceil(box[2] * w / width))
    y0, y1 = int(box[1] * h / height), int(np.ceil(box[3] * h / height))
    return float((sign_prob[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)] > 0.5).mean())


def box_offset(B, box, width, height, sign_prob=None):
    """The camera-frame offset of a box: the median over its sign pixels (its centre cells if none)."""
    h, w = B.shape[1:]
    x0, x1 = int(box[0] * w / width), int(np.ceil(box[2] * w / width))
    y0, y1 = int(box[1] * h / height), int(np.ceil(box[3] * h / height))
    x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)
    cells = B[:, y0:y1, x0:x1].reshape(3, -1)
    m = sign_prob[y0:y1, x0:x1].reshape(-1) > 0.5 if sign_prob is not None else np.zeros(cells.shape[1], bool)
    if m.sum() >= 1:
        cells = cells[:, m]
    else:  # the box's background would pull the depth far behind the sign: take its centre cell
        cy, cx = min(int((box[1] + box[3]) / 2 * h / height), h - 1), min(int((box[0] + box[2]) / 2 * w / width), w - 1)
        cells = B[:, cy:cy + 1, cx:cx + 1].reshape(3, -1)
    return np.median(cells, axis=1)


def _quiet_colmap():
    pycolmap.logging.minloglevel = 2


def _observe_frames(store, drive, lo, hi, every, u_min, u_max, focal_px, tracking, ctx=None, progress=None):
    """Poses and 3D sign detections of the drive's frames ``lo``..``hi - 1`` (positions in time order).

    A run of frames has its own pose estimator, which starts by registering, so runs are independent:
    ``observe --engine dask`` hands them to Dask workers. ``ctx``: (frames, reference, localizer) when the
    caller has them loaded already."""
    frames, ref, net = ctx or (frames_mod.read(store, drive), Reference(store), for_inference(loc.load(store)[0]))
    gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
    f0, f1 = int(frames["frame_index"].iloc[lo]), int(frames["frame_index"].iloc[hi - 1])
    span = "drive = ? AND frame_index >= ? AND frame_index <= ?"
    dets = defaultdict(list)
    for row in store.stream("frame_detections", ["frame_index", "sign_class", "score", "box_x0", "box_y0", "box_x1",
                                                 "box_y1"], where=span, args=(drive, f0, f1)):
        dets[row[0]].append(row)
    segs = {}   # compressed sign maps, a few tens of kB a frame
    for fi, blob in store.stream("frame_segmentations", ["frame_index", "probs"], where=span, args=(drive, f0, f1)):
        segs[fi] = blob
    first = cv2.imread(str(store.root / frames["image"].iloc[lo]))
    if first is None:
        raise BadInput(f"cannot read {frames['image'].iloc[lo]}; ingest the drive again with --replace")
    height, width = first.shape[:2]
    poser = PoseEstimator(ref, width, height, every=every, focal_px=focal_px, tracking=tracking)
    timings = defaultdict(float)
    per_frame, poses = [], {}
    n = len(frames)
    for k in range(lo, hi):
        r = frames.iloc[k]
        t0 = time.perf_counter()
        img = cv2.imread(str(store.root / r["image"]))
        if img is None:
            raise BadInput(f"cannot read {r['image']}; ingest the drive again with --replace")
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        heading = gps[min(k + 3, n - 1)] - gps[max(k - 3, 0)]
        t1 = time.perf_counter()
        p = poser.pose(k, gray, gps[k], heading)
        t2 = time.perf_counter()
        timings["read_s"] += t1 - t0
        timings["pose_s"] += t2 - t1
        if p is None:
            continue
        R, C, method, inliers = p
        fi = int(r["frame_index"])
        poses[fi] = (R, C, method)
        fd = dets.get(fi, [])
        if not fd:
            continue
        t3 = time.perf_counter()
        B = loc.predict(net, [img])[0]
        sp = unpack_probs(segs[fi])[SIGN] if fi in segs else None
        timings["localize_s"] += time.perf_counter() - t3
        for _, cls, score, x0, y0, x1, y1 in fd:
            b = box_offset(B, (x0, y0, x1, y1), width, height, sp)
            support = box_support(sp, (x0, y0, x1, y1), width, height) if sp is not None else 1.0
            dist = float(np.linalg.norm(b))
            P = R.T @ b + C       # P = R^T B + C
            per_frame.append(dict(frame_index=fi, time=r["time"], sign_class=cls, score=float(score),
                                  box=(x0, y0, x1, y1), B=b, P=P, distance=dist, R=R, C=C, pose_method=method,
                                  in_range=u_min <= dist <= u_max, support=support))
        if progress and (k - lo) % 10 == 0:
            progress("observe", k - lo + 1, n)
    return dict(per_frame=per_frame, poses=poses, counts=dict(poser.counts), timings=dict(timings),
                focal=float(poser.camera.mean_focal_length()), width=width, height=height)


def _observe_run(path, drive, lo, hi, kw):
    """One Dask task: a run of frames, read from the store at ``path`` (on a disk the workers share)."""
    from .store import Store

    _quiet_colmap()
    with Store.open(path) as s:
        return _observe_frames(s, drive, lo, hi, **kw)


def _observe_on_dask(store, drive, n, kw, run_frames, scheduler, progress):
    from distributed import as_completed

    from .cluster import dask_client

    with dask_client(scheduler) as client:
        futures = [client.submit(_observe_run, str(store.path), drive, lo, min(lo + run_frames, n), kw, pure=False)
                   for lo in range(0, n, run_frames)]
        for done, _ in enumerate(as_completed(futures), 1):
            if progress:
                progress("observe", min(done * run_frames, n), n)
        return client.gather(futures)   # in frame order


def run(store, drive, every=10, u_min=2.0, u_max=None, group_radius=10.0, truth=None, progress=None,
        focal_px=None, tracking=True, min_frames=5, engine="local", scheduler=None, run_frames=100):
    """Observe ``drive``: poses, detections, 3D positions, tracked signs; one new version. Returns the report.

    ``engine`` "dask" cuts the drive into runs of ``run_frames`` frames, observed as Dask tasks (a local
    cluster, or ``scheduler``); grouping and the write stay here, in one version."""
    if u_max is not None and not 0 <= u_min < u_max:
        raise BadInput("the distance range needs 0 <= --min-distance < --max-distance")
    if every < 1:
        raise BadInput("--register-every must be at least 1")
    if min_frames < 1:
        raise BadInput("--min-frames must be at least 1")
    if engine not in ("local", "dask"):
        raise BadInput(f"unknown --engine {engine!r}; use local or dask")
    if engine == "dask" and run_frames < 2 * every:
        raise BadInput("--run-frames must be at least twice --register-every (each run starts by registering)")
    _quiet_colmap()
    frames = frames_mod.read(store, drive)
    ref = Reference(store)
    net, card = loc.load(store)
    if u_max is None:
        u_max = loc.distance_limit(card)
    frame = ref.frame
    if not store.count("frame_segmentations", where="drive = ?", args=(drive,)):
        raise BadInput(f"drive {drive!r} has no detections yet; run mapstore detect {store.path.name} --drive {drive}")
    vehicle = next((r["vehicle"] for r in store.rows("drives") if r["drive"] == drive), None)
    n = len(frames)
    kw = dict(every=every, u_min=u_min, u_max=u_max, focal_px=focal_px, tracking=tracking)
    if engine == "dask":
        parts = _observe_on_dask(store, drive, n, kw, run_frames, scheduler, progress)
    else:
        parts = [_observe_frames(store, drive, 0, n, ctx=(frames, ref, for_inference(net)), progress=progress, **kw)]
    if progress:
        progress("observe", n, n)
    per_frame = [d for p in parts for d in p["per_frame"]]
    poses = {k: v for p in parts for k, v in p["poses"].items()}
    counts, timings = Counter(), Counter()
    for p in parts:
        counts.update(p["counts"])
        timings.update(p["timings"])
    if not poses:
        raise BadInput(f"no frame of {drive!r} could be placed in the model: is it the same street?")
    w0, h0 = parts[0]["width"], parts[0]["height"]
    f = float(np.median([p["focal"] for p in parts]))
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=w0, height=h0, params=[f, w0 / 2.0, h0 / 2.0])
    obs = group(per_frame, poses, camera, card, group_radius, min_frames=min_frames)
    report = dict(drive=drive, frames=n, frames_posed=len(poses), detections=len(per_frame),
                  detections_in_range=sum(d["in_range"] for d in per_frame), signs=len(obs),
                  pose_counts=dict(counts), focal_px=f, engine=engine, runs=len(parts),
                  distance_range_m=[u_min, u_max], register_every=every,
                  methods=dict(Counter(o["method"] for o in obs)),
                  timings={k: round(v, 3) for k, v in timings.items()})
    if truth is not None:
        report["truth"] = evaluate(store, frame, frames, poses, obs, truth, drive)
    det_rows, obs_rows = [], []
    for o in obs:
        lon_, lat_, h_ = frame.to_wgs84(*o["P"])
        obs_rows.append(dict(geometry=Point(float(lon_), float(lat_), float(h_)), drive=drive, vehicle=vehicle,
                             time=o["time"], sign_class=o["sign_class"], score=o["score"],
                             camera_distance=o["distance"], method=o["method"], n_frames=o["n_frames"],
                             distance_min=u_min, distance_max=u_max, expected_error_m=o["expected_error_m"]))
    model_id = int(store.read("geometric_models")["feature_id"].iloc[-1])
    with store.stage("observe", dict(drive=drive, every=every, u_min=u_min, u_max=u_max, group_radius=group_radius,
                                     min_frames=min_frames, tracking=tracking, model=model_id, engine=engine,
                                     run_frames=run_frames if engine == "dask" else None)) as w:
        w.remove_where("realtime_observations", "drive = ?", (drive,))
        w.remove_where("realtime_detections", "drive = ?", (drive,))
        ids = w.add("realtime_observations", obs_rows)
        obs_id = {}
        for o, fid in zip(obs, ids):
            for d in o["members"]:
                obs_id[id(d)] = fid
        for d in per_frame:
            lon_, lat_, h_ = frame.to_wgs84(*d["P"])
            clon, clat, ch = frame.to_wgs84(*d["C"])
            q = pycolmap.Rotation3d(d["R"]).quat  # x, y, z, w
            det_rows.append(dict(geometry=Point(float(lon_), float(lat_), float(h_)), drive=drive,
                                 frame_index=d["frame_index"], time=d["time"], sign_class=d["sign_class"],
                                 score=d["score"], box_x0=d["box"][0], box_y0=d["box"][1], box_x1=d["box"][2],
                                 box_y1=d["box"][3], camera_distance=d["distance"], cam_lon=float(clon),
                                 cam_lat=float(clat), cam_height=float(ch), qw=float(q[3]), qx=float(q[0]),
                                 qy=float(q[1]), qz=float(q[2]), pose_method=d["pose_method"],
                                 observation_id=obs_id.get(id(d))))
        w.add("realtime_detections", det_rows)
        w.report = report
    return report


def merge(obs, radius):
    """Tracks of one class within ``radius`` of each other are one sign (a track broken by a missed frame)."""
    merged = []
    for o in sorted(obs, key=lambda o: (o["expected_error_m"], -o["n_frames"])):
        # two estimates of one sign agree within their expected errors; two well-placed signs of one type
        # a few metres apart (two crossings, one each side) stay two
        # a track broken in two (a missed frame, a class misread) never overlaps itself in time, while two
        # signs side by side are seen together: pieces that follow each other merge up to half the radius
        frames_o = {d["frame_index"] for d in o["members"]}

        def same(m):
            d = np.linalg.norm(m["P"][:2] - o["P"][:2])
            if d <= min(radius, 2 * np.hypot(m["expected_error_m"], o["expected_error_m"]) + 0.5):
                return True
            return d <= radius / 2 and not frames_o & {x["frame_index"] for x in m["members"]}

        m = next((m for m in merged if m["sign_class"] == o["sign_class"] and same(m)), None)
        if m is None:
            merged.append(dict(o, members=list(o["members"])))
            continue
        w0, w1 = m["n_frames"], o["n_frames"]
        m["P"] = (m["P"] * w0 + o["P"] * w1) / (w0 + w1)
        m["n_frames"] = w0 + w1
        m["members"] += o["members"]
        m["score"] = (m["score"] * w0 + o["score"] * w1) / (w0 + w1)
        m["time"] = min(m["time"], o["time"])
    return merged


def group(per_frame, poses, camera, card, radius, min_frames=5, min_support=0.15):
    """One observation a sign: tracks of detections, averaged within ``radius``, or triangulated."""
    out = []
    for t in track_detections(per_frame, max_gap=4):
        if len(t.items) < min_frames:
            continue
        # as in build-map: the segmenter must agree, in the nearest few frames, that the boxes hold a sign
        if np.mean(sorted(d["support"] for d in t.items)[-3:]) < min_support:
            continue
        inr = [d for d in t.items if d["in_range"]]
        cand = []
        if inr:
            P = np.array([d["P"] for d in inr])
            med = np.median(P, axis=0)
            near = np.linalg.norm(P - med, axis=1) <= radius
            P_loc = P[near].mean(axis=0) if near.any() else med
            dist = float(np.median([d["distance"] for d in inr]))
            # not divided by the number of frames: the network's errors along one track are not independent
            cand.append((loc.expected_error(card, dist), "localizer", P_loc, dist))
        if len(t.items) >= 3:
            pts = [((d["box"][0] + d["box"][2]) / 2, (d["box"][1] + d["box"][3]) / 2) for d in t.items]
            cams = [pycolmap.Rigid3d(pycolmap.Rotation3d(d["R"]), -d["R"] @ d["C"]) for d in t.items]
            tri = triangulate(pts, cams, [camera] * len(pts))
            if tri is not None and tri[1].sum() >= 3:
                xyz, inl = tri
                C = np.array([d["C"] for d in t.items])
                dist = float(np.median(np.linalg.norm(C[inl] - xyz, axis=1)))
                front = all((d["R"] @ xyz + (-d["R"] @ d["C"]))[2] > 0 for d in t.items)
                if front and dist <= 2 * max(d["distance"] for d in t.items):
                    sigma = np.mean([POSE_ANGLE_SIGMA_DEG[d["pose_method"]] for d in t.items])
                    err = triangulation_error(xyz, C, inl, focal=camera.mean_focal_length(), angle_sigma_deg=sigma)
                    cand.append((err, "triangulated", xyz, dist))
        if not cand:
            continue
        err, method, P, dist = min(cand, key=lambda c: c[0])
        out.append(dict(sign_class=t.sign_class, P=P, method=method, expected_error_m=float(err), distance=dist,
                        n_frames=len(t.items), score=float(np.mean([d["score"] for d in t.items])),
                        time=t.items[0]["time"], members=t.items))
    return merge(out, radius)


def evaluate(store, frame, frames, poses, obs, truth, drive):
    """Pose errors per method and signs found / true / false against a synthetic world (evaluation only)."""
    import csv
    from pathlib import Path

    truth = Path(truth)
    pose_file = truth / "truth" / f"poses_{drive}.csv"
    out = {}
    if pose_file.exists():
        with open(pose_file) as f:
            tp = {r["time"]: r for r in csv.DictReader(f)}
        errs = defaultdict(lambda: ([], []))
        for r in frames.itertuples():
            p = poses.get(int(r.frame_index))
            t = tp.get(r.time)
            if p is None or t is None:
                continue
            R, C, method = p
            Ct = np.array(frame.to_local(float(t["lon"]), float(t["lat"]), float(t["height"]))).ravel()
            Rt = pycolmap.Rotation3d(np.array([float(t["qx"]), float(t["qy"]), float(t["qz"]), float(t["qw"])])).matrix().T
            ang = np.degrees(np.arccos(np.clip((np.trace(R @ Rt.T) - 1) / 2, -1, 1)))
            errs[method][0].append(float(np.linalg.norm(C - Ct)))
            errs[method][1].append(float(ang))
        out["pose"] = {m: dict(frames=len(e[0]), position_error_median_m=float(np.median(e[0])),
                               orientation_error_median_deg=float(np.median(e[1])))
                       for m, e in errs.items() if e[0]}
    found = []
    for o in obs:
        lon_, lat_, h_ = frame.to_wgs84(*o["P"])
        found.append(dict(geometry=Point(float(lon_), float(lat_), float(h_)), sign_class=o["sign_class"]))
    signs = evaluate_observations(found, truth, drive)
    if signs is not None:
        out["signs"] = signs
    return out


def signs_in_view(truth, drive, max_distance=40.0, min_px=10, min_frames=3):
    """A synthetic world's true signs that the drive's camera saw (evaluation only).

    In view: at least ``min_frames`` frames with a box of ``min_px`` or more, within ``max_distance``.
    """
    from pathlib import Path

    truth = Path(truth)
    signs_file = truth / "truth" / f"signs_{drive}.geojson"
    boxes_file = truth / "truth" / f"boxes_{drive}.json"
    if not signs_file.exists():
        return None
    signs = read_signs(signs_file)
    in_view = None
    if boxes_file.exists():
        seen = defaultdict(int)
        for b in json.loads(boxes_file.read_text()):
            if b["box"][2] - b["box"][0] >= min_px and b["distance_m"] <= max_distance:
                seen[b["sign_id"]] += 1
        in_view = {i for i, c in seen.items() if c >= min_frames}
    return [t for t in signs if in_view is None or t["id"] in in_view]


def evaluate_observations(found, truth, drive):
    """Signs found / in view, false observations and localization error; ``found``: dicts with geometry, sign_class."""
    from .semantic import evaluate_signs

    tr = signs_in_view(truth, drive)
    if tr is None:
        return None
    out = evaluate_signs(found, tr)
    out["in_view"] = len(tr)
    return out
