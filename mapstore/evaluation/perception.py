"""Segmenter IoU and detector mAP on worlds training never saw.
"""

import json
from pathlib import Path

import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception.datasets import seg_training_data, video_frames
from mapstore.perception.detector import box_iou, load_detector
from mapstore.perception.nets import MODELS_DIR, to_tensor
from mapstore.perception.segmenter import Segmenter
from mapstore.taxonomy import SEG_CLASSES, SEG_SIGN, SIGN_CLASSES


@torch.no_grad()
def eval_segmenter(net, worlds):
    """Per-class IoU (and mean) on the labelled frames of ``worlds``."""
    x, y = seg_training_data(worlds)
    net.eval()
    inter = np.zeros(len(SEG_CLASSES))
    union = np.zeros(len(SEG_CLASSES))
    for i in range(0, len(x), 32):
        pred = net(to_tensor(x[i:i + 32])).argmax(1).numpy()
        gt = y[i:i + 32]
        for c in range(len(SEG_CLASSES)):
            inter[c] += np.sum((pred == c) & (gt == c))
            union[c] += np.sum((pred == c) | (gt == c))
    iou = {c: (float(inter[k] / union[k]) if union[k] else None) for k, c in enumerate(SEG_CLASSES)}
    present = [v for v in iou.values() if v is not None]
    return dict(frames=len(x), iou=iou, mean_iou=float(np.mean(present)))


def average_precision(dets, truths, iou_thr=0.4):
    """VOC-style AP (all-point interpolation) of one class. dets: (frame, score, box); truths: {frame: [box]}."""
    n_true = sum(len(v) for v in truths.values())
    if n_true == 0:
        return None, 0, 0
    used = {k: [False] * len(v) for k, v in truths.items()}
    tp = []
    for f, score, box in sorted(dets, key=lambda d: -d[1]):
        best, bj = 0.0, -1
        for j, t in enumerate(truths.get(f, [])):
            o = box_iou(box, t)
            if o > best:
                best, bj = o, j
        if best >= iou_thr and not used[f][bj]:
            used[f][bj] = True
            tp.append(1)
        else:
            tp.append(0)
    tp = np.array(tp, float)
    if len(tp) == 0:
        return 0.0, 0, n_true
    ctp = np.cumsum(tp)
    recall = ctp / n_true
    precision = ctp / np.arange(1, len(tp) + 1)
    mrec = np.r_[0, recall, 1]
    mpre = np.r_[0, precision, 0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1])), int(ctp[-1]), n_true


def eval_detector(detector, world, day=2, min_box_px=10, every=1, segmenter=None):
    """mAP at IoU 0.4 and per-class recall/precision on a world's day (labelled boxes of truth/boxes_dayN.json).

    Signs whose true box is under ``min_box_px`` high are too far to count (and detections there are ignored).
    """
    world = Path(world)
    boxes = json.loads((world / "truth" / f"boxes_day{day}.json").read_text())
    truth = {}
    for b in boxes:
        if b["box"][3] - b["box"][1] >= min_box_px and b["frame"] % every == 0:
            truth.setdefault(b["sign_class"], {}).setdefault(b["frame"], []).append(b["box"])
    small = {}
    for b in boxes:
        if b["box"][3] - b["box"][1] < min_box_px:
            small.setdefault(b["frame"], []).append(b["box"])
    dets = {}
    n_frames = 0
    for i, img in video_frames(world / f"day{day}" / "video.mp4"):
        n_frames = i + 1
        if i % every == 0:
            prob = segmenter.probabilities([img])[0][SEG_SIGN] if segmenter else None
            for d in detector.detect(img, prob):
                if any(box_iou(d.box, s) > 0.3 for s in small.get(i, [])):
                    continue  # a sign too far to be scored either way
                dets.setdefault(d.sign_class, []).append((i, d.score, d.box))
    per_class = {}
    aps = []
    for cls in SIGN_CLASSES:
        ap, tp, n = average_precision(dets.get(cls, []), {f: list(v) for f, v in truth.get(cls, {}).items()})
        nd = len(dets.get(cls, []))
        if ap is not None:
            aps.append(ap)
        if n or nd:
            per_class[cls] = dict(ap=ap, recall=(tp / n) if n else None, precision=(tp / nd) if nd else None,
                                  true=n, detected=nd)
    return dict(frames=n_frames, mAP=float(np.mean(aps)) if aps else 0.0, iou=0.4, per_class=per_class)


def evaluate(kind, worlds, weights=None, record=False):
    """``mapstore eval detector|segmenter`` on held-out worlds; with ``record`` the figures go into the model card."""
    results = {}
    if kind == "segmenter":
        seg = Segmenter(weights)
        for w in worlds:
            results[str(w)] = eval_segmenter(seg.net, [w])
        path = Path(weights) if weights else MODELS_DIR / "segmenter"
    elif kind == "detector":
        seg = Segmenter() if (MODELS_DIR / "segmenter.safetensors").exists() else None
        det = load_detector(weights)
        for w in worlds:
            results[str(w)] = eval_detector(det, w, day=2 if (Path(w) / "truth" / "boxes_day2.json").exists() else 1,
                                            segmenter=seg)
        path = Path(weights) if weights else MODELS_DIR / "detector"
    else:
        raise BadInput(f"unknown model {kind!r}; evaluate detector or segmenter")
    if record:
        card_path = path.with_suffix(".json")
        card = json.loads(card_path.read_text()) if card_path.exists() else {}
        card["evaluation"] = results
        card_path.write_text(json.dumps(card, indent=1, default=str))
    return results
