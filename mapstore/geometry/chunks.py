"""A long drive mapped in overlapping chunks and merged into one model (issue 15 part 4, issue 17 goal 4).

COLMAP's incremental mapper slows with the size of its model: each global bundle adjustment and
retriangulation runs over every frame so far, so a 1 km drive took 2.8x the time a frame of a 300 m
one did, and drifted 11 m from the truth over its length. Chunks of 150 frames keep every mapping run
the size of a short drive, and each chunk is geo-registered on its own GPS (the frames it
shares with the model so far taking the model's positions), so drift stops at a chunk's length.

pycolmap 4.2 has no model merger (COLMAP's ``MergeReconstructions`` is not bound), hence :func:`merge`.
All chunks come from one database, so an image, camera or rig id means the same thing in each.
"""

import math

import numpy as np
import pycolmap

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
