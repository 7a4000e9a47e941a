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

import time
from collections import Counter, defaultdict
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pycolmap
from shapely.geometry import Point

from mapstore.cluster import dask_client
from mapstore.errors import BadInput
from mapstore.geo import lon_lat_h
from mapstore.geometry.registration import POSE_ANGLE_SIGMA_DEG, PoseEstimator, Reference, quiet_colmap
from mapstore.geometry.triangulation import triangulate, triangulation_error
from mapstore.io import frames as frames_mod
from mapstore.perception import localizer as loc
from mapstore.perception.localizer import box_offset
from mapstore.perception.nets import for_inference
from mapstore.perception.segmenter import box_support
from mapstore.perception.tracking import MIN_BOX_SUPPORT, TRACK_MAX_GAP, shape_fits, track_detections
from mapstore.store.blobs import unpack_probs
from mapstore.store.store import Store
from mapstore.taxonomy import OTHER_SIGN, SEG_SIGN


@dataclass(frozen=True)
class ObserveOptions:
    """How ``observe`` runs (``mapstore observe``'s options).

    ``every``: register every N-th frame (KLT tracking or the paper's method 2 between, ``tracking``);
    ``u_min``, ``u_max``: the distances (m) at which the localizer's positions are used (None: the far end
    of its error table); ``group_radius``: metres within which a class's tracks are one sign; ``focal_px``:
    the later drive's focal (None: found by the first registrations); ``min_frames``: frames a sign needs
    (an other-sign twice as many, :func:`frames_needed`);
    ``engine`` "dask": runs of ``run_frames`` frames as Dask tasks (a local cluster, or ``scheduler``)."""

    every: int = 10
    u_min: float = 2.0
    u_max: float | None = None
    group_radius: float = 10.0
    focal_px: float | None = None
    tracking: bool = True
    min_frames: int = 5
    engine: str = "local"
    scheduler: str | None = None
    run_frames: int = 100


_DET_COLUMNS = ["frame_index", "sign_class", "score", "box_x0", "box_y0", "box_x1", "box_y1", "sign_support"]


class StoredPerception:
    """A drive's detections, segmentations and images as the store holds them (``observe`` after ``detect``)."""

    def __init__(self, store, drive):
        self.store, self.drive = store, drive

    def _span(self, layer, columns, f0, f1):
        return self.store.stream(layer, columns, where="drive = ? AND frame_index >= ? AND frame_index <= ?",
                                 args=(self.drive, f0, f1))

    def detections(self, f0, f1):
        return self._span("frame_detections", _DET_COLUMNS, f0, f1)

    def segmentations(self, f0, f1):
        return self._span("frame_segmentations", ["frame_index", "probs"], f0, f1)

    def image(self, rel):
        return self.store.root / rel


class HeldPerception:
    """The same, of a drive not written yet: ``detect``'s rows in memory and its images where ``image`` says
    (a Dask worker observing the drive it has just perceived)."""

    def __init__(self, det_rows, seg_rows, image):
        self.det_rows, self.seg_rows, self.image = det_rows, seg_rows, image

    def detections(self, f0, f1):
        return [tuple(d[c] for c in _DET_COLUMNS) for d in self.det_rows if f0 <= d["frame_index"] <= f1]

    def segmentations(self, f0, f1):
        return [(d["frame_index"], d["probs"]) for d in self.seg_rows if f0 <= d["frame_index"] <= f1]


def _observe_frames(store, drive, lo, hi, opts, ctx=None, progress=None, source=None):
    """Poses and 3D sign detections of the drive's frames ``lo``..``hi - 1`` (positions in time order).

    A run of frames has its own pose estimator, which starts by registering, so runs are independent:
    ``observe --engine dask`` hands them to Dask workers. ``ctx``: (frames, reference, localizer) when the
    caller has them loaded already; ``source``: where the detections and images are (StoredPerception of
    ``store`` by default)."""
    frames, ref, net = ctx or (frames_mod.read(store, drive), Reference(store), for_inference(loc.load(store)[0]))
    source = source or StoredPerception(store, drive)
    gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
    f0, f1 = int(frames["frame_index"].iloc[lo]), int(frames["frame_index"].iloc[hi - 1])
    dets = defaultdict(list)
    for row in source.detections(f0, f1):
        dets[row[0]].append(row)
    segs = {}   # compressed sign maps, a few tens of kB a frame
    for fi, blob in source.segmentations(f0, f1):
        segs[fi] = blob
    first = cv2.imread(str(source.image(frames["image"].iloc[lo])))
    if first is None:
        raise BadInput(f"cannot read {frames['image'].iloc[lo]}; ingest the drive again with --replace")
    height, width = first.shape[:2]
    poser = PoseEstimator(ref, width, height, every=opts.every, focal_px=opts.focal_px, tracking=opts.tracking)
    timings = defaultdict(float)
    per_frame, poses = [], {}
    n = len(frames)
    for k in range(lo, hi):
        r = frames.iloc[k]
        t0 = time.perf_counter()
        img = cv2.imread(str(source.image(r["image"])))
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
        sp = unpack_probs(segs[fi])[SEG_SIGN] if fi in segs else None
        timings["localize_s"] += time.perf_counter() - t3
        for _, cls, score, x0, y0, x1, y1, stored in fd:
            b = box_offset(B, (x0, y0, x1, y1), width, height, sp)
            if stored is not None:   # detect's windowed gate
                support = stored
            else:
                support = box_support(sp > 0.5, (x0, y0, x1, y1), width, height) if sp is not None else 1.0
            dist = float(np.linalg.norm(b))
            P = R.T @ b + C       # P = R^T B + C
            per_frame.append(dict(frame_index=fi, time=r["time"], sign_class=cls, score=float(score),
                                  box=(x0, y0, x1, y1), B=b, P=P, distance=dist, R=R, C=C, pose_method=method,
                                  in_range=opts.u_min <= dist <= opts.u_max, support=support))
        if progress and (k - lo) % 10 == 0:
            progress("observe", k - lo + 1, n)
    return dict(per_frame=per_frame, poses=poses, counts=dict(poser.counts), timings=dict(timings),
                focal=float(poser.camera.mean_focal_length()), width=width, height=height)


def _observe_run(path, drive, lo, hi, opts):
    """One Dask task: a run of frames, read from the store at ``path`` (on a disk the workers share)."""

    quiet_colmap()
    with Store.open(path) as s:
        return _observe_frames(s, drive, lo, hi, opts)


def _observe_on_dask(store, drive, n, opts, progress):
    from distributed import as_completed


    run_frames = opts.run_frames
    with dask_client(opts.scheduler) as client:
        futures = [client.submit(_observe_run, str(store.path), drive, lo, min(lo + run_frames, n), opts, pure=False)
                   for lo in range(0, n, run_frames)]
        for done, _ in enumerate(as_completed(futures), 1):
            if progress:
                progress("observe", min(done * run_frames, n), n)
        return client.gather(futures)   # in frame order


def run(store, drive, options=ObserveOptions(), progress=None, products=None):
    """Observe ``drive``: poses, detections, 3D positions, tracked signs; one new version. Returns the report.

    With ``options.engine`` "dask" the drive's runs of frames are observed as Dask tasks; grouping and the
    write stay here, in one version (:class:`ObserveOptions`). ``products``, a dict,
    receives the per-frame poses and the signs (``frame``, ``frames``, ``poses``, ``obs``) that the store
    keeps only in part: :func:`mapstore.evaluation.signs.observed` measures them against a world's truth."""
    found = compute(store, drive, options, progress=progress, products=products)
    commit(store, found)
    return found.report


@dataclass
class Observed:
    """A drive's observations, computed and not yet written: the version's ``params`` and ``report``, the
    rows of ``realtime_observations`` and ``realtime_detections`` (each detection's ``observation`` the
    position of its sign in ``obs_rows``, or None)."""

    params: dict
    obs_rows: list
    det_rows: list
    report: dict


def compute(store, drive, options=ObserveOptions(), progress=None, products=None, frames=None, source=None,
            vehicle=None):
    """Everything of :func:`run` but the write, reading the store only. ``frames``, ``source`` and ``vehicle``:
    a drive not written yet (its rows of the frames layer, a :class:`HeldPerception`, its vehicle); by default
    the store's. Returns :class:`Observed`."""
    o = options
    every, u_min, u_max, group_radius, min_frames = o.every, o.u_min, o.u_max, o.group_radius, o.min_frames
    engine, run_frames = o.engine, o.run_frames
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
    if engine == "dask" and source is not None:
        raise BadInput("observe --engine dask reads the drive's detections from the store; detect it first")
    quiet_colmap()
    frames = frames_mod.read(store, drive) if frames is None else frames
    ref = Reference(store)
    net, card = loc.load(store)
    if u_max is None:
        u_max = loc.distance_limit(card)
        o = replace(o, u_max=u_max)
    frame = ref.frame
    if source is None and not store.count("frame_segmentations", where="drive = ?", args=(drive,)):
        raise BadInput(f"drive {drive!r} has no detections yet; run mapstore detect {store.path.name} --drive {drive}")
    if vehicle is None:
        vehicle = next((r["vehicle"] for r in store.rows("drives") if r["drive"] == drive), None)
    n = len(frames)
    if engine == "dask":
        parts = _observe_on_dask(store, drive, n, o, progress)
    else:
        parts = [_observe_frames(store, drive, 0, n, o, ctx=(frames, ref, for_inference(net)), progress=progress,
                                 source=source)]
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
    if products is not None:   # what the stage computed beyond the store, for evaluation after it
        products.update(frame=frame, frames=frames, poses=poses, obs=obs)
    model_id = int(store.read("geometric_models")["feature_id"].iloc[-1])
    params = dict(drive=drive, every=every, u_min=u_min, u_max=u_max, group_radius=group_radius,
                  min_frames=min_frames, tracking=o.tracking, model=model_id, engine=engine,
                  run_frames=run_frames if engine == "dask" else None)
    obs_rows, det_rows = _rows(params, vehicle, frame, obs, per_frame)
    return Observed(params, obs_rows, det_rows, report)


def _rows(params, vehicle, frame, obs, per_frame):
    """The drive's observations and detections (with their poses), in WGS84, as rows of the two layers."""
    drive, (u_min, u_max) = params["drive"], (params["u_min"], params["u_max"])
    det_rows, obs_rows = [], []
    for o in obs:
        lon_, lat_, h_ = frame.to_wgs84(*o["P"])
        obs_rows.append(dict(geometry=Point(float(lon_), float(lat_), float(h_)), drive=drive, vehicle=vehicle,
                             time=o["time"], sign_class=o["sign_class"], score=o["score"],
                             camera_distance=o["distance"], method=o["method"], n_frames=o["n_frames"],
                             distance_min=u_min, distance_max=u_max, expected_error_m=o["expected_error_m"]))
    member_of = {id(d): k for k, o in enumerate(obs) for d in o["members"]}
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
                             observation=member_of.get(id(d))))
    return obs_rows, det_rows


def commit(store, found):
    """The :class:`Observed` drive as one version, replacing the drive's earlier observations."""
    drive = found.params["drive"]
    with store.stage("observe", found.params) as w:
        w.remove_where("realtime_observations", "drive = ?", (drive,))
        w.remove_where("realtime_detections", "drive = ?", (drive,))
        ids = w.add("realtime_observations", found.obs_rows)
        rows = []
        for d in found.det_rows:
            k = d["observation"]
            rows.append({**{c: v for c, v in d.items() if c != "observation"},
                         "observation_id": None if k is None else ids[k]})
        w.add("realtime_detections", rows)
        w.report = found.report


def _touch(a, b):
    """Whether boxes ``a`` and ``b`` (x0, y0, x1, y1) overlap or touch."""
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def merge(obs, radius):
    """Tracks of one class within ``radius`` of each other are one sign (a track broken by a missed frame)."""
    merged = []
    for o in sorted(obs, key=lambda o: (o["expected_error_m"], -o["n_frames"])):
        # two estimates of one sign agree within their expected errors; two well-placed signs of one type
        # a few metres apart (two crossings, one each side) stay two
        # a track broken in two (a missed frame, a class misread) never overlaps itself in time, while two
        # signs side by side are seen together: pieces that follow each other merge up to half the radius
        boxes_o = defaultdict(list)    # frame -> boxes
        for d in o["members"]:
            boxes_o[d["frame_index"]].append(d["box"])

        def side_by_side(m):
            # one image that shows both as boxes that do not touch: two signs, however near their estimates.
            # One image is enough (one sign makes one box an image); in the others the two may line up, their
            # boxes overlapping, as they pass out of view
            boxes_m = defaultdict(list)
            for d in m["members"]:
                if d["frame_index"] in boxes_o:
                    boxes_m[d["frame_index"]].append(d["box"])
            return any(not any(_touch(a, b) for a in boxes for b in boxes_o[f]) for f, boxes in boxes_m.items())

        def same(m):
            if side_by_side(m):
                return False
            d = np.linalg.norm(m["P"][:2] - o["P"][:2])
            if d <= min(radius, 2 * np.hypot(m["expected_error_m"], o["expected_error_m"]) + 0.5):
                return True
            return d <= radius / 2 and not any(x["frame_index"] in boxes_o for x in m["members"])

        m = next((m for m in merged if m["sign_class"] == o["sign_class"] and same(m)), None)
        if m is None:
            merged.append(dict(o, members=list(o["members"])))
            continue
        w0, w1 = m["n_frames"], o["n_frames"]
        m["P"] = (m["P"] * w0 + o["P"] * w1) / (w0 + w1)
        m["n_frames"] = w0 + w1
        m["members"] += o["members"]
        m["score"] = (m["score"] * w0 + o["score"] * w1) / (w0 + w1)
        m["time"] = min((t for t in (m["time"], o["time"]) if t is not None), default=None)   # photos may have none
    return merged


# The localizer card's error table is measured on the map drive's own held-out frames, at all of their SfM
# points; a later drive's sign is a few pixels of another drive, seen from a pose of its own, and errs about
# twice that (chosen on dev worlds 502-516; `mapstore evaluate` prints the ratio for a world). The expected
# error weighs an observation against the other candidate, in the merge and in the fleet's mean.
LOCALIZER_DRIVE_FACTOR = 1.9


# An other-sign track has no class the classifier could name in any of its frames: only the look of a sign,
# which a letter of a shop sign or a poster can have for a few frames. It needs more frames than a named sign
# (issue 48: an unknown class enters with the evidence a known one needs, or more).
OTHER_SIGN_FRAMES_FACTOR = 2


def frames_needed(sign_class, min_frames):
    """The frames a track of ``sign_class`` needs to become an observation."""
    return min_frames * OTHER_SIGN_FRAMES_FACTOR if sign_class == OTHER_SIGN else min_frames


def group(per_frame, poses, camera, card, radius, min_frames=5, min_support=MIN_BOX_SUPPORT):
    """One observation a sign: tracks of detections, averaged within ``radius``, or triangulated."""
    out = []
    for t in track_detections(per_frame, max_gap=TRACK_MAX_GAP):
        if len(t.items) < frames_needed(t.sign_class, min_frames):
            continue
        # as in build-map: the segmenter must agree, in the nearest few frames, that the boxes hold a sign
        if np.mean(sorted(d["support"] for d in t.items)[-3:]) < min_support:
            continue
        if not shape_fits(t, camera.width, camera.height):   # boxes wider than the class's face: not that sign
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
            cand.append((LOCALIZER_DRIVE_FACTOR * loc.expected_error(card, dist), "localizer", P_loc, dist))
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
