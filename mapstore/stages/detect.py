"""``mapstore detect``: sign detections and segmentation of a drive's frames, as one version.

The probability maps are stored compactly (uint8, a quarter of the
segmenter's input size, zlib-compressed) because build-map averages them over
every image that sees a point: it reads them one frame at a time.
"""

import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2

from mapstore.errors import BadInput
from mapstore.io import frames as frames_mod
from mapstore.perception.detector import Detector, OnnxDetector, load_detector
from mapstore.perception.nets import one_thread_each
from mapstore.perception.segmenter import Segmenter
from mapstore.store.blobs import pack_probs
from mapstore.taxonomy import SEG_CLASSES, SEG_SIGN

# Frames are perceived side by side on this many threads (at most the cores), torch and OpenCV one thread
# each: the small networks use one core better than two (bench/realtime.py), and the colour proposals, the
# image reads and the maps' compression are single-threaded C that releases the GIL.
WORKERS = 2


def run(store, drive, detector=None, segmenter=None, every=1, batch=8, progress=None, fast=False, workers=None):
    """Detect signs and segment every ``every``-th frame of ``drive``; returns the report.

    ``batch`` frames at a time, split among ``workers`` threads (None: WORKERS, at most the cores)."""
    found = perceive(frames_mod.read(store, drive), lambda rel: store.root / rel, drive, detector, segmenter,
                     every=every, batch=batch, progress=progress, fast=fast, workers=workers)
    commit(store, found)
    return found.report


@dataclass
class Perceived:
    """A drive's detections and segmentations, computed and not yet written: the rows of
    ``frame_detections`` and ``frame_segmentations``, the version's ``params`` and its ``report``."""

    params: dict
    det_rows: list
    seg_rows: list
    report: dict


def perceive(frames, image, drive, detector=None, segmenter=None, every=1, batch=8, progress=None, fast=False,
             workers=None):
    """Everything of :func:`run` but the write, on ``frames`` (a drive's rows of the frames layer), reading
    each frame's image from ``image(row's path)``: a Dask worker perceives a drive it has not written yet.
    Returns :class:`Perceived`."""
    frames = frames.iloc[::max(1, every)]
    seg = segmenter if isinstance(segmenter, Segmenter) else Segmenter(segmenter)
    det = detector if isinstance(detector, (Detector, OnnxDetector)) else load_detector(detector, fast=fast)
    model = "default" if detector is None else str(detector)
    det_rows, seg_rows = [], []
    counts = {}
    rows = list(frames.itertuples())
    n = max(1, min(workers or WORKERS, os.cpu_count() or 1, batch))

    def perceive_chunk(chunk):
        """The detection and segmentation rows of a few frames (one worker's share of a batch)."""
        imgs = []
        for r in chunk:
            img = cv2.imread(str(image(r.image)))
            if img is None:
                raise BadInput(f"cannot read frame image {r.image}; ingest the drive again with --replace")
            imgs.append(img)
        dets, segs = [], []
        for r, img, p in zip(chunk, imgs, seg.probabilities(imgs)):
            found = det.detect(img, p[SEG_SIGN])
            support = seg.box_supports(img, p, [d.box for d in found]) or [None] * len(found)
            for d, sup in zip(found, support):
                dets.append(dict(drive=drive, frame_index=int(r.frame_index), image=r.image, sign_class=d.sign_class,
                                 score=d.score, box_x0=d.box[0], box_y0=d.box[1], box_x1=d.box[2], box_y1=d.box[3],
                                 model=model, sign_support=sup))
            segs.append(dict(drive=drive, frame_index=int(r.frame_index), image=r.image,
                             classes=json.dumps(SEG_CLASSES), width=p.shape[2], height=p.shape[1],
                             probs=pack_probs(p)))
        return dets, segs

    with one_thread_each(n), ThreadPoolExecutor(max_workers=n) as pool:
        for i in range(0, len(rows), batch):
            chunk = rows[i:i + batch]
            for dets, segs in pool.map(perceive_chunk, [chunk[k::n] for k in range(n) if chunk[k::n]]):
                det_rows += dets
                seg_rows += segs
            if progress:
                progress("detect", min(i + batch, len(rows)), len(rows))
    det_rows.sort(key=lambda d: d["frame_index"])   # the frames' order, whichever worker had them
    seg_rows.sort(key=lambda d: d["frame_index"])
    for d in det_rows:
        counts[d["sign_class"]] = counts.get(d["sign_class"], 0) + 1
    report = dict(drive=drive, frames=len(rows), detections=len(det_rows), per_class=counts,
                  sign_gate="windowed" if seg.sign_gate else "full frame",
                  classifier_precision="bfloat16" if getattr(det, "bf16", False) else "float32")
    params = dict(drive=drive, every=every, detector=str(detector), segmenter=str(segmenter), fast=fast)
    return Perceived(params, det_rows, seg_rows, report)


def commit(store, found):
    """The :class:`Perceived` drive as one version, replacing the drive's earlier detections."""
    drive = found.params["drive"]
    with store.stage("detect", found.params) as w:
        w.remove_where("frame_detections", "drive = ?", (drive,))
        w.remove_where("frame_segmentations", "drive = ?", (drive,))
        w.add("frame_detections", found.det_rows)
        w.add("frame_segmentations", found.seg_rows)
        w.report = found.report
