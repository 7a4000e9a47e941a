"""Segmenter IoU and detector mAP on worlds training never saw.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception.datasets import read_camvid, read_coco_frames, read_gtsdb, seg_training_data, video_frames
from mapstore.perception.detector import box_iou, load_detector, weights_path
from mapstore.perception.nets import MODELS_DIR, read_card, to_tensor, weights_file
from mapstore.perception.segmenter import Segmenter, box_support
from mapstore.perception.segmenter import weights_path as seg_weights_path
from mapstore.perception.tracking import MIN_BOX_SUPPORT
from mapstore.synth.writers import boxes_in_sight, in_sight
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


def _true_positives(dets, truths, iou_thr):
    """Whether each detection, best score first, matches a true box not matched before (VOC's rule)."""
    used = {k: [False] * len(v) for k, v in truths.items()}
    tp = []
    for f, _, box in sorted(dets, key=lambda d: -d[1]):
        ious = [box_iou(box, t) for t in truths.get(f, [])]
        j = int(np.argmax(ious)) if ious else -1
        hit = j >= 0 and ious[j] >= iou_thr and not used[f][j]
        if hit:
            used[f][j] = True
        tp.append(hit)
    return tp


def average_precision(dets, truths, iou_thr=0.4):
    """VOC-style AP (all-point interpolation) of one class. dets: (frame, score, box); truths: {frame: [box]}."""
    n_true = sum(len(v) for v in truths.values())
    if n_true == 0:
        return None, 0, 0
    tp = _true_positives(dets, truths, iou_thr)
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

    Signs whose true box is under ``min_box_px`` high are too far to count, and signs mostly hidden behind
    something nearer (the box's ``visible``) cannot be seen: neither is scored, and detections there are ignored.
    A sign wholly hidden (``visible`` 0) shows only what stands in front of it: a detection there is false.
    """
    world = Path(world)
    boxes = json.loads((world / "truth" / f"boxes_day{day}.json").read_text())
    truth = {}
    small = {}
    for b in boxes:
        if b.get("visible", 1.0) <= 0:
            continue
        if b["box"][3] - b["box"][1] < min_box_px or not in_sight(b):
            small.setdefault(b["frame"], []).append(b["box"])
        elif b["frame"] % every == 0:
            truth.setdefault(b["sign_class"], {}).setdefault(b["frame"], []).append(b["box"])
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


def evaluate(kind, worlds, weights=None, record=False, gtsdb=None, gtsdb_frames=(700, 799), coco=None, images=None,
             plot=None, camvid=None, split="val", calibrate_gate=None, detector=None):
    """``mapstore eval detector|segmenter`` on held-out synthetic worlds and real labelled frames (GTSDB,
    COCO, CamVid); ``gtsdb_frames`` is the (first, last) GTSDB frame number; with ``record`` the figures go
    into the model card, with ``plot`` a precision-recall PNG. ``calibrate_gate`` (first, last): the
    segmenter's windowed sign gate chosen on those GTSDB frames (or, a path, on that synthetic world's day 1)
    and written into its card first. ``detector``: the weights whose classifier joins the segmenter's sign
    gate on GTSDB (the default's)."""
    results = {}
    if kind == "segmenter":
        seg = Segmenter(weights)
        if calibrate_gate:
            where, cal = _calibrate(seg, calibrate_gate, worlds, gtsdb, gtsdb_frames)
            _update_card(seg_weights_path(weights), sign_gate=cal)
            seg = Segmenter(weights)
            results[f"sign gate calibration, {where}"] = cal
        for w in worlds:
            results[str(w)] = eval_segmenter(seg.net, [w])
        if camvid:
            x, y = read_camvid(camvid, split)
            results[f"camvid {split}"] = eval_segmenter_frames(seg, x, y)
        if gtsdb:
            a, b = gtsdb_frames
            results[f"sign gate, gtsdb {a}-{b}"] = eval_sign_gate(seg, read_gtsdb(gtsdb, a, b),
                                                                  detector=load_detector(detector))
        path = seg_weights_path(weights)
    elif kind == "detector":
        seg = Segmenter() if (MODELS_DIR / "segmenter.safetensors").exists() else None
        det = load_detector(weights)
        for w in worlds:
            results[str(w)] = eval_detector(det, w, day=2 if (Path(w) / "truth" / "boxes_day2.json").exists() else 1,
                                            segmenter=seg)
        if gtsdb:
            a, b = gtsdb_frames
            results[f"gtsdb {a}-{b}"] = eval_detector_frames(det, read_gtsdb(gtsdb, a, b))
        if coco:
            results[f"coco {Path(coco).name}"] = eval_detector_frames(det, read_coco_frames(coco, images))
        real = {k: v for k, v in results.items() if "ap_any" in v}
        if plot and real:
            plot_pr(real, plot)
        path = weights_path(weights)
    else:
        raise BadInput(f"unknown model {kind!r}; evaluate detector or segmenter")
    if record:
        _record(path, results, keep=False)
    return results


def world_sign_frames(world, day=1, every=3, min_px=10):
    """Every ``every``-th frame of a synthetic world's day that shows a sign, with its true boxes in sight
    and at least ``min_px`` high: [(frame, [(box, None)])], as the GTSDB reader gives (frames as arrays)."""
    world = Path(world)
    path = world / "truth" / f"boxes_day{day}.json"
    if not path.exists():
        raise BadInput(f"{world} has no truth/boxes_day{day}.json: give a world that mapstore synth wrote")
    by = {f: [(tuple(b), None) for b in boxes if b[3] - b[1] >= min_px]   # the gate needs no class
          for f, boxes in boxes_in_sight(path).items() if f % every == 0}
    return [(img, by[i]) for i, img in video_frames(world / f"day{day}" / "video.mp4") if by.get(i)]


def _gate_boxes(segmenter, frames, seed=0):
    """Each frame of ``frames`` ([(image path or array, [(box, class)])]) with its class probabilities, its
    true boxes, and for each a box of the same size at a random place touching no true box (if one is found)."""
    rng = np.random.default_rng(seed)
    for path, boxes in frames:
        img = path if isinstance(path, np.ndarray) else cv2.imread(str(path))
        if img is None:
            raise BadInput(f"cannot read {path}")
        H, W = img.shape[:2]
        free = []
        for b, _ in boxes:
            bw, bh = b[2] - b[0], b[3] - b[1]
            for _ in range(20):   # a place of the frame with no sign, if one is found
                x0, y0 = rng.uniform(0, W - bw), rng.uniform(0, H - bh)
                nb = (x0, y0, x0 + bw, y0 + bh)
                if max(box_iou(nb, t) for t, _ in boxes) == 0:
                    free.append(nb)
                    break
        yield img, segmenter.probabilities([img])[0], [b for b, _ in boxes], free


def _full_supports(p, boxes, W, H):
    """(build-map's rule, observe's rule) of each box in the whole frame's map ``p``."""
    masks = (p.argmax(0) == SEG_SIGN, p[SEG_SIGN] > 0.5)
    return [[box_support(m, b, W, H) for m in masks] for b in boxes]


def eval_sign_gate(segmenter, frames, widths=(30, 50, 80), seed=0, detector=None):
    """How the sign gate of build-map and observe treats real boxed signs ([(image path, [(box, class)])]).

    The gate keeps a detection track when its boxes are at least MIN_BOX_SUPPORT sign by the segmenter
    (build-map: cells whose likeliest class is sign; observe: cells of p(sign) over 0.5; a segmenter with a
    calibrated windowed gate: the larger of the first and the box's share in its own window, for both).
    Returns the share of true boxes each rule accepts, by box width in the frame's pixels, and the share of
    boxes of the same size at a random place of the same frame, touching no true box, that it accepts
    (false acceptances).

    With a ``detector``, ``accepted_with_classifier`` is the gate as the pipeline applies it: a box reaches
    the segmenter only as a detection, so it must also hold the least sign probability a detection can have
    by the detector's classifier (:attr:`Detector.least_sign_probability`), and the segmenter's rule
    (windowed where calibrated) must accept it.
    """
    gate = getattr(segmenter, "sign_gate", None)
    true, false, width = [], [], []
    for img, p, boxes, free in _gate_boxes(segmenter, frames, seed):
        H, W = img.shape[:2]
        rows = _full_supports(p, boxes + free, W, H)
        if gate:
            for r, s in zip(rows, segmenter.box_supports(img, p, boxes + free)):
                r.append(s)
        if detector is not None:
            # the segmenter's support (windowed where calibrated, else build-map's) where the classifier says
            # sign, none where it says background
            least, own = detector.least_sign_probability, 2 if gate else 0
            for r, q in zip(rows, detector.sign_probability(img, boxes + free)):
                r.append(r[own] if q >= least else 0.0)
        true += rows[:len(boxes)]
        false += rows[len(boxes):]
        width += [b[2] - b[0] for b in boxes]
    true, false, width = np.array(true) >= MIN_BOX_SUPPORT, np.array(false) >= MIN_BOX_SUPPORT, np.array(width)
    if not len(true):
        raise BadInput("no boxed sign in these frames to test the sign gate on")
    rules = dict(accepted=0, accepted_observe=1, **({"accepted_windowed": 2} if gate else {}))
    if detector is not None:
        rules["accepted_with_classifier"] = len(rules)
    edges = (0,) + tuple(widths) + (np.inf,)
    by_width = {}
    for a, b in zip(edges[:-1], edges[1:]):
        m = (width >= a) & (width < b)
        by_width[f"{a}-{b:g} px" if np.isfinite(b) else f"{a}+ px"] = dict(
            boxes=int(m.sum()), **{k: float(true[m, i].mean()) if m.any() else None for k, i in rules.items()})
    out = dict(frames=len(frames), boxes=len(true), gate=MIN_BOX_SUPPORT, false_boxes=len(false), by_width=by_width,
               windowed_gate=dict(gate) if gate else None)
    if detector is not None:
        out["classifier_least_sign_probability"] = detector.least_sign_probability
    for k, i in rules.items():
        out[k] = float(true[:, i].mean())
        out["false_" + k] = float(false[:, i].mean()) if len(false) else None
    return out


def calibrate_sign_gate(segmenter, frames, factors=(3, 6, 9), min_shares=(0.18, 0.24, 0.3, 0.36), seed=0):
    """Choose the windowed sign gate's window on boxed signs (real frames, or a synthetic world's): of each
    (factor, min share) the share of true boxes its gate accepts less the share of sign-free boxes it
    accepts (Youden's J), the best kept.

    The frames must be ones that neither the segmenter nor the evaluation reported afterwards uses (the
    `real` card: GTSDB 100-699, which no segmenter trained on, measured on 700-799)."""
    grid = [(f, m) for f in factors for m in min_shares]
    tp, fp = np.zeros(len(grid)), np.zeros(len(grid))
    n_true = n_false = 0
    for img, p, boxes, free in _gate_boxes(segmenter, frames, seed):
        H, W = img.shape[:2]
        full = np.array([r[0] for r in _full_supports(p, boxes + free, W, H)])
        for k, (f, m) in enumerate(grid):
            acc = np.maximum(full, segmenter.window_supports(img, boxes + free, f, m)) >= MIN_BOX_SUPPORT
            tp[k] += acc[:len(boxes)].sum()
            fp[k] += acc[len(boxes):].sum()
        n_true, n_false = n_true + len(boxes), n_false + len(free)
    if not n_true or not n_false:
        raise BadInput("no boxed sign (or no sign-free place) in these frames to calibrate the sign gate on")
    j = tp / n_true - fp / n_false
    best = int(np.argmax(j))
    return dict(window_factor=grid[best][0], window_min_share=grid[best][1], rule="max(whole frame, window) >= "
                f"{MIN_BOX_SUPPORT}", chosen_by="Youden's J on true and sign-free boxes", boxes=n_true,
                accepted=float(tp[best] / n_true), false_accepted=float(fp[best] / n_false),
                grid=[dict(window_factor=f, window_min_share=m, accepted=float(t / n_true),
                           false_accepted=float(q / n_false)) for (f, m), t, q in zip(grid, tp, fp)])


def _calibrate(seg, calibrate_gate, worlds, gtsdb, gtsdb_frames):
    """(where, the chosen gate) of ``--calibrate-gate``: GTSDB frames (first, last) or a synthetic world's
    folder, refused where the same command then measures the gate."""
    if isinstance(calibrate_gate, (str, Path)):
        if any(Path(w).resolve() == Path(calibrate_gate).resolve() for w in worlds):
            raise BadInput(f"the gate would be measured on the world it was chosen on: {calibrate_gate} is "
                           f"also one of the WORLDS")
        frames, where = world_sign_frames(calibrate_gate), f"world {Path(calibrate_gate).name} day 1"
    else:
        if not gtsdb:
            raise BadInput("--calibrate-gate A-B chooses the gate on GTSDB frames: give --gtsdb DIR")
        a, b = calibrate_gate
        if a <= gtsdb_frames[1] and gtsdb_frames[0] <= b:
            raise BadInput(f"the gate would be measured on frames it was chosen on: --calibrate-gate "
                           f"{a}-{b} overlaps --gtsdb-frames {gtsdb_frames[0]}-{gtsdb_frames[1]}")
        frames, where = read_gtsdb(gtsdb, a, b), f"gtsdb {a}-{b}"
    return where, dict(calibrate_sign_gate(seg, frames), chosen_on=where)


def _update_card(weights, **fields):
    """Set ``fields`` in the JSON card of ``weights`` (made if missing), the rest of it kept."""
    card_path = weights_file(weights, ".json")
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    card.update(fields)
    card_path.write_text(json.dumps(card, indent=1, default=str))


def _record(weights, results, keep=True):
    """Write ``results`` (less their plot points) into the card of ``weights``; ``keep``: beside the
    figures the card already holds."""
    new = {k: {kk: vv for kk, vv in v.items() if kk != "curve"} for k, v in results.items()}
    old = read_card(weights).get("evaluation", {}) if keep else {}
    _update_card(weights, evaluation={**old, **new})


def eval_detector_frames(detector, frames, iou_thr=0.5, min_class_boxes=5):
    """AP on real labelled frames ([(image path, [(box, map class)])], as the GTSDB and COCO readers give).

    Returns class-agnostic AP and recall, the spotter's proposal recall (the boxes it offers the classifier,
    after the box refiner where the weights have one: where the loss is), per-class AP, and mAP over the
    classes with at least ``min_class_boxes`` true boxes; ``curve`` holds the class-agnostic
    precision-recall points for a plot.
    """
    dets_any, dets_cls, truth_any, truth_cls = [], {}, {}, {}
    proposed = n_true = 0
    for i, (path, boxes) in enumerate(frames):
        img = cv2.imread(str(path))
        if img is None:
            raise BadInput(f"cannot read {path}")
        truth_any[i] = [b for b, _ in boxes]
        for b, c in boxes:
            truth_cls.setdefault(c, {}).setdefault(i, []).append(b)
        if getattr(detector, "two_stage", False):
            spots = detector.candidates(img)[0]
            n_true += len(boxes)
            proposed += sum(max([box_iou(b, s) for s in spots] or [0]) >= iou_thr for b, _ in boxes)
        for d in detector.detect(img):
            dets_any.append((i, d.score, d.box))
            dets_cls.setdefault(d.sign_class, []).append((i, d.score, d.box))
    ap, tp, n = average_precision(dets_any, truth_any, iou_thr)
    per_class = {}
    for c, t in sorted(truth_cls.items()):
        cap, ctp, cn = average_precision(dets_cls.get(c, []), t, iou_thr)
        per_class[c] = dict(ap=cap, recall=ctp / cn if cn else None, true=cn, detected=len(dets_cls.get(c, [])))
    counted = [v["ap"] for v in per_class.values() if v["true"] >= min_class_boxes]
    return dict(frames=len(frames), iou=iou_thr, boxes=n, ap_any=ap, recall_any=tp / n if n else None,
                proposal_recall=proposed / n_true if n_true else None, mAP=float(np.mean(counted)) if counted else None,
                mAP_classes=len(counted), min_class_boxes=min_class_boxes, per_class=per_class,
                curve=pr_curve(dets_any, truth_any, iou_thr))


def pr_curve(dets, truths, iou_thr):
    """(recall, precision) points of detections ranked by score, for a plot."""
    n_true = sum(len(v) for v in truths.values())
    tp = _true_positives(dets, truths, iou_thr)
    c = np.cumsum(tp)
    return [(float(r), float(p)) for r, p in zip(c / max(n_true, 1), c / np.arange(1, len(tp) + 1))]


def plot_pr(results, out):
    """A precision-recall PNG of :func:`eval_detector_frames` results ({label: result})."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    for label, r in results.items():
        if r["curve"]:
            rec, pre = zip(*r["curve"])
            ax.plot(rec, pre, label=f"{label} (AP {r['ap_any']:.2f})")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title=f"signs, any class, IoU {next(iter(results.values()))['iou']}")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


@torch.no_grad()
def eval_segmenter_frames(segmenter, frames, labels):
    """Per-class IoU (and mean over the classes present) on real frames with label maps (255 ignored),
    scored at the label maps' own resolution: the segmenter's output is scaled up to it."""
    from torch.nn import functional as F

    inter = np.zeros(len(SEG_CLASSES))
    union = np.zeros(len(SEG_CLASSES))
    for f, y in zip(frames, labels):
        prob = torch.from_numpy(segmenter.probabilities([f], keep_aspect=True))
        pred = F.interpolate(prob, size=y.shape, mode="bilinear", align_corners=False).argmax(1)[0].numpy()
        valid = y != 255
        for c in range(len(SEG_CLASSES)):
            p, g = (pred == c) & valid, (y == c) & valid
            inter[c] += np.sum(p & g)
            union[c] += np.sum(p | g)
    iou = {c: (float(inter[k] / union[k]) if union[k] else None) for k, c in enumerate(SEG_CLASSES)}
    present = [v for v in iou.values() if v is not None]
    return dict(frames=len(frames), iou=iou, mean_iou=float(np.mean(present)))


def held_out(kind, weights, gtsdb=None, gtsdb_range=(100, 699), camvid=None):
    """The figures of freshly trained weights on the real frames their training did not see (GTSDB frames
    outside the training range, CamVid's val split), written into the model's card; returns them."""
    res = {}
    held = [f for f in read_gtsdb(gtsdb) if f[0].stem.isdigit()
            and not gtsdb_range[0] <= int(f[0].stem) <= gtsdb_range[1]] if gtsdb else []
    span = f"({held[0][0].stem}-{held[-1][0].stem})" if held else ""
    if kind == "detector" and held:
        res[f"gtsdb held out {span}"] = eval_detector_frames(load_detector(weights), held)
    if kind == "segmenter":
        seg = Segmenter(weights)
        if camvid and (Path(camvid) / "val").is_dir():
            res["camvid val"] = eval_segmenter_frames(seg, *read_camvid(camvid, "val"))
        if held:
            res[f"sign gate, gtsdb held out {span}"] = eval_sign_gate(seg, held, detector=load_detector())
    _record(weights, res)
    return res
