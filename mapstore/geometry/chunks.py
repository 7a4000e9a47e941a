"""A long drive mapped in overlapping chunks and merged into one model; a split drive's models merged.

COLMAP's incremental mapper slows with the size of its model: each global bundle adjustment and
retriangulation runs over every frame so far, and a long model drifts from the truth. Chunks of 150
frames keep every mapping run the size of a short drive, and each chunk is geo-registered on its own
GPS (the frames it shares with the model so far taking the model's positions), so drift stops at a
chunk's length.

pycolmap 4.2 has no model merger (COLMAP's ``MergeReconstructions`` is not bound), hence :func:`merge`.
All chunks come from one database, so an image, camera or rig id means the same thing in each.
"""

import math
from dataclasses import replace

import numpy as np
import pycolmap

from mapstore.errors import StageFailed
from mapstore.geometry.sfm import (
    ALIGN_M,
    GOOD_SHARE,
    MAPPING_SEEDS,
    georegister_model,
    mapping_models,
    off_fit,
    residuals,
)

# Frames of one chunk, and the share of them consecutive chunks share at least: a mapping run the size
# of a 200 m drive at 5 frames/s, chosen against 100, 250 and 350 on a 1 km street (bench/reconstruct.py):
# the smallest camera error, and the smallest 90th percentile.
CHUNK_FRAMES = 150
OVERLAP_SHARE = 0.2
MIN_CHUNK_FRAMES = 50
# A drive of up to this many chunks maps in one run: a loop's headings average out the camera's mount
# pitch, which a chunk must take from its GPS heights; beyond it one run grows slower a frame.
ONE_RUN_CHUNKS = 3


def chunk_ranges(n, size=CHUNK_FRAMES, overlap=None):
    """[start, stop) index ranges over ``n`` frames: one range up to ONE_RUN_CHUNKS chunks (or ``size`` 0),
    else evenly spread chunks of ``size`` frames, consecutive ones sharing at least ``overlap`` (a fifth
    of a chunk by default)."""
    if size <= 0 or n <= ONE_RUN_CHUNKS * size:
        return [(0, n)]
    overlap = int(size * OVERLAP_SHARE) if overlap is None else overlap
    if not 0 < overlap < size:
        raise ValueError("the overlap must be between 0 and the chunk size")
    k = math.ceil((n - overlap) / (size - overlap))
    starts = np.linspace(0, n - size, k).round().astype(int)
    return [(int(s), int(s) + size) for s in starts]


def merge(dst, src):
    """Add ``src``'s registered images that ``dst`` lacks, and its 3D points, to ``dst`` (both already in
    one coordinate frame). A ``src`` point observed by a keypoint that already has a point in ``dst``
    (the chunks' shared frames) is merged with that point. Returns the number of images added."""
    for rig_id, rig in src.rigs.items():
        if not dst.exists_rig(rig_id):
            dst.add_rig(rig)
    for cam_id, cam in src.cameras.items():
        if not dst.exists_camera(cam_id):
            dst.add_camera(cam)
    added = 0
    for frame_id in src.reg_frame_ids():
        if dst.exists_frame(frame_id):
            continue
        fr = src.frame(frame_id)
        new = pycolmap.Frame(frame_id=frame_id, rig_id=fr.rig_id, rig_from_world=fr.rig_from_world)
        for data_id in fr.data_ids:
            new.add_data_id(data_id)
        dst.add_frame(new)
        for image_id in fr.image_ids:
            im = src.image(image_id.id)
            keypoints = np.array([p.xy for p in im.points2D], float).reshape(-1, 2)
            copy = pycolmap.Image(name=im.name, keypoints=keypoints, camera_id=im.camera_id, image_id=im.image_id)
            copy.frame_id = frame_id
            dst.add_image(copy)
            added += 1
        dst.register_frame(frame_id)
    for p in src.points3D.values():
        free, joined = [], set()
        for el in p.track.elements:
            if not dst.exists_image(el.image_id):
                continue
            p2 = dst.image(el.image_id).point2D(el.point2D_idx)
            if p2.has_point3D():
                joined.add(p2.point3D_id)
            else:
                free.append(el)
        if not free:
            continue   # every observation is in dst already: dst's point stands
        track = pycolmap.Track()
        track.add_elements(free)
        pid = dst.add_point3D(p.xyz, track, p.color)
        for other in joined:
            if dst.exists_point3D(other) and other != pid:
                pid = dst.merge_points3D(pid, other)
    return added


# The smallest part of a split chunk that is geo-registered and merged: 20 frames are about 30 m of
# street, enough for the GPS to fix its scale; smaller parts are left out (and counted).
MIN_PART_FRAMES = 20


def seam_targets(rec, fr, enu):
    """GPS positions of chunk frames ``fr``, those already in ``rec`` taking its positions; and which."""
    targets = enu.copy()
    seam = np.zeros(len(fr), bool)
    for i, name in enumerate(fr["image"]):
        im = rec.find_image_with_name(name) if rec is not None else None
        if im is not None and im.has_pose:
            targets[i] = im.projection_center()
            seam[i] = True
    return targets, seam


def map_chunks(job, workdir, frames, enu, ranges, report):
    """Map frames ``ranges`` (overlapping chunks of one drive) one by one and merge them into one model.

    Every chunk keeps the drive's focal as estimated (or given) fixed: one camera for the merged model,
    and no chunk's forward motion can pull it. Every sane part of a chunk from MIN_PART_FRAMES frames (a
    chunk the mapper splits gives two) is geo-registered on its GPS, tilted by its heights too (a chunk
    drives one way: its camera's mount pitch is a slope), its frames already in the model taking the
    model's positions, each once: seams follow the model, drift ends at a chunk. A chunk is mapped again
    with the next seed while its parts hold under GOOD_SHARE of its frames; a part the GPS cannot align is
    left out, with a warning. Returns what reconstruct's ``_map_and_register`` does, the georegistration
    figures over the merged model;
    ``report["chunks"]`` gets one row a chunk."""
    rec, first_geo, chunks, left = None, None, [], []
    chunk_job = replace(job, mapper="incremental", refine_distortion=False, refine_focal=False)
    for k, (a, b) in enumerate(ranges):
        fr = frames.iloc[a:b].reset_index(drop=True)
        by_name = {n: i for i, n in enumerate(fr["image"])}
        best = None
        for seed in MAPPING_SEEDS:
            try:
                parts = mapping_models(chunk_job, workdir / f"chunk{k}_{seed}", len(fr), seed=seed,
                                       names=list(fr["image"]))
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
                targets, seam = seam_targets(rec, fr, enu[a:b])
                rows = [by_name[im.name] for im in imgs]
                try:
                    T, g = georegister_model(part, imgs, targets[rows], tilt=True)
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
        inliers=int((res < ALIGN_M).sum()), scale=first_geo[1]["scale"], **residuals(imgs, gps)))
    retried = [f"chunk {k + 1}: seed {c['seed']} kept, {c['registered']}/{c['frames'][1] - c['frames'][0] + 1} frames"
               for k, c in enumerate(chunks) if c["seed"]]
    if retried:
        report["warnings"].append("chunks were mapped again with other seeds: " + "; ".join(retried))
    return rec, [], geo, []


def merge_split(rec, others, frames, enu, geo, report, travel=True):
    """The other models of a split drive (``others`` from :func:`map_largest`), each geo-registered on its own GPS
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
            georegister_model(part, imgs, enu[[by_name[im.name] for im in imgs]], travel=travel)
        except StageFailed:
            left.append(n)
            continue
        merged.append(merge(rec, part))
    if merged:
        imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
        geo = (geo[0], dict(geo[1], method=geo[1]["method"] + f"; {len(merged)} more model(s) of a split drive the "
                                                              "same way on their own GPS, merged",
                            **residuals(imgs, enu[[by_name[im.name] for im in imgs]])))
        report["split_models_merged"] = merged
    return left, geo


def drop_off_gps(rec, enu, by_name):
    """Take the frames that sit off the fit to their GPS out of the model, with every 3D point they saw.

    A stretch the mapper placed wrong carries into every layer: the sign points its frames triangulated
    would make false signs metres from any sign. Returns (frames, points) taken out."""
    imgs = [im for im in rec.images.values() if im.has_pose and im.name in by_name]
    if len(imgs) < 3:
        return 0, 0
    centres = np.array([im.projection_center() for im in imgs])
    gps = enu[[by_name[im.name] for im in imgs]]
    off = off_fit(np.linalg.norm(centres[:, :2] - gps[:, :2], axis=1))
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
