"""Structure from motion with pycolmap: reference frames, features, matching, focal search, mapping,
the gravity-constrained geo-registration, and the COLMAP model kept in the store.
"""

import json
import logging
import math
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from shapely.geometry import Point

from mapstore.errors import BadInput, GpsMisfit, StageFailed
from mapstore.geo import LocalFrame, lon_lat_h
from mapstore.store.blobs import npy_bytes

log = logging.getLogger(__name__)


MATCHING = ("sequential", "spatial", "custom", "exhaustive", "vocabtree", "auto")
# auto: a photo folder (images, not a video) of at most this many frames is matched exhaustively
EXHAUSTIVE_PHOTOS = 300


CANDIDATE_FOV_DEG = (50, 62, 75, 90, 105)


# COLMAP's camera models a user may ask for; ``auto`` is SIMPLE_RADIAL with its term held at zero, or
# RADIAL with both terms refined once the estimated field of view is wider than WIDE_FOV_DEG (a dashcam's
# barrel lens). The models with distortion terms, asked for by name, have them refined.
CAMERA_MODELS = ("auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE")
DISTORTED_MODELS = ("RADIAL", "OPENCV", "OPENCV_FISHEYE")
WIDE_FOV_DEG = 85.0


def fov_deg(width, focal):
    return math.degrees(2 * math.atan(width / 2 / focal))


def widen_cameras(db, how):
    """Make the cameras of the drives whose field of view is wide (``how``: estimate_focals' answer)
    RADIAL, distortion zero to start; returns those drives."""
    wide = [d for d, h in how.items() if fov_deg(h["width"], h["focal_px"]) > WIDE_FOV_DEG]
    if not wide:
        return wide
    d = pycolmap.Database.open(str(db))
    try:
        for drive in wide:
            cam = d.read_camera(how[drive]["camera_id"])
            cam.model = "RADIAL"
            cam.params = [how[drive]["focal_px"], cam.width / 2, cam.height / 2, 0.0, 0.0]
            # an estimated focal is to be estimated again with the distortion: not a prior (an EXIF one is)
            cam.has_prior_focal_length = bool(how[drive].get("given"))
            d.update_camera(cam)
    finally:
        d.close()
    return wide


SWEEP_FRAMES = 40


MIN_FRAMES = 8


def keyframes(frames, min_baseline_m, turn_deg_per_m=1.5):
    """Reference frames: at least ``min_baseline_m`` apart on straights, every frame in turns.

    Consecutive 10 fps frames of a slow car are 0.5-1 m apart: one a metre
    halves matching and bundle adjustment on straights and loses nothing
    (sample world: 219 of 469 frames, all registered, 0.45 px). In turns
    forward views share little, so every frame is kept there; turns are found
    from the GPS track smoothed over +-2 s, which its noise cannot fake.
    """
    if not min_baseline_m:
        return frames

    keep = []
    for _, g in frames.groupby("drive", sort=False):
        lon, lat = g.geometry.x.to_numpy(), g.geometry.y.to_numpy()
        e, n, _ = LocalFrame(float(lon[0]), float(lat[0])).to_local(lon, lat, 0.0)
        if g["time"].notna().all():
            t = np.array([np.datetime64(x.rstrip("Z")) for x in g["time"]]).astype("datetime64[ms]")
            t = t.astype(float) / 1000
            dt_med = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
            w = max(1, int(round(2.0 / max(dt_med, 1e-3))))
        else:   # images without times (placed by their own GPS): their neighbours in file order
            w = 1
        idx = np.arange(len(g))
        a, b = np.clip(idx - w, 0, len(g) - 1), np.clip(idx + w, 0, len(g) - 1)
        heading = np.unwrap(np.arctan2(n[b] - n[a], e[b] - e[a]))
        step = np.r_[0.0, np.hypot(np.diff(e), np.diff(n))]
        path = np.cumsum(step)
        lo, hi = np.clip(idx - w, 0, len(g) - 1), np.clip(idx + w, 0, len(g) - 1)
        turn = np.degrees(np.abs(heading[hi] - heading[lo])) / np.maximum(path[hi] - path[lo], 1e-3)
        travelled = 0.0
        for k, row in enumerate(g.index):
            travelled += step[k]
            if k == 0 or k == len(g) - 1 or travelled >= min_baseline_m or turn[k] > turn_deg_per_m:
                keep.append(row)
                travelled = 0.0
    return frames.loc[keep].reset_index(drop=True)


# Frames whose long side is under this many pixels get SIFT's finer first octave (see sift_settings)
SMALL_FRAME_PX = 960
DEFAULT_FEATURES = 4096
SMALL_FRAME_FEATURES = 1200


def sift_settings(photos, sizes, max_features=None, first_octave=None, max_image_size=None):
    """SIFT's first octave and feature budget for a model of frames of ``sizes`` ((width, height) per drive):
    octave 0 (the frame as it is) for video frames, -1 (the frame upsampled, COLMAP's default) for photos and
    small video frames (long side under SMALL_FRAME_PX); ``max_features`` unless None, else DEFAULT_FEATURES,
    SMALL_FRAME_FEATURES on small video frames; ``first_octave`` unless None. A frame is small as SIFT sees
    it: scaled down to ``max_image_size`` on its long side where that is given.

    Why: real photographs a few metres apart need the finer scale, and so do small frames, whose focal
    comes out biased low at octave 0 on a wide lens. 1200 features keep small frames' mapping quick; the
    calibration battery (``bench/calibration.py``) measures what that costs.
    """
    small = not photos and any(w and h and _seen_long_side(w, h, max_image_size) < SMALL_FRAME_PX
                               for w, h in sizes)
    if max_features is None:
        max_features = SMALL_FRAME_FEATURES if small else DEFAULT_FEATURES
    if first_octave is None:
        first_octave = -1 if photos or small else 0
    return int(first_octave), int(max_features)


def _seen_long_side(width, height, max_image_size=None):
    """A frame's long side in pixels as SIFT sees it: COLMAP scales a frame down (never up) to
    ``max_image_size`` on its long side."""
    long_side = max(width, height)
    return min(long_side, max_image_size) if max_image_size else long_side


def extract(db, root, names, camera_model, max_features, max_image_size, first_octave=0):
    """SIFT features of the frames into the database, one camera per drive folder, from ``first_octave``
    (:func:`sift_settings`)."""
    eo = pycolmap.FeatureExtractionOptions()
    eo.sift.max_num_features = max_features
    eo.sift.first_octave = first_octave
    eo.num_threads = -1
    if max_image_size:
        eo.max_image_size = max_image_size
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = camera_model
    pycolmap.extract_features(db, root, image_names=list(names), camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              reader_options=ro, extraction_options=eo, device=pycolmap.Device.cpu)


def _gps_pairs(frames, enu, max_dist=30.0, k=12):
    """Pairs of frames near each other by GPS (the paper's custom matching), as name pairs."""
    from scipy.spatial import cKDTree

    tree = cKDTree(enu[:, :2])
    pairs = set()
    names = frames["image"].tolist()
    for i, nb in enumerate(tree.query(enu[:, :2], k=min(k + 1, len(names)), distance_upper_bound=max_dist)[1]):
        for j in np.atleast_1d(nb):
            if j < len(names) and j != i:
                pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def check_matching(matching):
    """BadInput for a --matching that cannot run here, before any work is done."""
    if matching == "vocabtree":
        raise BadInput(
            "--matching vocabtree needs a vocabulary tree, and pycolmap aborts the whole process when it tries to "
            "download one offline; use --matching spatial or custom (GPS-guided), which cover the same need"
        )
    if matching not in MATCHING:
        raise BadInput(f"unknown --matching {matching!r}; use one of: {', '.join(MATCHING)}")


def match_pairs(db, matching, frames, enu, workdir):
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = -1
    if matching == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = 10
        # loop detection would fetch a vocabulary tree and abort the process offline
        po.loop_detection = False
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
    elif matching == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    elif matching == "spatial":
        d = pycolmap.Database.open(str(db))
        try:
            by_name = {im.name: im for im in d.read_all_images()}
            d.clear_pose_priors()   # the reader's EXIF GPS priors (WGS84) give way to the drive's GPS in ENU
            for name, (e, n, u) in zip(frames["image"], enu):
                im = by_name[name]
                prior = pycolmap.PosePrior(position=np.array([e, n, u]),
                                           coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
                prior.corr_data_id = im.data_id
                d.write_pose_prior(prior)
        finally:
            d.close()
        po = pycolmap.SpatialPairingOptions()
        po.max_distance = 30.0
        po.max_num_neighbors = 20
        po.ignore_z = True
        pycolmap.match_spatial(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
    elif matching == "custom":
        pairs = _gps_pairs(frames, enu)
        path = Path(workdir) / "pairs.txt"
        path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(path)
        pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
    else:
        check_matching(matching)


def mapping_options(refine_distortion, names=None, photos=False, seed=0, refine_focal=True):
    """COLMAP's incremental mapping as mapstore runs it; ``photos``: a folder of photos metres apart;
    ``refine_focal``: False holds the focal where it was set (a given or already estimated one)."""
    opts = pycolmap.IncrementalPipelineOptions()
    if photos:
        # photos metres apart along a street: COLMAP's default initial pair is often a degenerate forward
        # step (it allows 0.95), and neighbours share fewer than its 30 inliers
        opts.mapper.init_max_forward_motion = 0.8
        opts.mapper.abs_pose_min_num_inliers = 15
    # distortion refined from an uncalibrated forward-moving camera runs away
    opts.ba_refine_extra_params = refine_distortion
    opts.mapper.abs_pose_refine_extra_params = refine_distortion
    opts.ba_refine_focal_length = refine_focal
    opts.mapper.abs_pose_refine_focal_length = refine_focal
    # global BA when the model grew by half (COLMAP's 10% made long drives take minutes per frame)
    opts.ba_global_frames_ratio = 1.5
    opts.ba_global_points_ratio = 1.5
    opts.num_threads = -1
    opts.random_seed = seed
    if names is not None:
        opts.image_names = list(names)
    return opts


def best_model(recs):
    if not recs:
        return None, []
    ranked = sorted(recs.values(), key=lambda r: r.num_reg_images(), reverse=True)
    return ranked[0], [r.num_reg_images() for r in ranked[1:]]


def sanity_check(rec, cams, min_images=3):
    """A model whose focal ran away (COLMAP can return a junk model beside the good one) is not usable."""
    if rec.num_reg_images() < min_images:
        return False
    for c in rec.cameras.values():
        w = c.width
        if not (0.2 * w < c.mean_focal_length() < 5 * w):
            return False
    return rec.num_reg_images() >= 3


# The heading a window's turn is measured on: the track's direction over this many metres either side
# of a frame. A fix's own course (or the step to the next fix) wanders by tens of degrees with a 3 m GPS
# and made a straight stretch look like the sharpest turn.
HEADING_SPAN_M = 10.0


def track_headings(group):
    """Heading (radians, unwrapped) of each frame of one drive: the direction of its GPS track between
    HEADING_SPAN_M before and after it; None without positions."""
    lon, lat, _ = lon_lat_h(group.geometry)
    if len(lon) < 3 or not np.all(np.isfinite(lon)):
        return None
    frame = LocalFrame(float(np.mean(lon)), float(np.mean(lat)), 0.0)
    e, n, _ = frame.to_local(lon, lat, np.zeros_like(lon))
    # arc length along chords of every m-th frame: frame-to-frame steps of a noisy track sum to far more
    # than the street (each adds its noise)
    m = max(1, len(e) // 20)
    idx = np.unique(np.r_[np.arange(0, len(e), m), len(e) - 1])
    steps = np.hypot(np.diff(e[idx]), np.diff(n[idx]))
    arc = np.interp(np.arange(len(e)), idx, np.concatenate([[0.0], np.cumsum(steps)]))
    if arc[-1] < 2 * HEADING_SPAN_M:
        return None
    ahead = np.clip(arc + HEADING_SPAN_M, 0, arc[-1])
    behind = np.clip(arc - HEADING_SPAN_M, 0, arc[-1])
    de = np.interp(ahead, arc, e) - np.interp(behind, arc, e)
    dn = np.interp(ahead, arc, n) - np.interp(behind, arc, n)
    return np.unwrap(np.arctan2(de, dn))


SWEEP_RETRY_SEED = 100   # the seeds of the second round of the sweep


def _sweep_windows(group, n_windows=3):
    """Windows of SWEEP_FRAMES consecutive frames that turn the most (by the GPS track), sharpest first.

    Pure forward motion along a straight street gives COLMAP no initial pair
    and leaves the focal length weakly determined; a turn fixes both. The
    next windows (not overlapping the first) are tried when a turn is too
    tight to start a model (nearly pure rotation).
    """
    names = group["image"].tolist()
    if len(names) <= SWEEP_FRAMES:
        return [names]
    hd = track_headings(group)
    if hd is None:
        return [names[:SWEEP_FRAMES]]
    # the net turn across each window: a sum of frame-to-frame turns would add up the track's noise
    window = np.abs(hd[SWEEP_FRAMES - 1:] - hd[:len(hd) - SWEEP_FRAMES + 1])
    out, taken = [], np.zeros(len(window), bool)
    for start in np.argsort(-window, kind="stable"):
        if taken[start]:
            continue
        out.append(names[start:start + SWEEP_FRAMES])
        taken[max(0, start - SWEEP_FRAMES + 1):start + SWEEP_FRAMES] = True
        if len(out) == n_windows:
            break
    return out


def set_focal(db, camera_id, focal, params=None, prior=False):
    """Set a camera's focal in the database (or, with ``params``, all its parameters); ``prior``: mark it
    known. COLMAP estimates an unknown focal afresh from its initial image pair whatever the bundle
    adjustment options say (a given 184.8 px came back as 152.9 px): a focal the mapping starts from is a
    prior, a sweep's candidate is not."""
    d = pycolmap.Database.open(str(db))
    try:
        cam = d.read_camera(camera_id)
        p = np.array(cam.params, float)
        for i in cam.focal_length_idxs():
            p[i] = focal
        cam.params = p if params is None else np.array(params, float)
        cam.has_prior_focal_length = prior
        d.update_camera(cam)
    finally:
        d.close()


def _trial(db, root, workdir, tag, cam_id, cam, cams, names, focal, refine_distortion, seed=0):
    """Map ``names`` once from the start focal ``focal`` (refined by COLMAP) with the mapper's ``seed``;
    a trial row."""
    trial_db = Path(workdir) / f"trial_{tag}.db"
    shutil.copy(db, trial_db)
    set_focal(trial_db, cam_id, focal)
    out = Path(workdir) / f"trial_{tag}"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    opts = mapping_options(refine_distortion, names, seed=seed)
    opts.multiple_models = False
    # a window of a straight street: every pair moves forward more than COLMAP's 0.95 and sees its
    # points under less than its 16 degrees; with these the window still starts a model
    opts.mapper.init_max_forward_motion = TRIAL_MAX_FORWARD
    opts.mapper.init_min_tri_angle = TRIAL_MIN_TRI_ANGLE
    # a trial field of view that gives no model is an expected outcome, not an error to print
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 3)
    try:
        recs = pycolmap.incremental_mapping(trial_db, root, out, options=opts)
    finally:
        pycolmap.logging.minloglevel = level
        trial_db.unlink()
    rec, _ = best_model(recs)
    if rec is not None and sanity_check(rec, cams, min_images=len(names) // 2):
        c = rec.cameras[cam_id] if cam_id in rec.cameras else next(iter(rec.cameras.values()))
        return dict(start_px=focal, registered=rec.num_reg_images(),
                    error_px=rec.compute_mean_reprojection_error(), focal_px=c.mean_focal_length(),
                    params=[float(v) for v in c.params])
    return dict(start_px=focal, registered=0, error_px=None, focal_px=None)


def _sweep(db, root, workdir, drive, cam_id, cam, cams, names, refine_distortion, progress, seed0=0):
    """Map ``names`` once for each candidate field of view (seeds from ``seed0``); one trial row each."""
    trials = []
    for k, fov in enumerate(CANDIDATE_FOV_DEG):
        f = (cam.width / 2) / math.tan(math.radians(fov) / 2)
        # each candidate its own seed: COLMAP re-estimates an unknown focal from its initial pair, so the
        # candidates differ less by their start than by the draw of that pair (one 80-degree world gave
        # no model from any candidate on one seed, and one from each on another)
        trials.append(dict(fov_deg=fov, **_trial(db, root, workdir, f"{drive}_{fov}", cam_id, cam, cams, names, f,
                                                  refine_distortion, seed=seed0 + k)))
        if progress:
            progress("focal", k + 1, len(CANDIDATE_FOV_DEG))
    return trials


def _shifted(all_names, names):
    """The window ``names`` shifted a third of its length either way along the drive (the turn seen from
    other frames: most other windows of a short or gentle drive are straight and give no model)."""
    i = all_names.index(names[0])
    step = max(1, len(names) // 3)
    out = []
    for j in (i - step, i + step):
        j = min(max(0, j), len(all_names) - len(names))
        if j != i and all_names[j:j + len(names)] not in out:
            out.append(all_names[j:j + len(names)])
    return out


# Windows the focal is estimated on: the sweep's, the same turn shifted either way, then CHECK_WINDOWS more
# spread along the drive, each mapped once from the sweep's focal. Their spread is the estimate's uncertainty
# (a single window of a gentle bend can be 2 % off, and nothing said so); the final mapping must not move the
# focal further.
CHECK_WINDOWS = 2
TRIAL_MAX_FORWARD = 0.995
TRIAL_MIN_TRI_ANGLE = 6.0
MIN_UNCERTAINTY = 0.02


def estimate_focals(db, root, frames, workdir, focal_px, refine_distortion, progress, drives=None):
    """Initial focal of every camera (of ``drives``, all by default): hint, EXIF, or the best of a
    field-of-view sweep checked on more windows of the drive. Returns {drive: how} (``uncertainty``: a
    share of the focal). With ``refine_distortion`` the windows estimate the distortion too."""
    d = pycolmap.Database.open(str(db))
    try:
        cams = {c.camera_id: c for c in d.read_all_cameras()}
        by_name = {im.name: im.camera_id for im in d.read_all_images()}
    finally:
        d.close()
    how = {}
    for drive, group in frames.groupby("drive", sort=False):
        if drives is not None and drive not in drives:
            continue
        cam_id = by_name[group["image"].iloc[0]]
        cam = cams[cam_id]
        ids = dict(camera_id=int(cam_id), width=int(cam.width))
        if focal_px:
            set_focal(db, cam_id, focal_px, prior=True)
            how[drive] = dict(method="hint (--focal-px)", focal_px=float(focal_px), given=True, **ids)
            continue
        if cam.has_prior_focal_length:
            how[drive] = dict(method="EXIF focal length", focal_px=float(cam.mean_focal_length()), given=True, **ids)
            continue
        windows = _sweep_windows(group, n_windows=3 + CHECK_WINDOWS)
        # the sharpest turn, seen from frames a little before and after, then the next turns
        tries = windows[:1] + _shifted(group["image"].tolist(), windows[0]) + windows[1:3]
        good = []
        # one mapping run is a draw (COLMAP's threads and its initial pair): when no window gives a model,
        # the windows are swept once more with other seeds
        for names, seeds in [(n, 0) for n in tries] + [(n, SWEEP_RETRY_SEED) for n in tries]:
            trials = _sweep(db, root, workdir, drive, cam_id, cam, cams, names, refine_distortion, progress,
                            seed0=seeds)
            good = [t for t in trials if t["registered"]]
            if good:
                break
        if not good:
            raise StageFailed(
                f"drive {drive}: no field of view from {CANDIDATE_FOV_DEG[0]} to {CANDIDATE_FOV_DEG[-1]} degrees gave "
                f"a model of the frames around its {min(len(windows), 3)} sharpest turns (too little texture or "
                f"overlap); pass --focal-px if known"
            )
        best = max(good, key=lambda t: (t["registered"], -t["error_px"]))
        others = _shifted(group["image"].tolist(), names) + [w for w in windows[1:] if w != names][:CHECK_WINDOWS]
        checks = [_trial(db, root, workdir, f"{drive}_check{k}", cam_id, cam, cams, w, best["focal_px"],
                         refine_distortion) for k, w in enumerate(others)]
        found = [best] + [c for c in checks if c["registered"]]
        focals = [t["focal_px"] for t in found]
        # the window whose focal is nearest all the others (the median's element; between two, the sweep's
        # own): one window gone wrong pulls a mean far off, never the median's element
        middle = min(enumerate(found), key=lambda kt: (sum(abs(kt[1]["focal_px"] - f) for f in focals), kt[0]))[1]
        focal = float(middle["focal_px"])
        spread = float(max(abs(f - focal) for f in focals) / focal)
        # it gives the distortion terms too, estimated with its focal
        set_focal(db, cam_id, focal, middle["params"] if refine_distortion else None, prior=True)
        which = "sharpest turn" if names not in windows[1:3] else \
            f"turn number {windows.index(names) + 1} by sharpness (sharper ones gave no model)"
        how[drive] = dict(method=f"field-of-view sweep on {len(names)} frames around the drive's {which}, "
                                 f"the middle of {len(focals)} windows",
                          focal_px=focal, window_focals_px=focals, uncertainty=max(spread, MIN_UNCERTAINTY),
                          trials=trials, checks=checks, given=False, params=middle["params"], **ids)
    return how


def _rot_between(a, b):
    """The rotation taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1 / (1 + c))


# The tilt a chunk's GPS heights may correct (``gravity_aligned_sim3(tilt=True)``): a prior of 0 degrees
# with this spread, against the heights' own noise. Along a 200 m chunk the heights decide the slope;
# across the road (a few metres of track) the prior does.
TILT_PRIOR_DEG = 3.0
HEIGHT_NOISE_M = 2.0


def _tilt(points, heights, prior_deg=TILT_PRIOR_DEG, noise_m=HEIGHT_NOISE_M):
    """The slope (east, north) of height residuals ``heights`` over east/north ``points``: least squares
    with an intercept and a zero-mean prior on the slope (a ridge, closed form: two parameters)."""
    X = np.column_stack([points - points.mean(axis=0), np.ones(len(points))])
    P = np.diag([1 / math.tan(math.radians(prior_deg)) ** 2] * 2 + [0.0])
    g = np.linalg.solve(X.T @ X / noise_m ** 2 + P, X.T @ heights / noise_m ** 2)
    return g[:2]


# Cameras whose step to their neighbours is within these shares of the median step, and whose optical axis
# is within TRAVEL_MAX_DEG of the way they move, measure their mount's pitch; a stop, a gap in the
# registered frames or a head turned aside does not.
TRAVEL_STEP_SHARES = (0.3, 3.0)
TRAVEL_MAX_DEG = 30.0
TRAVEL_MIN_CAMERAS = 5


def travel_downs(names, rotations, centres):
    """The vehicle's down axis at each camera (model frame): the camera's down axis turned about its right
    axis by its drive's mount pitch, the median angle between its optical axis and the direction of travel.

    A dashcam is pitched on its mount (0-3 degrees down is common) and the mean of the cameras' own down
    axes then levels the model with that pitch: along a drive in one direction it is a slope, 3 degrees
    of it 7 m of height over 140 m (a 120-degree battery world: its cameras 2.07 m off, the heights
    ramping -3.2 to +3.6 m; levelled by the travel, 1.12 m). A car moves along its road, so the
    direction of travel is square to the vehicle's down. Drives are the images' folders; a drive with too
    few cameras that move looking the way they go keeps its cameras' downs.
    ``rotations``: cam_from_world 3x3 matrices. Returns (downs, {drive folder: mount pitch, degrees up})."""
    rotations, centres = np.asarray(rotations, float), np.asarray(centres, float)
    downs = rotations[:, 1, :].copy()
    pitches = {}
    groups = {}
    for k, n in enumerate(names):
        groups.setdefault(str(Path(n).parent), []).append(k)
    for folder, ks in groups.items():
        ks = sorted(ks, key=lambda k: names[k])
        if len(ks) < TRAVEL_MIN_CAMERAS:
            continue
        c = centres[ks]
        f = np.gradient(c, axis=0)
        step = np.linalg.norm(f, axis=1)
        x, y, z = (rotations[ks, i, :] for i in range(3))
        with np.errstate(invalid="ignore", divide="ignore"):
            fu = f / step[:, None]
            lo, hi = (share * np.median(step) for share in TRAVEL_STEP_SHARES)
            ok = (step >= lo) & (step <= hi) & (np.einsum("ij,ij->i", fu, z) >= math.cos(math.radians(TRAVEL_MAX_DEG)))
        # a drive whose cameras mostly do not look the way they move (photos, a side camera) has no mount pitch
        if ok.sum() < max(TRAVEL_MIN_CAMERAS, len(ks) / 2):
            continue
        # the travel in the camera's up-forward plane, and the vehicle's down square to it
        fp = fu[ok] - np.einsum("ij,ij->i", fu[ok], x[ok])[:, None] * x[ok]
        v = np.cross(fp, x[ok])
        v /= np.linalg.norm(v, axis=1)[:, None]
        theta = float(np.median(np.arctan2(np.einsum("ij,ij->i", np.cross(y[ok], v), x[ok]),
                                           np.einsum("ij,ij->i", y[ok], v))))
        # the down axis turned about the right axis by theta (Rodrigues; x is square to y, x cross y is z)
        downs[ks] = y * math.cos(theta) + z * math.sin(theta)
        pitches[folder] = -math.degrees(theta)
    return downs, pitches


def gravity_aligned_sim3(centres, downs, enu, threshold_m=6.0, tilt=False):
    """A similarity (3x4 matrix, model to local ENU) from model camera centres to their GPS positions.

    ``downs`` are the cameras' down axes in the model frame; the model is
    levelled so their mean points down, then a RANSAC 2D similarity in
    east/north (OpenCV) and a median height offset finish the fit. With ``tilt`` the GPS heights also
    tilt the levelled model (:func:`_tilt`): a camera pitched on its mount is not level, and a model of a
    drive in one direction (a chunk of a long one) keeps that pitch as a slope, 2.3 degrees of it 8 m of
    height over 200 m; a drive that turns back on itself averages it out.
    Returns (matrix, inlier mask).
    """
    L = _rot_between(np.mean(downs, axis=0), np.array([0.0, 0.0, -1.0]))
    p = centres @ L.T
    M, inl = cv2.estimateAffinePartial2D(p[:, :2].astype(np.float64), enu[:, :2].astype(np.float64),
                                         method=cv2.RANSAC, ransacReprojThreshold=threshold_m, maxIters=5000,
                                         confidence=0.999, refineIters=50)
    if M is None:
        raise GpsMisfit("the GPS is too noisy to align the model (no consistent similarity found)")
    inl = inl.ravel().astype(bool)
    s = math.hypot(M[0, 0], M[1, 0])
    R2 = M[:, :2] / s
    R3 = np.eye(3)
    R3[:2, :2] = R2
    A = s * R3 @ L
    t = np.array([M[0, 2], M[1, 2], 0.0])
    if tilt and inl.sum() >= 3:
        q = centres @ A.T + t
        g = _tilt(q[inl, :2], enu[inl, 2] - q[inl, 2])
        # the rotation taking the level normal to the slope's, about the model's centre (a small angle)
        Rt = _rot_between(np.array([0.0, 0.0, 1.0]), np.array([-g[0], -g[1], 1.0]))
        c = q[inl].mean(axis=0)
        A, t = Rt @ A, Rt @ (t - c) + c
    q = centres @ A.T + t
    t[2] += np.median(enu[inl, 2] - q[inl, 2])
    return np.column_stack([A, t]), inl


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
