"""Stage ``reconstruct`` (step A.1): the geometric layer of a first drive, geo-registered to WGS84.
"""

import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

from mapstore.errors import BadInput, GpsMisfit, StageFailed
from mapstore.geo import LocalFrame, lon_lat_h
from mapstore.geometry.chunks import CHUNK_FRAMES, MIN_CHUNK_FRAMES, chunk_ranges, merge
from mapstore.geometry.sfm import (
    CAMERA_MODELS,
    DISTORTED_MODELS,
    EXHAUSTIVE_PHOTOS,
    MIN_FRAMES,
    MIN_UNCERTAINTY,
    WIDE_FOV_DEG,
    check_matching,
    estimate_focals,
    extract,
    gravity_aligned_sim3,
    keyframes,
    layer_rows,
    mapping_options,
    match_pairs,
    model_columns,
    reference_features,
    sanity_check,
    sift_settings,
    travel_downs,
    widen_cameras,
)
from mapstore.io import frames as frames_mod
from mapstore.store.blobs import jsonable

log = logging.getLogger(__name__)


def _models(db, root, out, mapper, refine_distortion, n_frames, progress, photos=False, seed=0, refine_focal=True,
            names=None):
    """Mapping with bundle adjustment (of ``names`` only, when given): the sane models, largest first.
    Raises StageFailed when no model could be built."""
    out.mkdir()
    registered = [0]

    def tick():
        registered[0] += 1
        if progress:
            progress("map", min(registered[0], n_frames), n_frames)

    if mapper == "global":
        recs = pycolmap.global_mapping(db, root, out)
    else:
        opts = mapping_options(refine_distortion, names, photos=photos, seed=seed, refine_focal=refine_focal)
        opts.multiple_models = True
        recs = pycolmap.incremental_mapping(db, root, out, options=opts, next_image_callback=tick)
    recs = sorted((r for r in recs.values() if sanity_check(r, None)), key=lambda r: r.num_reg_images(), reverse=True)
    if not recs:
        raise StageFailed(
            "no model could be built: the frames do not overlap or have too little texture "
            "(try --matching exhaustive, or --focal-px if the camera's focal length is known)"
        )
    return recs


def _mapping_failure(e, n_key, n_all, min_baseline_m):
    """The error to raise for a failed mapping ``e``: with :func:`_baseline_hint` added, unless a model was
    built and its GPS could not align it (GpsMisfit: more key frames are not what it needs)."""
    return e if isinstance(e, GpsMisfit) else StageFailed(str(e) + _baseline_hint(n_key, n_all, min_baseline_m))


def _baseline_hint(n_key, n_all, min_baseline_m):
    """What to add to a mapping failure when the key frames were few of many: a short clip (the GoPro's
    11 m walk: 104 frames, too few key frames at 1 m to map) maps with a smaller baseline."""
    if n_key >= KEY_HINT_FRAMES or n_key * 2 > n_all:
        return ""
    return (f"; only {n_key} of the {n_all} frames were key frames (one every {min_baseline_m:g} m of travel): "
            f"a short or slow clip may map with a smaller --min-baseline-m, such as 0.3")


# below this many key frames a mapping failure suggests a smaller --min-baseline-m
KEY_HINT_FRAMES = 40


def _map(db, root, out, mapper, refine_distortion, n_frames, progress, photos=False, seed=0, refine_focal=True):
    """The largest sane model of :func:`_models`, and the others of a split drive as (frames the kept
    model lacks, model), most first."""
    recs = _models(db, root, out, mapper, refine_distortion, n_frames, progress, photos=photos, seed=seed,
                   refine_focal=refine_focal)
    rec = recs[0]
    # other models count only for the frames the kept model lacks
    kept = {im.name for im in rec.images.values() if im.has_pose}
    others = [(len({im.name for im in r.images.values() if im.has_pose} - kept), r) for r in recs[1:]]
    return rec, sorted((o for o in others if o[0]), key=lambda o: o[0], reverse=True)


def _merge_split(rec, others, frames, enu, geo, report, travel=True):
    """The other models of a split drive (``others`` from :func:`_map`), each geo-registered on its own GPS
    and merged into ``rec`` when it has MIN_PART_FRAMES frames and the kept model's camera (a focal
    refined apart is another camera: its poses would not fit). Returns the frame counts of the models
    left out and ``geo`` with its residuals over the merged model."""
    by_name = {n: i for i, n in enumerate(frames["image"])}
    left, merged = [], []
    for n, part in others:
        imgs = [im for im in part.images.values() if im.has_pose and im.name in by_name]
        apart = [c for c in part.cameras if rec.exists_camera(c) and not np.allclose(
            part.cameras[c].params, rec.cameras[c].params, rtol=1e-9, atol=0)]
        if len(imgs) < MIN_PART_FRAMES or apart:
            left.append(n)
            continue
        try:
            _georegister(part, imgs, enu[[by_name[im.name] for im in imgs]], travel=travel)
        except StageFailed:
            left.append(n)
            continue
        merged.append(merge(rec, part))
    if merged:
        imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
        geo = (geo[0], dict(geo[1], method=geo[1]["method"] + f"; {len(merged)} more model(s) of a split drive the "
                                                              "same way on their own GPS, merged",
                            **_residuals(imgs, enu[[by_name[im.name] for im in imgs]])))
        report["split_models_merged"] = merged
    return left, geo


def _residuals(imgs, gps):
    """Residual figures of registered images ``imgs`` against their GPS positions ``gps`` (local ENU)."""
    aligned = np.array([im.projection_center() for im in imgs])
    res = np.linalg.norm(aligned - gps, axis=1)
    res_h = np.linalg.norm(aligned[:, :2] - gps[:, :2], axis=1)
    return dict(residual_median_m=float(np.median(res)), residual_p90_m=float(np.percentile(res, 90)),
                horizontal_median_m=float(np.median(res_h)), aligned=int((~_off_fit(res_h)).sum()))


def _off_fit(res_h):
    """Which horizontal residuals (m) put a frame off the model's fit to its GPS (ALIGN_M, ALIGN_MEDIANS)."""
    return res_h >= max(ALIGN_M, ALIGN_MEDIANS * np.median(res_h))


def _drop_off_gps(rec, enu, by_name):
    """Take the frames that sit off the fit to their GPS out of the model, with every 3D point they saw.

    A stretch the mapper placed wrong carries into every layer: on a fresh world (seed 519) 13 frames sat
    6-30 m from their fixes, within the share a model may have off, and the sign points they triangulated
    made a false 40 limit 13 m from any sign. Returns (frames, points) taken out."""
    imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
    if len(imgs) < 3:
        return 0, 0
    centres = np.array([im.projection_center() for im in imgs])
    gps = enu[[by_name[im.name] for im in imgs]]
    off = _off_fit(np.linalg.norm(centres[:, :2] - gps[:, :2], axis=1))
    bad = {im.image_id for im, o in zip(imgs, off) if o}
    if not bad:
        return 0, 0
    seen = [pid for pid, p in rec.points3D.items() if any(e.image_id in bad for e in p.track.elements)]
    for pid in seen:
        rec.delete_point3D(pid)
    for im in imgs:
        if im.image_id in bad:
            rec.deregister_frame(im.frame_id)
    return len(bad), len(seen)


def _georegister(rec, imgs, gps, tilt=False, travel=True):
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
                   **_residuals(imgs, gps))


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


def _map_and_register(db, root, workdir, mapper, refine_distortion, frames, enu, progress, photos,
                      refine_focal=True, focal=None):
    """Map and geo-register, retrying with the next seed until a model holds GOOD_SHARE of the frames
    where their GPS fixes put them (ALIGN_M) and, with ``focal`` (the report's estimates), keeps every focal
    within FAR_DRIFT of its estimate; the best attempt wins (focals held, most such frames, then frames
    registered). Returns (rec, others, (T, georegistration report), attempts)."""
    tag = "" if refine_focal else "fixed"
    by_name = {n: i for i, n in enumerate(frames["image"])}
    n = len(frames)
    tried, attempts, error = [], [], None
    for seed in MAPPING_SEEDS if mapper == "incremental" else (0,):
        try:
            rec, others = _map(db, root, workdir / f"sparse{tag}{seed}", mapper, refine_distortion, n, progress,
                               photos=photos, seed=seed, refine_focal=refine_focal)
        except StageFailed as e:
            attempts.append(dict(seed=seed, registered=0, outcome=f"seed {seed}: no model"))
            error = error or e
            continue
        imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
        try:
            geo = _georegister(rec, imgs, enu[[by_name[im.name] for im in imgs]], travel=not photos)
        except StageFailed as e:
            attempts.append(dict(seed=seed, registered=rec.num_reg_images(),
                                 outcome=f"seed {seed}: {rec.num_reg_images()}/{n} frames, not aligned to the GPS"))
            error = e
            continue
        # the frames that count are those registered where their GPS puts them: a model bent in one stretch
        # (a 300 m loop whose last 80 frames swung 13-30 m off) registers every frame and fits the rest
        agree = geo[1]["aligned"]
        far = _far_drifts(rec, frames, by_name, focal) if focal else []
        attempts.append(dict(seed=seed, registered=rec.num_reg_images(), agree=agree,
                             focal_px={int(c): float(cam.mean_focal_length()) for c, cam in rec.cameras.items()},
                             outcome=f"seed {seed}: {rec.num_reg_images()}/{n} frames"
                             + (f", {agree} where their GPS puts them" if agree < rec.num_reg_images() else "")
                             + "".join(f", the focal of {d} moved {m:.0%}" for d, m in far)))
        tried.append((not far, agree, rec.num_reg_images(), -seed, (rec, others, geo)))
        if agree >= GOOD_SHARE * n and not far:
            break
    if not tried:
        raise error
    return (*_middle_of_equals(tried), attempts)


def _middle_of_equals(tried):
    """The attempt to keep of ``tried`` ((focals held, frames where their GPS puts them, frames registered,
    -seed, (rec, others, geo))): the best by the first three; among three or more equal ones, the one whose
    focals are nearest the middle of theirs, else the first seed.

    Equal models of one drive still differ in their focal, by COLMAP's draw of its initial pair and threads:
    four seeds of a 120-degree gentle street, each 111/136 frames, refined it to 176.9, 178.7, 178.8 and
    177.9 px (true 184.8), the first seed furthest from the others; any seed may be the outlier."""
    best = max(t[:3] for t in tried)
    tied = sorted((t for t in tried if t[:3] == best), key=lambda t: -t[3])
    if len(tied) < 3:
        return tied[0][4]
    ids = sorted(set.intersection(*(set(t[4][0].cameras) for t in tied)))
    if not ids:
        return tied[0][4]
    focals = np.array([[t[4][0].cameras[c].mean_focal_length() for c in ids] for t in tied])
    off = np.abs(focals / np.median(focals, axis=0) - 1).sum(axis=1)
    return tied[int(np.argmin(off))][4]


# The smallest part of a split chunk that is geo-registered and merged: 20 frames are about 30 m of
# street, enough for the GPS to fix its scale; smaller parts are left out (and counted).
MIN_PART_FRAMES = 20


def _seam_targets(rec, fr, enu):
    """GPS positions of chunk frames ``fr``, those already in ``rec`` taking its positions; and which."""
    targets = enu.copy()
    seam = np.zeros(len(fr), bool)
    for i, name in enumerate(fr["image"]):
        im = rec.find_image_with_name(name) if rec is not None else None
        if im is not None and im.has_pose:
            targets[i] = im.projection_center()
            seam[i] = True
    return targets, seam


def _map_chunks(db, root, workdir, frames, enu, ranges, progress, report):
    """Map frames ``ranges`` (overlapping chunks of one drive) one by one and merge them into one model.

    Every chunk keeps the drive's focal as estimated (or given) fixed: one camera for the merged model,
    and no chunk's forward motion can pull it (a 150-frame chunk's refinement took a focal 0.4 % off
    the truth to 9 % off). Every sane part of a chunk from MIN_PART_FRAMES frames (a chunk the mapper
    splits, as one did at its first 57 frames) is geo-registered on its GPS, tilted by its heights too
    (a chunk drives one way: its camera's mount pitch is a slope), its frames already in the model taking
    the model's positions: seams follow the model, drift ends at a chunk. (Those frames once counted five
    times, and a chunk's fit then followed its 30 m seam and swung 6 m off the GPS at its far end.) A
    chunk is mapped again with the next seed while its parts hold under GOOD_SHARE of its frames; a part
    the GPS cannot align is left out, with a warning. Returns what
    :func:`_map_and_register` does, the georegistration figures over the merged model;
    ``report["chunks"]`` gets one row a chunk."""
    rec, first_geo, chunks, left = None, None, [], []
    for k, (a, b) in enumerate(ranges):
        fr = frames.iloc[a:b].reset_index(drop=True)
        by_name = {n: i for i, n in enumerate(fr["image"])}
        best = None
        for seed in MAPPING_SEEDS:
            try:
                parts = _models(db, root, workdir / f"chunk{k}_{seed}", "incremental", False, len(fr), progress,
                                seed=seed, refine_focal=False, names=list(fr["image"]))
            except StageFailed as e:
                best = best or (0, seed, [], [str(e)])
                continue
            placed, failed = [], []
            for part in parts:
                imgs = [im for im in part.images.values() if im.has_pose and im.name in by_name]
                if len(imgs) < MIN_PART_FRAMES:
                    failed.append(f"a part of {len(imgs)} frames (under {MIN_PART_FRAMES})")
                    continue
                # each part's seam: the model so far (this chunk's earlier parts are not in it yet, and a
                # part shares no frame with its chunk's others)
                targets, seam = _seam_targets(rec, fr, enu[a:b])
                rows = [by_name[im.name] for im in imgs]
                try:
                    T, g = _georegister(part, imgs, targets[rows], tilt=True)
                except StageFailed as e:
                    failed.append(f"a part of {len(imgs)} frames: {e}")
                    continue
                placed.append((part, T, g, int(seam[rows].sum())))
            covered = len({im.name for p in placed for im in p[0].images.values() if im.has_pose})
            if best is None or covered > best[0]:
                best = (covered, seed, placed, failed)
            if covered >= GOOD_SHARE * len(fr):
                break
        covered, seed, placed, failed = best
        row = dict(frames=[a, b - 1], seed=seed, parts=len(placed), registered=covered, added=0, shared=0,
                   left_out=failed)
        for part, T, g, shared in placed:
            if rec is None:
                rec, first_geo = part, (T, g)
                row["added"] += part.num_reg_images()
            else:
                row["added"] += merge(rec, part)
            row["shared"] += shared
            row.setdefault("residual_median_m", g["residual_median_m"])
        if failed:
            left.append(f"chunk {k + 1} (key frames {a} to {b - 1}): " + "; ".join(failed))
        chunks.append(row)
    if rec is None:
        raise StageFailed("no chunk of the drive gave a model the GPS could align: " + "; ".join(left))
    if left:
        report["warnings"].append("parts of chunks were left out: " + " | ".join(left))
    by_name = {n: i for i, n in enumerate(frames["image"])}
    imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
    gps = enu[[by_name[im.name] for im in imgs]]
    res = np.linalg.norm(np.array([im.projection_center() for im in imgs]) - gps, axis=1)
    report["chunks"] = chunks
    report["focal_fixed"] = True
    geo = (first_geo[0], dict(
        method=f"{len(ranges)} chunks of {ranges[0][1] - ranges[0][0]} key frames, each part a gravity-constrained "
               "2D similarity (RANSAC) + height offset on its GPS and the frames it shares, merged",
        inliers=int((res < ALIGN_M).sum()), scale=first_geo[1]["scale"], **_residuals(imgs, gps)))
    retried = [f"chunk {k + 1}: seed {c['seed']} kept, {c['registered']}/{c['frames'][1] - c['frames'][0] + 1} frames"
               for k, c in enumerate(chunks) if c["seed"]]
    if retried:
        report["warnings"].append("chunks were mapped again with other seeds: " + "; ".join(retried))
    return rec, [], geo, []


# A consumer GPS (phone, dashcam) is good to a few metres; a model whose cameras sit further from their
# fixes than this (median) was bent by its calibration, not by the GPS.
RESIDUAL_WARN_M = 5.0


def _focal_drift(rec, frames, by_name, focal):
    """{drive: (start focal, refined focal, share moved)} of the mapped model's cameras."""
    out = {}
    for im in rec.images.values():
        if im.has_pose and im.name in by_name:
            drive = frames["drive"].iloc[by_name[im.name]]
            if drive not in out and drive in focal:
                f0, f1 = focal[drive]["focal_px"], float(rec.cameras[im.camera_id].mean_focal_length())
                out[drive] = (f0, f1, abs(f1 - f0) / f0)
    return out


# A refinement that moves the focal this many times the estimate's uncertainty (8 % at the least) has left
# the estimate's basin for the degenerate solutions of forward motion, not corrected it.
FAR_DRIFT = 4.0


def _far_drifts(rec, frames, by_name, focal):
    """[(drive, share moved)] of the drives whose focal moved beyond FAR_DRIFT times its uncertainty."""
    return [(d, moved) for d, (_, _, moved) in _focal_drift(rec, frames, by_name, focal).items()
            if moved > FAR_DRIFT * focal[d].get("uncertainty", MIN_UNCERTAINTY)]


def _calibration_warnings(rec, geo, frames, by_name, focal):
    """What says the refined focal (or the model it gave) is not to be trusted: a focal moved beyond its
    estimate's uncertainty, a residual far above the GPS's noise."""
    out = []
    for drive, (f0, f1, moved) in _focal_drift(rec, frames, by_name, focal).items():
        tol = focal[drive].get("uncertainty", MIN_UNCERTAINTY)
        if moved > tol:
            out.append(f"bundle adjustment moved the focal of {drive} from {f0:.1f} to {f1:.1f} px ({moved:.1%}, "
                       f"beyond the estimate's {tol:.1%}): forward motion leaves the focal weakly determined")
    if geo[1]["residual_median_m"] > RESIDUAL_WARN_M:
        out.append(f"the cameras sit {geo[1]['residual_median_m']:.1f} m (median) from their GPS fixes, far above "
                   f"a GPS's noise ({RESIDUAL_WARN_M:.0f} m)")
    return out


FIXED_MARGIN = 0.05


def _fixed_wins(refined_frames, refined_res, fixed_frames, fixed_res, far):
    """Whether the model mapped with the focal fixed is kept over the refined one (see :func:`_or_fixed`)."""
    return fixed_frames >= 0.8 * refined_frames and \
        fixed_res < (1 + FIXED_MARGIN if far else 1 - FIXED_MARGIN) * refined_res


def _or_fixed(report, refined, doubted, far, map_fixed):
    """The refined mapping, or the one with the focal fixed (``map_fixed()``) when it fits the GPS clearly
    better (a bent model shows in its residual: FIXED_MARGIN lower) and holds at least 80 % of the other's
    frames; noted in the report (``focal_check``), and as a warning when the refined one was ``doubted``.
    When the refinement moved the focal ``far`` (FAR_DRIFT), the burden turns: the fixed one is kept unless
    it fits the GPS clearly worse."""
    rec, geo = refined[0], refined[2]
    r_res = geo[1]["residual_median_m"]
    try:
        fixed = map_fixed()
    except StageFailed as e:
        report["focal_check"] = dict(refined_residual_m=r_res, fixed=str(e), kept="refined")
        if doubted:
            report["warnings"].append(f"mapped again with the focal fixed: {e}; kept the refined model")
        return refined
    f_res = fixed[2][1]["residual_median_m"]
    # the GPS noise (metres) dwarfs a centimetre between two good models: the refined one (every frame's
    # evidence on the focal) stays unless the fixed one fits clearly better
    better = _fixed_wins(rec.num_reg_images(), r_res, fixed[0].num_reg_images(), f_res, far)
    report["focal_check"] = dict(refined_residual_m=r_res, refined_frames=rec.num_reg_images(),
                                 fixed_residual_m=f_res, fixed_frames=fixed[0].num_reg_images(),
                                 kept="fixed" if better else "refined")
    if doubted:
        report["warnings"].append(
            f"mapped again with the focal fixed: {fixed[0].num_reg_images()} frames, residual {f_res:.1f} m median "
            f"against {r_res:.1f} m refined; kept the {'fixed' if better else 'refined'} model")
    report["focal_fixed"] = better
    return fixed if better else refined


def run(store, drives, matching="auto", camera_model="auto", focal_px=None, max_features=None,
        max_image_size=None, refine_distortion=False, mapper="incremental", progress=None,
        min_baseline_m=1.0, refine_focal=False, chunk_frames=CHUNK_FRAMES, first_octave=None):
    """Reconstruct ``drives`` into one model and write it as one new version of the geometric layer.

    Returns the report: frames registered / total, mean reprojection error,
    how the focal length was found, the geo-registration residual (median and
    90th percentile, metres). A given focal (``focal_px``, EXIF) is held fixed unless ``refine_focal``;
    an estimated one is mapped both refined and fixed, and the fixed model kept only when it fits the GPS
    clearly better (:func:`_or_fixed`); a refinement that moved the focal beyond the estimate's
    uncertainty, or a model far from the GPS, is warned about. One drive of more than 3 ``chunk_frames``
    key frames is mapped in overlapping chunks, each geo-registered, and merged (:func:`_map_chunks`;
    0: never). ``max_features`` and ``first_octave``: SIFT's, None for :func:`sift_settings`' choice.
    Evaluation against a world's truth is
    :func:`mapstore.evaluation.geometric.cameras`, after the stage.
    """
    # COLMAP logs every image it touches; keep its log for -vv (debug) runs
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 2
    drives = list(dict.fromkeys(drives))
    if not drives:
        raise BadInput("give at least one --drive")
    check_matching(matching)
    if mapper not in ("incremental", "global"):
        raise BadInput("--mapper must be incremental or global")
    if chunk_frames and chunk_frames < MIN_CHUNK_FRAMES:
        raise BadInput(f"--chunk-frames must be 0 (never chunk) or at least {MIN_CHUNK_FRAMES}: a chunk is a drive "
                       "of its own to map")
    if camera_model not in CAMERA_MODELS:
        raise BadInput(f"unknown --camera-model {camera_model!r}; use one of: {', '.join(CAMERA_MODELS)}")
    all_frames = frames_mod.read(store, drives)
    frames = keyframes(all_frames, min_baseline_m)
    if len(frames) < MIN_FRAMES:
        raise StageFailed(f"{len(frames)} frames are too few to reconstruct; at least {MIN_FRAMES} are needed")
    lon, lat, hgt = lon_lat_h(frames.geometry)
    frame = LocalFrame(float(np.mean(lon)), float(np.mean(lat)), float(np.mean(hgt)))
    enu = np.column_stack(frame.to_local(lon, lat, hgt))
    # photo folders (no frame rate: images, not a video) are few frames far apart
    drive_rows = [r for r in store.rows("drives") if r["drive"] in drives]
    photos = all(r["fps"] is None for r in drive_rows)
    octave, n_features = sift_settings(photos, [(r["width"], r["height"]) for r in drive_rows], max_features,
                                       first_octave, max_image_size)
    asked = matching
    if matching == "auto":
        matching = ("exhaustive" if len(frames) <= EXHAUSTIVE_PHOTOS else "spatial") if photos else "sequential"
    report = dict(drives=drives, matching=matching, mapper=mapper, frames_ingested=len(all_frames),
                  frames_total=len(frames), min_baseline_m=min_baseline_m, sift_first_octave=octave,
                  sift_max_features=n_features, warnings=[])
    timings = {}
    with tempfile.TemporaryDirectory(prefix="mapstore-sfm-") as workdir:
        db = Path(workdir) / "database.db"
        t0 = time.perf_counter()
        if progress:
            progress("extract", 0, 1)
        extract(db, store.root, frames["image"], "SIMPLE_RADIAL" if camera_model == "auto" else camera_model,
                n_features, max_image_size,
                first_octave=octave)
        timings["extract_s"] = time.perf_counter() - t0
        if progress:
            progress("extract", 1, 1)
            progress("match", 0, 1)
        t0 = time.perf_counter()
        match_pairs(db, matching, frames, enu, workdir)
        timings["match_s"] = time.perf_counter() - t0
        d = pycolmap.Database.open(str(db))
        report["matched_pairs"] = int(d.num_verified_image_pairs())
        d.close()
        if progress:
            progress("match", 1, 1)
        t0 = time.perf_counter()
        report["focal"] = estimate_focals(db, store.root, frames, workdir, focal_px, refine_distortion, progress)
        timings["focal_s"] = time.perf_counter() - t0
        wide = widen_cameras(db, report["focal"]) if camera_model == "auto" else []
        if wide:
            # a barrel lens seen as a pinhole looks narrower than it is: estimate again, distortion and all
            redo = [d for d in wide if not report["focal"][d].get("given")]
            if redo:
                report["focal"].update(estimate_focals(db, store.root, frames, workdir, focal_px, True, progress,
                                                       drives=redo))
        for drive, h in report["focal"].items():
            h["camera_model"] = "RADIAL" if drive in wide else (
                "SIMPLE_RADIAL" if camera_model == "auto" else camera_model)
        if wide:
            report["warnings"].append(
                f"{', '.join(wide)}: a field of view over {WIDE_FOV_DEG:.0f} degrees; estimated and mapped as RADIAL "
                "with its distortion refined")
        distortion = refine_distortion or bool(wide) or camera_model in DISTORTED_MODELS
        report["distortion_refined"] = distortion
        t0 = time.perf_counter()
        by_name = {n: i for i, n in enumerate(frames["image"])}
        refine = refine_focal or not all(h.get("given") for h in report["focal"].values())

        # one drive's video in chunks when long (a photo folder, or drives of one street, map as one)
        ranges = chunk_ranges(len(frames), chunk_frames) \
            if mapper == "incremental" and len(drives) == 1 and not photos else [(0, len(frames))]
        try:
            if len(ranges) > 1:
                rec, others, geo, attempts = _map_chunks(db, store.root, Path(workdir), frames, enu, ranges,
                                                         progress, report)
            else:
                estimated = {d: h for d, h in report["focal"].items() if not h.get("given")}
                rec, others, geo, attempts = _map_and_register(db, store.root, Path(workdir), mapper, distortion,
                                                               frames, enu, progress, photos, refine_focal=refine,
                                                               focal=estimated if refine else None)
                report["focal_fixed"] = not refine
        except StageFailed as e:
            raise _mapping_failure(e, len(frames), len(all_frames), min_baseline_m) from None
        if refine and mapper == "incremental" and len(ranges) == 1:
            doubts = _calibration_warnings(rec, geo, frames, by_name, report["focal"])
            report["warnings"] += doubts
            # an estimated focal is a hypothesis: the model mapped with it fixed is the other one, and the GPS
            # (which the images never saw) judges between them; the refined mapping alone varies run to run.
            if doubts or not all(h.get("given") for h in report["focal"].values()):
                far = bool(_far_drifts(rec, frames, by_name, report["focal"]))
                rec, others, geo, attempts = _or_fixed(report, (rec, others, geo, attempts), bool(doubts), far,
                                                       lambda: _map_and_register(
                                                           db, store.root, Path(workdir), mapper, distortion, frames,
                                                           enu, progress, photos, refine_focal=False))
        kept = rec.num_reg_images()
        others, geo = _merge_split(rec, others, frames, enu, geo, report, travel=not photos)
        timings["map_s"] = time.perf_counter() - t0
        if len(attempts) > 1:
            report["warnings"].append("mapping was retried with other seeds: " +
                                      "; ".join(a["outcome"] for a in attempts))
        report["mapping_attempts"] = attempts
        if report.get("split_models_merged"):
            report["warnings"].append(
                f"the frames split into {len(others) + len(report['split_models_merged']) + 1} models; the largest "
                f"({kept} frames) and {report['split_models_merged']} frames of others, each geo-registered on its "
                "own GPS, were merged" + (f"; left out models of {others} frames" if others else ""))
        elif others:
            report["warnings"].append(
                f"the frames split into {len(others) + 1} models; kept the largest ({rec.num_reg_images()} frames), "
                f"left out models of {others} frames"
            )
        report["other_models"] = others
        report["frames_registered"] = rec.num_reg_images()
        report["mean_reprojection_error_px"] = float(rec.compute_mean_reprojection_error())
        report["points"] = rec.num_points3D()
        report["timings"] = timings
        imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
        T, report["georegistration"] = geo
        off = rec.num_reg_images() - geo[1]["aligned"]
        if off > (1 - GOOD_SHARE) * rec.num_reg_images():
            report["warnings"].append(
                f"{off} of {rec.num_reg_images()} frames sit far from their GPS fixes (more than {ALIGN_M:.0f} m and "
                f"{ALIGN_MEDIANS:.0f} times the median; p90 {geo[1]['residual_p90_m']:.1f} m): the model is bent "
                "there (those frames are left out of it); reconstruct again, or with a smaller --chunk-frames "
                "(for instance 100) to map the drive in pieces")
        for drive, (_, refined, _) in _focal_drift(rec, frames, by_name, report["focal"]).items():
            report["focal"][drive]["refined_focal_px"] = refined
        n_off, n_points = _drop_off_gps(rec, enu, by_name)
        if n_off:
            report["off_gps_dropped"] = dict(frames=n_off, points=n_points)
            report["warnings"].append(
                f"{n_off} frames sat far from their GPS fixes (a stretch the mapper placed wrong); they and the "
                f"{n_points} points they saw are left out of the model, so that no layer is built on them")
            report["frames_registered"] = rec.num_reg_images()
            report["mean_reprojection_error_px"] = float(rec.compute_mean_reprojection_error())
            report["points"] = rec.num_points3D()
            imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]

        blobs = model_columns(rec)
        refs = reference_features(db, rec, frames, by_name)
        cam_rows, point_rows = layer_rows(rec, imgs, frames, by_name, frame)

    params = dict(drives=drives, matching=asked, camera_model=camera_model, focal_px=focal_px,
                  refine_focal=refine_focal, max_features=n_features, first_octave=octave,
                  refine_distortion=refine_distortion,
                  mapper=mapper, min_baseline_m=min_baseline_m, chunk_frames=chunk_frames)
    with store.stage("reconstruct", params) as w:
        w.replace_all("geometric_cameras", cam_rows)
        w.replace_all("geometric_points", point_rows)
        w.replace_all("geometric_models", [dict(
            drives=json.dumps(drives), origin_lon=frame.lon0, origin_lat=frame.lat0, origin_h=frame.h0,
            model_to_local=json.dumps(T.tolist()), report=json.dumps(jsonable(report)), **blobs)])
        w.replace_all("reference_features", refs)
        w.report = jsonable(report)
    return report
