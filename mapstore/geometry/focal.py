"""The camera's focal length found from the drive itself, when no one gives it.

A sweep of fields of view on the frames around the drive's sharpest turn (a turn fixes the focal, pure
forward motion does not), judged by frames registered and reprojection error, then checked on more
windows of the drive: the estimate is the window nearest the others, their spread its uncertainty.
"""

import math
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from mapstore.geo import LocalFrame, lon_lat_h
from mapstore.geometry.sfm import (
    CANDIDATE_FOV_DEG,
    SWEEP_FRAMES,
    NoModel,
    best_model,
    copy_database,
    mapping_options,
    no_model,
    sanity_check,
)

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


@dataclass(frozen=True)
class _Camera:
    """One drive's camera as the trials map it: COLMAP's database and image root, a work folder, the
    camera's id and its database row, every camera (for the sanity check), and whether the distortion
    is estimated too."""

    db: Path
    root: Path
    workdir: Path
    cam_id: int
    cam: object
    cams: dict
    refine_distortion: bool


def _trial(c, tag, names, focal, seed=0):
    """Map ``names`` once from the start focal ``focal`` (refined by COLMAP) with the mapper's ``seed``;
    a trial row."""
    db, root, workdir, cam_id, cams = c.db, c.root, c.workdir, c.cam_id, c.cams
    trial_db = Path(workdir) / f"trial_{tag}.db"
    copy_database(db, trial_db)
    set_focal(trial_db, cam_id, focal)
    out = Path(workdir) / f"trial_{tag}"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    opts = mapping_options(c.refine_distortion, names, seed=seed)
    opts.multiple_models = False
    # a window of a straight street: every pair moves forward more than COLMAP's 0.95 and sees its
    # points under less than its 16 degrees; with these the window still starts a model
    opts.mapper.init_max_forward_motion = TRIAL_MAX_FORWARD
    opts.mapper.init_min_tri_angle = TRIAL_MIN_TRI_ANGLE
    try:
        recs = pycolmap.incremental_mapping(trial_db, root, out, options=opts)
    finally:
        trial_db.unlink()
    rec, _ = best_model(recs)
    if rec is not None and sanity_check(rec, cams, min_images=len(names) // 2):
        found = rec.cameras[cam_id] if cam_id in rec.cameras else next(iter(rec.cameras.values()))
        return dict(start_px=focal, registered=rec.num_reg_images(),
                    error_px=rec.compute_mean_reprojection_error(), focal_px=found.mean_focal_length(),
                    params=[float(v) for v in found.params])
    return dict(start_px=focal, registered=0, error_px=None, focal_px=None)


# Trials mapped side by side: one of a window's 40 frames keeps little more than one core busy, and each
# has its own copy of the database and its own folder.
TRIAL_WORKERS = 2


def _trials(c, jobs, progress=None):
    """``_trial(c, tag, names, focal, seed)`` for each of ``jobs``, TRIAL_WORKERS at a time; in their order."""
    # a trial that gives no model is an expected outcome, not an error for COLMAP to print
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 3)
    try:
        with ThreadPoolExecutor(max_workers=TRIAL_WORKERS) as pool:
            futures = [pool.submit(_trial, c, *job) for job in jobs]
            out = []
            for k, f in enumerate(futures):
                out.append(f.result())
                if progress:
                    progress("focal", k + 1, len(jobs))
            return out
    finally:
        pycolmap.logging.minloglevel = level


def _sweep(c, drive, names, progress, seed0=0):
    """Map ``names`` once for each candidate field of view (seeds from ``seed0``); one trial row each."""
    starts = [(c.cam.width / 2) / math.tan(math.radians(fov) / 2) for fov in CANDIDATE_FOV_DEG]
    # each candidate its own seed: COLMAP re-estimates an unknown focal from its initial pair, so the
    # candidates differ less by their start than by the draw of that pair
    found = _trials(c, [(f"{drive}_{fov}", names, f, seed0 + k)
                        for k, (fov, f) in enumerate(zip(CANDIDATE_FOV_DEG, starts))], progress)
    return [dict(fov_deg=fov, **t) for fov, t in zip(CANDIDATE_FOV_DEG, found)]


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


def estimate_focals(db, root, frames, workdir, focal_px, refine_distortion, progress, drives=None, priors=None):
    """Initial focal of every camera (of ``drives``, all by default): hint, the video's metadata
    (``priors``: {drive: (focal px, where it came from)}), EXIF, or the best of a field-of-view sweep
    checked on more windows of the drive. Returns {drive: how} (``uncertainty``: a share of the focal).
    With ``refine_distortion`` the windows estimate the distortion too."""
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
        if drive in (priors or {}):
            f, source = priors[drive]
            set_focal(db, cam_id, f, prior=True)
            how[drive] = dict(method=f"the video's metadata ({source})", focal_px=float(f), given=True, **ids)
            continue
        if cam.has_prior_focal_length:
            how[drive] = dict(method="EXIF focal length", focal_px=float(cam.mean_focal_length()), given=True, **ids)
            continue
        c = _Camera(db, root, workdir, cam_id, cam, cams, refine_distortion)
        windows = _sweep_windows(group, n_windows=3 + CHECK_WINDOWS)
        # the sharpest turn, seen from frames a little before and after, then the next turns
        tries = windows[:1] + _shifted(group["image"].tolist(), windows[0]) + windows[1:3]
        good = []
        # one mapping run is a draw (COLMAP's threads and its initial pair): when no window gives a model,
        # the windows are swept once more with other seeds
        for names, seeds in [(n, 0) for n in tries] + [(n, SWEEP_RETRY_SEED) for n in tries]:
            trials = _sweep(c, drive, names, progress, seed0=seeds)
            good = [t for t in trials if t["registered"]]
            if good:
                break
        if not good:
            fovs = ", ".join(f"{f:g}" for f in CANDIDATE_FOV_DEG)
            found = no_model(db, f"the focal search found no focal length for drive {drive}: no field of view "
                                 f"({fovs} degrees) gave a model of the {len(tries[0])} frames around any of its "
                                 f"{min(len(windows), 3)} sharpest turns, with two seeds each")
            if found.frames_match:
                found = NoModel(f"{found}; pass the camera's focal length in pixels with --focal-px (the lens's "
                                f"horizontal field of view F gives width / 2 / tan(F / 2))", found.matched,
                                found.frames)
            raise found
        best = max(good, key=lambda t: (t["registered"], -t["error_px"]))
        others = _shifted(group["image"].tolist(), names) + [w for w in windows[1:] if w != names][:CHECK_WINDOWS]
        checks = _trials(c, [(f"{drive}_check{k}", w, best["focal_px"], 0) for k, w in enumerate(others)])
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
