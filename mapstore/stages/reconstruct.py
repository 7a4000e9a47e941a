"""Stage ``reconstruct`` (step A.1): the geometric layer of a first drive, geo-registered to WGS84.
"""

import json
import logging
import math
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pycolmap

from mapstore.errors import BadInput, GpsMisfit, StageFailed
from mapstore.geo import LocalFrame, lon_lat_h
from mapstore.geometry.chunks import (
    CHUNK_FRAMES,
    MIN_CHUNK_FRAMES,
    chunk_ranges,
    drop_off_gps,
    map_chunks,
    merge_split,
)
from mapstore.geometry.focal import MIN_UNCERTAINTY, estimate_focals
from mapstore.geometry.sfm import (
    ALIGN_M,
    ALIGN_MEDIANS,
    CAMERA_MODELS,
    DISTORTED_MODELS,
    EXHAUSTIVE_PHOTOS,
    GOOD_SHARE,
    KEY_TURN_DEG,
    MAPPING_SEEDS,
    MIN_FRAMES,
    WIDE_FOV_DEG,
    MappingJob,
    NoModel,
    check_matching,
    copy_database,
    extract,
    georegister_model,
    keyframes,
    map_largest,
    match_pairs,
    sift_image_size,
    sift_settings,
    small_frames,
    widen_cameras,
)
from mapstore.io import frames as frames_mod
from mapstore.store.blobs import jsonable
from mapstore.store.colmap import layer_rows, model_columns, reference_features

log = logging.getLogger(__name__)


def _mapping_failure(e, n_key, n_all, min_baseline_m, focal=None):
    """The error to raise for a failed mapping ``e``: with :func:`_baseline_hint` added, unless a model was
    built and its GPS could not align it (GpsMisfit: more key frames are not what it needs). When the
    frames match and still no model came, the focal length (``focal``: the report's) is named instead."""
    if isinstance(e, GpsMisfit):
        return e
    if isinstance(e, NoModel) and e.frames_match and focal:
        return StageFailed(f"{e}; the focal length is the likely cause: {_focal_said(focal)}")
    return StageFailed(str(e) + _baseline_hint(n_key, n_all, min_baseline_m))


def _focal_said(focal):
    """What the mapping was given as each camera's focal, and what to do about it."""
    parts = []
    for drive, h in focal.items():
        fov = math.degrees(2 * math.atan(h["width"] / 2 / h["focal_px"])) if h.get("width") else None
        at = f"{h['focal_px']:.0f} px" + (f" (a {fov:.0f}-degree field of view)" if fov else "")
        if h.get("given"):
            parts.append(f"drive {drive} was mapped with {at} from its {h['method']}: check it")
        else:
            parts.append(f"drive {drive} was mapped with {at}, which the focal search estimated ({h['method']}); "
                         f"pass the camera's focal length with --focal-px")
    return "; ".join(parts)


def _baseline_hint(n_key, n_all, min_baseline_m):
    """What to add to a mapping failure when the key frames were few of many: a short clip (the GoPro's
    11 m walk: 104 frames, too few key frames at 1 m to map) maps with a smaller baseline."""
    if n_key >= KEY_HINT_FRAMES or n_key * 2 > n_all:
        return ""
    return (f"; only {n_key} of the {n_all} frames were key frames (one every {min_baseline_m:g} m of travel): "
            f"a short or slow clip may map with a smaller --min-baseline-m, such as 0.3")


# below this many key frames a mapping failure suggests a smaller --min-baseline-m
KEY_HINT_FRAMES = 40


def _map_and_register(job, workdir, frames, enu, focal=None):
    """Map and geo-register, retrying with the next seed until a model holds GOOD_SHARE of the frames
    where their GPS fixes put them (ALIGN_M) and, with ``focal`` (the report's estimates), keeps every focal
    within FAR_DRIFT of its estimate; the best attempt wins (focals held, most such frames, then frames
    registered). Returns (rec, others, (T, georegistration report), attempts)."""
    tag = "" if job.refine_focal else "fixed"
    by_name = {n: i for i, n in enumerate(frames["image"])}
    n = len(frames)
    tried, attempts, error = [], [], None
    for seed in MAPPING_SEEDS if job.mapper == "incremental" else (0,):
        try:
            rec, others = map_largest(job, workdir / f"sparse{tag}{seed}", n, seed=seed)
        except StageFailed as e:
            attempts.append(dict(seed=seed, registered=0, outcome=f"seed {seed}: no model"))
            error = error or e
            continue
        imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
        try:
            geo = georegister_model(rec, imgs, enu[[by_name[im.name] for im in imgs]], travel=not job.photos)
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


class _Cancelled(Exception):
    """Raised inside a mapping run on a thread that is no longer wanted (at its next registered frame)."""


class Beside:
    """``call(progress)`` on a thread beside the caller's; its ``progress`` stops it (:class:`_Cancelled`) at
    the next frame the mapper registers once :meth:`cancel` is called (pycolmap releases the GIL while it maps,
    and calls the progress back after each frame)."""

    def __init__(self, call):
        self._stop = threading.Event()
        self._out = {}
        self._thread = threading.Thread(target=self._run, args=(call,), name="mapstore-beside", daemon=True)
        self._thread.start()

    def _progress(self, *_):
        if self._stop.is_set():
            raise _Cancelled()

    def _run(self, call):
        try:
            self._out["value"] = call(self._progress)
        except BaseException as e:   # handed to the caller of result(), in its own thread
            self._out["error"] = e

    def result(self):
        """What ``call`` returned, or what it raised, raised here."""
        self._thread.join()
        if "error" in self._out:
            raise self._out["error"]
        return self._out["value"]

    def cancel(self):
        """Stop the run if it is still going, and wait for it (it writes into the caller's folder)."""
        self._stop.set()
        self._thread.join()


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


@dataclass(frozen=True)
class ReconstructOptions:
    """How ``reconstruct`` maps (``mapstore reconstruct``'s options): the image pairs matched
    (``matching``), COLMAP's camera model, a known focal (``focal_px``, refined only with
    ``refine_focal``), SIFT's budget (``max_features``, ``max_image_size``, ``first_octave``; None:
    :func:`sift_settings`' and :func:`sift_image_size`' choice), whether distortion is refined, the
    mapper, the key frames' spacing (``min_baseline_m``) and the chunks of a long drive (``chunk_frames``,
    0: never)."""

    matching: str = "auto"
    camera_model: str = "auto"
    focal_px: float | None = None
    refine_focal: bool = False
    max_features: int | None = None
    max_image_size: int | None = None
    first_octave: int | None = None
    refine_distortion: bool = False
    mapper: str = "incremental"
    min_baseline_m: float = 1.0
    chunk_frames: int = CHUNK_FRAMES


def run(store, drives, options=ReconstructOptions(), progress=None):
    """Reconstruct ``drives`` into one model and write it as one new version of the geometric layer.

    Returns the report: frames registered / total, mean reprojection error,
    how the focal length was found, the geo-registration residual (median and
    90th percentile, metres). A given focal (``focal_px``, EXIF) is held fixed unless ``refine_focal``;
    an estimated one is mapped both refined and fixed, and the fixed model kept only when it fits the GPS
    clearly better (:func:`_or_fixed`); a refinement that moved the focal beyond the estimate's
    uncertainty, or a model far from the GPS, is warned about. One drive of more than 3 ``chunk_frames``
    key frames is mapped in overlapping chunks, each geo-registered, and merged
    (:func:`mapstore.geometry.chunks.map_chunks`; 0: never). ``max_features`` and ``first_octave``: SIFT's,
    None for :func:`sift_settings`' choice. Evaluation against a world's truth is
    :func:`mapstore.evaluation.geometric.cameras`, after the stage.
    """
    o = options
    matching, camera_model, focal_px, refine_focal = o.matching, o.camera_model, o.focal_px, o.refine_focal
    max_features, max_image_size, first_octave = o.max_features, o.max_image_size, o.first_octave
    refine_distortion, mapper, min_baseline_m, chunk_frames = (o.refine_distortion, o.mapper, o.min_baseline_m,
                                                               o.chunk_frames)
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
    # photo folders (no frame rate: images, not a video) are few frames far apart
    drive_rows = [r for r in store.rows("drives") if r["drive"] in drives]
    photos = all(r["fps"] is None for r in drive_rows)
    sizes = [(r["width"], r["height"]) for r in drive_rows]
    max_image_size = sift_image_size(photos, max_image_size)
    every_turn_frame = small_frames(photos, sizes, max_image_size)
    frames = keyframes(all_frames, min_baseline_m, every_turn_frame=every_turn_frame)
    if len(frames) < MIN_FRAMES:
        raise StageFailed(f"{len(frames)} frames are too few to reconstruct; at least {MIN_FRAMES} are needed")
    lon, lat, hgt = lon_lat_h(frames.geometry)
    frame = LocalFrame(float(np.mean(lon)), float(np.mean(lat)), float(np.mean(hgt)))
    enu = np.column_stack(frame.to_local(lon, lat, hgt))
    octave, n_features = sift_settings(photos, sizes, max_features, first_octave, max_image_size)
    asked = matching
    if matching == "auto":
        matching = ("exhaustive" if len(frames) <= EXHAUSTIVE_PHOTOS else "spatial") if photos else "sequential"
    report = dict(drives=drives, matching=matching, mapper=mapper, frames_ingested=len(all_frames),
                  frames_total=len(frames), min_baseline_m=min_baseline_m,
                  key_frames_in_turns="every frame" if every_turn_frame else f"every {KEY_TURN_DEG:g} degrees",
                  sift_first_octave=octave,
                  sift_max_features=n_features, sift_max_image_size=max_image_size, warnings=[])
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
        # a focal the video's metadata gives (ingest's lens) is where the search would have to get to
        priors = {r["drive"]: (r["focal_px"], r["focal_source"]) for r in drive_rows if r.get("focal_px")}
        report["focal"] = estimate_focals(db, store.root, frames, workdir, focal_px, refine_distortion, progress,
                                          priors=priors)
        timings["focal_s"] = time.perf_counter() - t0
        wide = widen_cameras(db, report["focal"]) if camera_model == "auto" else []
        if wide:
            # a barrel lens seen as a pinhole looks narrower than it is: estimate again, distortion and all
            redo = [d for d in wide if not report["focal"][d].get("given")]
            if redo:
                report["focal"].update(estimate_focals(db, store.root, frames, workdir, focal_px, True, progress,
                                                       drives=redo, priors=priors))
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
        job = MappingJob(db, store.root, mapper, distortion, photos, refine, progress)
        estimated = {d: h for d, h in report["focal"].items() if not h.get("given")}
        checked = refine and mapper == "incremental" and len(ranges) == 1

        def map_fixed(progress=None, db=db):
            return _map_and_register(replace(job, db=db, refine_focal=False, progress=progress), Path(workdir),
                                     frames, enu)

        # an estimated focal is a hypothesis: the model mapped with it fixed is the other one, and the GPS
        # (which the images never saw) judges between them (below). That mapping needs nothing of the refined
        # one, so it runs beside it, on the share of the cores COLMAP's incremental mapper leaves idle, from
        # its own copy of the database (COLMAP opens one for a single mapper at a time).
        fixed = None
        if checked and estimated:
            own = copy_database(db, Path(workdir) / "database_fixed.db")
            fixed = Beside(lambda progress: map_fixed(progress, db=own))
        try:
            try:
                if len(ranges) > 1:
                    rec, others, geo, attempts = map_chunks(job, Path(workdir), frames, enu, ranges, report)
                else:
                    rec, others, geo, attempts = _map_and_register(job, Path(workdir), frames, enu,
                                                                   focal=estimated if refine else None)
                    report["focal_fixed"] = not refine
            except StageFailed as e:
                raise _mapping_failure(e, len(frames), len(all_frames), min_baseline_m, report["focal"]) from None
            if checked:
                doubts = _calibration_warnings(rec, geo, frames, by_name, report["focal"])
                report["warnings"] += doubts
                # the refined mapping alone varies run to run; a given focal is checked only when in doubt
                if doubts or estimated:
                    far = bool(_far_drifts(rec, frames, by_name, report["focal"]))
                    rec, others, geo, attempts = _or_fixed(report, (rec, others, geo, attempts), bool(doubts), far,
                                                           fixed.result if fixed else map_fixed)
        finally:
            if fixed:
                fixed.cancel()   # done by now, unless the refined mapping failed or was interrupted
        kept = rec.num_reg_images()
        others, geo = merge_split(rec, others, frames, enu, geo, report, travel=not photos)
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
        n_off, n_points = drop_off_gps(rec, enu, by_name)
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
                  refine_focal=refine_focal, max_features=n_features, max_image_size=max_image_size,
                  first_octave=octave, refine_distortion=refine_distortion,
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
