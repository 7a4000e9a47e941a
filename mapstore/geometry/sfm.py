"""Structure from motion with pycolmap: reference frames, features, matching, focal search, mapping,
the gravity-constrained geo-registration, and the COLMAP model kept in the store.
"""

import logging
import math
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from mapstore.errors import BadInput, GpsMisfit, StageFailed
from mapstore.geo import LocalFrame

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


# A key frame at least every this many degrees the drive turns (its GPS heading, smoothed over +-2 s)
KEY_TURN_DEG = 4.0
# Small frames keep every frame of a turn: a turn is one where the heading changes this fast
TURN_DEG_PER_M = 1.5


def keyframes(frames, min_baseline_m, max_turn_deg=KEY_TURN_DEG, every_turn_frame=False):
    """Reference frames: the next one when the car has gone ``min_baseline_m`` or turned ``max_turn_deg``;
    with ``every_turn_frame``, every frame within 2 s of a turn instead of the turn's few degrees.

    Consecutive 10 fps frames of a slow car are 0.5-1 m apart: one a metre
    halves matching and bundle adjustment on straights and loses nothing
    (sample world: 219 of 469 frames, all registered, 0.45 px). In turns
    forward views share less, so key frames are as close as the heading asks:
    a few degrees apart, which a neighbour SEQUENTIAL_OVERLAP key frames on
    still mostly overlaps: a drive with corners maps from fewer key frames, its
    cameras as close to the truth (bench/drive.py). Small frames (under
    SMALL_FRAME_PX as SIFT sees them, SMALL_FRAME_FEATURES each) give too few
    points from so few: their models register a later drive's frames less
    surely, so they keep every frame of a turn. The heading is the GPS
    track's over +-2 s, which its noise cannot fake.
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
        heading = np.degrees(np.unwrap(np.arctan2(n[b] - n[a], e[b] - e[a])))
        step = np.r_[0.0, np.hypot(np.diff(e), np.diff(n))]
        path = np.cumsum(step)
        turning = np.abs(heading[b] - heading[a]) / np.maximum(path[b] - path[a], 1e-3) > TURN_DEG_PER_M
        travelled, last = 0.0, heading[0]
        for k, row in enumerate(g.index):
            travelled += step[k]
            turned = turning[k] if every_turn_frame else abs(heading[k] - last) >= max_turn_deg
            if k == 0 or k == len(g) - 1 or travelled >= min_baseline_m or turned:
                keep.append(row)
                travelled, last = 0.0, heading[k]
    return frames.loc[keep].reset_index(drop=True)


# Frames whose long side is under this many pixels get SIFT's finer first octave (see sift_settings)
SMALL_FRAME_PX = 960
DEFAULT_FEATURES = 4096
SMALL_FRAME_FEATURES = 1200


def small_frames(photos, sizes, max_image_size=None):
    """Whether video frames of ``sizes`` ((width, height) per drive) are small: a long side under
    SMALL_FRAME_PX as SIFT sees them (scaled down to ``max_image_size`` where that is given)."""
    return not photos and any(w and h and _seen_long_side(w, h, max_image_size) < SMALL_FRAME_PX for w, h in sizes)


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
    small = small_frames(photos, sizes, max_image_size)
    if max_features is None:
        max_features = SMALL_FRAME_FEATURES if small else DEFAULT_FEATURES
    if first_octave is None:
        first_octave = -1 if photos or small else 0
    return int(first_octave), int(max_features)


# The long side video frames larger than this are scaled down to for SIFT: from 960x540 a 1280x720 frame gives
# a model nearly as good (the calibration batteries stay within their aims), with 0.6x the features to match
# and map; photos keep their size
VIDEO_SIFT_PX = SMALL_FRAME_PX


def sift_image_size(photos, max_image_size=None):
    """The long side (pixels) COLMAP scales a frame down to before SIFT: ``max_image_size`` when given, else
    VIDEO_SIFT_PX for video frames, None (their own size) for photos."""
    if max_image_size:
        return int(max_image_size)
    return None if photos else VIDEO_SIFT_PX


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


def copy_database(db, dst):
    """A copy of COLMAP's database ``db`` at ``dst`` for another mapper (COLMAP opens a database for one at a
    time), by SQLite's backup: COLMAP keeps its database in WAL mode, where a file copy could miss pages."""
    src, out = sqlite3.connect(f"file:{db}?mode=ro", uri=True), sqlite3.connect(dst)
    try:
        src.backup(out)
    finally:
        out.close()
        src.close()
    return Path(dst)


# Each key frame is matched with the next SEQUENTIAL_OVERLAP ones, and (COLMAP's quadratic overlap) with those
# 2, 4, 8, ... frames on: 5, not COLMAP's 10, halves the pairs to verify and bundle-adjust, and the
# quadratic pairs still tie each frame to ones tens of metres on
SEQUENTIAL_OVERLAP = 5


# The same frames must give the same model. COLMAP's two-view RANSAC (the matchers' geometric verification)
# draws from a random seed unless given one, and its CPU matcher, on more than one thread, matched a few
# pairs of a drive differently from run to run (a pair's 252 matches became 24): one matching thread costs
# little (the verification keeps its threads), and with both the same frames give the same matches
VERIFICATION_SEED = 0
MATCHING_THREADS = 1


def verification_options(seed=VERIFICATION_SEED):
    """COLMAP's two-view geometric verification, seeded so that the same frames give the same matches."""
    vo = pycolmap.TwoViewGeometryOptions()
    vo.ransac.random_seed = seed
    return vo


def match_pairs(db, matching, frames, enu, workdir):
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = MATCHING_THREADS
    vo = verification_options()
    if matching == "sequential":
        po = pycolmap.SequentialPairingOptions()
        po.overlap = SEQUENTIAL_OVERLAP
        # loop detection would fetch a vocabulary tree and abort the process offline
        po.loop_detection = False
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, verification_options=vo,
                                  device=pycolmap.Device.cpu)
    elif matching == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mo, verification_options=vo, device=pycolmap.Device.cpu)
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
        pycolmap.match_spatial(db, matching_options=mo, pairing_options=po, verification_options=vo,
                               device=pycolmap.Device.cpu)
    elif matching == "custom":
        pairs = _gps_pairs(frames, enu)
        path = Path(workdir) / "pairs.txt"
        path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(path)
        pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, verification_options=vo,
                                   device=pycolmap.Device.cpu)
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
    if not photos:
        # a video's frames a metre apart: with global BA when the model grew 2.5 times, fewer iterations and
        # refinements of each BA, and the global BA without the points that add no coverage, mapping takes
        # 0.6x the time, to the same cameras (bench/drive.py, the calibration batteries); a few photos metres
        # apart keep the thorough BA, which costs them little
        opts.ba_global_frames_ratio = 2.5
        opts.ba_global_points_ratio = 2.5
        opts.mapper.ba_global_ignore_redundant_points3D = True
        opts.ba_local_max_num_iterations = 10
        opts.ba_global_max_num_iterations = 20
        opts.ba_global_max_refinements = 2
    opts.num_threads = -1
    # the pipeline's seed does not reach the mapper's own RANSAC (absolute pose) nor the triangulator's
    opts.random_seed = opts.mapper.random_seed = opts.triangulation.random_seed = seed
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
    axes then levels the model with that pitch: along a drive in one direction it is a slope (3 degrees
    are 7 m of height over 140 m). A car moves along its road, so the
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


# Seeds of the mapper's RANSAC and initial-pair choice. COLMAP's threads make runs differ, and a short
# forward-moving clip or a photo walk sometimes keeps a third of its frames or folds its track. A retry
# costs one mapping run, far less than a user finding out downstream; wide lenses need more than three.
MAPPING_SEEDS = (0, 1, 2, 3, 4)
GOOD_SHARE = 0.9
# A frame further from its GPS fix than ALIGN_M (gravity_aligned_sim3's inlier distance) and than
# ALIGN_MEDIANS times the median frame is off the model's fit: GPS noise, even a phone's, almost never puts
# a frame there, while a bent stretch of the model does.
ALIGN_M = 6.0
ALIGN_MEDIANS = 5.0


@dataclass(frozen=True)
class MappingJob:
    """What every mapping run of one reconstruction shares: COLMAP's database and image root, the mapper
    (incremental or global), whether distortion and the focal are refined, whether the images are photos
    metres apart (:func:`mapping_options`), and the progress callback."""

    db: Path
    root: Path
    mapper: str = "incremental"
    refine_distortion: bool = False
    photos: bool = False
    refine_focal: bool = True
    progress: Callable | None = None


# two frames "match" when COLMAP verified this many inlier matches between them (its own default minimum)
MIN_PAIR_INLIERS = 15
# matching shows overlap when this share of the frames is in a verified pair with a neighbour
MATCHED_SHARE = 0.8


def matched_frames(db):
    """(frames in at least one verified pair, frames) of COLMAP's database: what matching found, read from
    its ``two_view_geometries`` table (COLMAP encodes a pair as image_id1 * 2147483647 + image_id2)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        (n,) = con.execute("SELECT count(*) FROM images").fetchone()
        pairs = con.execute("SELECT pair_id FROM two_view_geometries WHERE rows >= ?", (MIN_PAIR_INLIERS,))
        seen = set()
        for (pid,) in pairs:
            seen.update((pid // 2147483647, pid % 2147483647))
    finally:
        con.close()
    return len(seen), n


class NoModel(StageFailed):
    """No model could be built; ``matched``, ``frames``: what matching showed (:func:`matched_frames`)."""

    def __init__(self, message, matched, frames):
        super().__init__(message)
        self.matched, self.frames = matched, frames

    @property
    def frames_match(self):
        return self.frames > 0 and self.matched >= MATCHED_SHARE * self.frames


def no_model(db, what="no model could be built"):
    """NoModel for a mapping that built nothing, saying what matching showed: frames that do not match
    their neighbours are the frames' fault (overlap, texture); frames that do are not."""
    matched, n = matched_frames(db)
    if n and matched >= MATCHED_SHARE * n:
        return NoModel(f"{what}, though {matched} of the {n} frames match their neighbours (the frames "
                       f"overlap)", matched, n)
    return NoModel(f"{what}: only {matched} of the {n} frames match a neighbour ({MIN_PAIR_INLIERS} verified "
                   f"matches or more); the frames do not overlap or have too little texture (try --matching "
                   f"exhaustive)", matched, n)


def mapping_models(job, out, n_frames, seed=0, names=None):
    """Mapping with bundle adjustment (of ``names`` only, when given) into folder ``out``: the sane models,
    largest first. Raises StageFailed when no model could be built."""
    db, root, mapper, progress = job.db, job.root, job.mapper, job.progress
    out.mkdir()
    registered = [0]

    def tick():
        registered[0] += 1
        if progress:
            progress("map", min(registered[0], n_frames), n_frames)

    if mapper == "global":
        recs = pycolmap.global_mapping(db, root, out)
    else:
        opts = mapping_options(job.refine_distortion, names, photos=job.photos, seed=seed,
                               refine_focal=job.refine_focal)
        opts.multiple_models = True
        recs = pycolmap.incremental_mapping(db, root, out, options=opts, next_image_callback=tick)
    recs = sorted((r for r in recs.values() if sanity_check(r, None)), key=lambda r: r.num_reg_images(), reverse=True)
    if not recs:
        raise no_model(db)
    return recs


def map_largest(job, out, n_frames, seed=0):
    """The largest sane model of :func:`mapping_models`, and the others of a split drive as (frames the kept
    model lacks, model), most first."""
    recs = mapping_models(job, out, n_frames, seed=seed)
    rec = recs[0]
    # other models count only for the frames the kept model lacks
    kept = {im.name for im in rec.images.values() if im.has_pose}
    others = [(len({im.name for im in r.images.values() if im.has_pose} - kept), r) for r in recs[1:]]
    return rec, sorted((o for o in others if o[0]), key=lambda o: o[0], reverse=True)


def residuals(imgs, gps):
    """Residual figures of registered images ``imgs`` against their GPS positions ``gps`` (local ENU)."""
    aligned = np.array([im.projection_center() for im in imgs])
    res = np.linalg.norm(aligned - gps, axis=1)
    res_h = np.linalg.norm(aligned[:, :2] - gps[:, :2], axis=1)
    return dict(residual_median_m=float(np.median(res)), residual_p90_m=float(np.percentile(res, 90)),
                horizontal_median_m=float(np.median(res_h)), aligned=int((~off_fit(res_h)).sum()))


def off_fit(res_h):
    """Which horizontal residuals (m) put a frame off the model's fit to its GPS (ALIGN_M, ALIGN_MEDIANS)."""
    return res_h >= max(ALIGN_M, ALIGN_MEDIANS * np.median(res_h))


def georegister_model(rec, imgs, gps, tilt=False, travel=True):
    """Move ``rec`` into the local ENU frame of the GPS (``gps``: the registered images' positions there)
    by the gravity-constrained similarity (``tilt``: tilted by the GPS heights too; ``travel``: levelled by
    the vehicle's down, :func:`travel_downs`, not the cameras' own: false for photos, which are not taken
    looking the way their taker walks); returns the 4x4 transform and the residual figures."""
    centres = np.array([im.projection_center() for im in imgs])
    rotations = np.array([im.cam_from_world().rotation.matrix() for im in imgs])
    if len(imgs) < 3:
        raise StageFailed("fewer than 3 registered frames: too few to geo-register the model")
    downs, pitches = travel_downs([im.name for im in imgs], rotations, centres) if travel else (rotations[:, 1, :], {})
    T, inl = gravity_aligned_sim3(centres, downs, gps, tilt=tilt)
    if inl.mean() < 0.5:
        raise GpsMisfit(
            f"the GPS is too noisy to align the model: only {inl.sum()} of {len(inl)} frames agree "
            f"within 6 m; check the track or its --gps-offset"
        )
    rec.transform(pycolmap.Sim3d(T))
    return T, dict(method="gravity-constrained 2D similarity (RANSAC) + height offset",
                   levelled_by="the direction of travel (each drive's mount pitch)" if pitches else
                   "the cameras' down axes",
                   mount_pitch_deg={Path(k).name: round(v, 2) for k, v in pitches.items()},
                   inliers=int(inl.sum()), scale=float(np.cbrt(abs(np.linalg.det(T[:, :3])))),
                   **residuals(imgs, gps))
