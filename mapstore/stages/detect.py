"""``mapstore detect``: sign detections and segmentation of a drive's frames, as one version.

The probability maps are stored compactly (uint8, a quarter of the
segmenter's input size, zlib-compressed) because build-map averages them over
every image that sees a point: it reads them one frame at a time.
"""

import json

import cv2

from mapstore.errors import BadInput
from mapstore.io import frames as frames_mod
from mapstore.perception.detector import Detector, OnnxDetector, load_detector
from mapstore.perception.segmenter import Segmenter
from mapstore.store.blobs import pack_probs
from mapstore.taxonomy import SEG_CLASSES, SEG_SIGN


def run(store, drive, detector=None, segmenter=None, every=1, batch=8, progress=None, fast=False):
    """Detect signs and segment every ``every``-th frame of ``drive``; returns the report."""
    frames = frames_mod.read(store, drive).iloc[::max(1, every)]
    seg = segmenter if isinstance(segmenter, Segmenter) else Segmenter(segmenter)
    det = detector if isinstance(detector, (Detector, OnnxDetector)) else load_detector(detector, fast=fast)
    det_rows, seg_rows = [], []
    counts = {}
    rows = list(frames.itertuples())
    for i in range(0, len(rows), batch):
        chunk = rows[i:i + batch]
        imgs = []
        for r in chunk:
            img = cv2.imread(str(store.root / r.image))
            if img is None:
                raise BadInput(f"cannot read frame image {r.image}; ingest the drive again with --replace")
            imgs.append(img)
        probs = seg.probabilities(imgs)
        for r, img, p in zip(chunk, imgs, probs):
            found = det.detect(img, p[SEG_SIGN])
            support = seg.box_supports(img, p, [d.box for d in found]) or [None] * len(found)
            for d, sup in zip(found, support):
                det_rows.append(dict(drive=drive, frame_index=int(r.frame_index), image=r.image,
                                     sign_class=d.sign_class,
                                     score=d.score, box_x0=d.box[0], box_y0=d.box[1], box_x1=d.box[2],
                                     box_y1=d.box[3], model="default" if detector is None else str(detector),
                                     sign_support=sup))
                counts[d.sign_class] = counts.get(d.sign_class, 0) + 1
            seg_rows.append(dict(drive=drive, frame_index=int(r.frame_index), image=r.image,
                                 classes=json.dumps(SEG_CLASSES), width=p.shape[2], height=p.shape[1],
                                 probs=pack_probs(p)))
        if progress:
            progress("detect", min(i + batch, len(rows)), len(rows))
    report = dict(drive=drive, frames=len(rows), detections=len(det_rows), per_class=counts,
                  sign_gate="windowed" if seg.sign_gate else "full frame",
                  classifier_precision="bfloat16" if getattr(det, "bf16", False) else "float32")
    with store.stage("detect", dict(drive=drive, every=every, detector=str(detector), segmenter=str(segmenter),
                                    fast=fast)) as w:
        w.remove_where("frame_detections", "drive = ?", (drive,))
        w.remove_where("frame_segmentations", "drive = ?", (drive,))
        w.add("frame_detections", det_rows)
        w.add("frame_segmentations", seg_rows)
        w.report = report
    return report
