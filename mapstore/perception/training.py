"""Training the segmenter and the detector on labelled synthetic worlds (and real crops).
"""

import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from mapstore.errors import BadInput
from mapstore.perception import spotting
from mapstore.perception.datasets import (
    NOT_SIGN,
    crops_from_coco,
    crops_from_mtsd,
    read_camvid,
    read_gtsdb,
    read_gtsrb,
    seg_training_data,
    sign_box_labels,
    video_frame_list,
    video_frames,
)
from mapstore.perception.detector import (
    CROP_PAD,
    SCORE_THRESHOLD,
    SPOT_INFER_WIDTH,
    SPOT_THRESHOLD,
    DetectorNet,
    box_iou,
    crop_box,
    pad_box,
)
from mapstore.perception.nets import (
    CROP,
    MODELS_DIR,
    SEG_INPUT,
    SPOT_STRIDE,
    SPOT_WIDTH,
    SegNet,
    SignNet,
    SpotNet,
    for_inference,
    save_model,
    to_tensor,
)
from mapstore.perception.spotting import scaled, targets
from mapstore.synth.signs import draw_sign
from mapstore.synth.world import synth
from mapstore.synth.writers import boxes_in_sight
from mapstore.taxonomy import BACKGROUND, DET_CLASSES, SEG_CLASSES, SEG_SIGN, SIGN_CLASSES


def _augment_frames(rng, x):
    """Brightness, contrast and colour jitter on a uint8 batch (the days differ in light)."""
    x = x.astype(np.float32)
    gain = rng.uniform(0.7, 1.3, (len(x), 1, 1, 1)) * rng.uniform(0.9, 1.1, (len(x), 1, 1, 3))
    x = x * gain + rng.uniform(-20, 20, (len(x), 1, 1, 1))
    return np.clip(x, 0, 255).astype(np.uint8)


def fit_net(net, x, y, epochs, batch, lr, rng, batch_fn, loss_fn, progress=None):
    """Train ``net`` on arrays (x, y): AdamW with a one-cycle schedule, shuffled minibatches.

    ``batch_fn(xb, yb)`` turns a minibatch into tensors (augmentation goes there), ``loss_fn(out, target)``.
    """
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(len(x) / batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    net.train()
    step = 0
    for _ in range(epochs):
        order = rng.permutation(len(x))
        for i in range(0, len(x), batch):
            b = order[i:i + batch]
            xt, yt = batch_fn(x[b], y[b])
            loss = loss_fn(net(xt), yt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if progress:
                progress("train", step, steps)
    net.eval()
    return net


def cutouts(labels, classes=("pole", "traffic-sign"), min_height=12):
    """The objects of ``classes`` in label maps, for :func:`paste_objects`: a list of (frame index, x, y,
    mask) per connected component of their union at least ``min_height`` pixels tall (a sign stays on its
    pole)."""
    ids = [SEG_CLASSES.index(c) for c in classes]
    out = []
    for k, lab in enumerate(labels):
        n, comp, stats, _ = cv2.connectedComponentsWithStats(np.isin(lab, ids).astype(np.uint8), connectivity=8)
        for c in range(1, n):
            x, y, w, h = stats[c, :4]
            if h >= min_height:
                out.append((k, int(x), int(y), comp[y:y + h, x:x + w] == c))
    return out


def paste_objects(rng, img, lab, frames, labels, objects, count):
    """Copies of ``img`` and ``lab`` with ``count`` objects of other frames (:func:`cutouts`) pasted in at a
    random column, at their own row and size (the same street camera), mirrored half the time.

    Copy-paste augmentation (Ghiasi et al., CVPR 2021): a pole seen in front of only 367 frames' buildings
    and trees is learned with them (the shipped net gives val's pole pixels to building and vegetation)."""
    img, lab = img.copy(), lab.copy()
    fh, fw = lab.shape
    for _ in range(count):
        k, x, y, m = objects[rng.integers(len(objects))]
        h, w = m.shape
        if y + h > fh or w > fw:
            continue
        src_i, src_l = frames[k][y:y + h, x:x + w], labels[k][y:y + h, x:x + w]
        if rng.random() < 0.5:
            src_i, src_l, m = src_i[:, ::-1], src_l[:, ::-1], m[:, ::-1]
        nx = int(rng.integers(0, fw - w + 1))
        img[y:y + h, nx:nx + w][m] = src_i[m]
        lab[y:y + h, nx:nx + w][m] = src_l[m]
    return img, lab


def _real_seg_crops(rng, frames, labels, n, focus=0.0, rare=None, paste=0.0, objects=None):
    """``n`` random crops of real frames at SEG_INPUT's aspect (16:9, scale-jittered), resized to SEG_INPUT
    with labels at half that (255 unlabelled).

    ``focus``: the share of crops centred (with jitter) on a random pixel of a ``rare`` class (a list, per
    frame, of the (row, col) of its pole and sign pixels): they are half a percent of CamVid's pixels, so
    a uniform crop often holds none of them. ``paste``: the share of frames given 1-3 ``objects`` of
    other frames first (:func:`paste_objects`)."""
    W, H = SEG_INPUT
    xs, ys = [], []
    for _ in range(n):
        k = rng.integers(len(frames))
        img, lab = frames[k], labels[k]
        if paste and objects and rng.random() < paste:
            img, lab = paste_objects(rng, img, lab, frames, labels, objects, int(rng.integers(1, 4)))
        fh, fw = img.shape[:2]
        cw = int(min(fw, fh * W / H) * rng.uniform(0.6, 1.0))
        ch = int(cw * H / W)
        x0, y0 = int(rng.integers(0, fw - cw + 1)), int(rng.integers(0, fh - ch + 1))
        if focus and rare is not None and len(rare[k]) and rng.random() < focus:
            r, c = rare[k][rng.integers(len(rare[k]))]
            x0 = int(np.clip(c - cw * rng.uniform(0.25, 0.75), 0, fw - cw))
            y0 = int(np.clip(r - ch * rng.uniform(0.25, 0.75), 0, fh - ch))
        xs.append(cv2.resize(img[y0:y0 + ch, x0:x0 + cw], SEG_INPUT, interpolation=cv2.INTER_AREA))
        ys.append(cv2.resize(lab[y0:y0 + ch, x0:x0 + cw], (W // 2, H // 2), interpolation=cv2.INTER_NEAREST))
    return np.stack(xs), np.stack(ys).astype(np.int64)


def rare_pixels(labels, classes=("pole", "traffic-sign"), per_frame=2000, seed=0):
    """For each label map, up to ``per_frame`` (row, col) pixels of ``classes``, for focused crops."""
    rng = np.random.default_rng(seed)
    ids = [SEG_CLASSES.index(c) for c in classes]
    out = []
    for lab in labels:
        rc = np.argwhere(np.isin(lab, ids))
        out.append(rc[rng.choice(len(rc), per_frame, replace=False)] if len(rc) > per_frame else rc)
    return out


SEG_LOSSES = ("ce", "ce+dice")


def _check_loss(kind):
    if kind not in SEG_LOSSES:
        raise BadInput(f"unknown segmenter loss {kind!r}; use one of: {', '.join(SEG_LOSSES)}")
    return kind


def seg_loss(out, t, weight, kind="ce"):
    """The segmenter's loss: class-weighted cross-entropy (``ce``); ``ce+dice``: plus one minus the soft
    Dice score of each class present in the batch, which weighs a class by its own pixels rather than by
    its share of the image (CamVid val, 40 epochs: mean IoU 0.609 against 0.583, sign and pole no better;
    the hardest quarter of the pixels alone, OHEM, gave 0.332: road was never hard, so never learned).

    Pixels labelled NOT_SIGN (box-labelled frames: any class but sign) add -log(1 - p(sign)), counted
    as one pixel each beside the cross-entropy's."""
    _check_loss(kind)
    not_sign = t == NOT_SIGN
    t = torch.where(not_sign, 255, t)
    valid = t != 255
    ce = F.cross_entropy(out, t, weight=weight, ignore_index=255) if valid.any() else out.sum() * 0
    if not_sign.any():
        logp = torch.log_softmax(out, 1)
        others = torch.cat([logp[:, :SEG_SIGN], logp[:, SEG_SIGN + 1:]], 1)
        ns = -torch.logsumexp(others, 1)[not_sign]
        n_ce, n_ns = int(valid.sum()), len(ns)
        ce = (ce * n_ce + ns.sum()) / (n_ce + n_ns)
    if kind == "ce":
        return ce
    valid = valid.unsqueeze(1)
    prob = torch.softmax(out, 1) * valid
    onehot = F.one_hot(torch.where(t == 255, 0, t), out.shape[1]).permute(0, 3, 1, 2) * valid
    inter, total = (prob * onehot).sum((0, 2, 3)), (prob + onehot).sum((0, 2, 3))
    present = onehot.sum((0, 2, 3)) > 0
    dice = 1 - (2 * inter + 1) / (total + 1)
    return ce + dice[present].mean()


def train_segmenter(worlds, out=None, epochs=12, batch=16, seed=0, progress=None, real=None, real_share=0.6,
                    width=16, weight_power=0.5, loss="ce", focus=0.0, boxes=None, box_share=0.25, paste=0.0):
    """Train the segmenter on labelled synthetic worlds and, with ``real`` = (frames, label maps) such as
    CamVid's, on real crops (``real_share`` of each batch); returns (model, card).

    ``boxes``: real frames with box labels (:func:`sign_box_labels`), ``box_share`` of each batch; the
    synthetic frames fill the rest. ``focus`` and ``paste`` (real frames only): see :func:`_real_seg_crops`.

    An epoch is one pass over the synthetic frames' count of samples, whatever the mix. Classes are weighted
    by (total / count) ** ``weight_power``: poles and signs are a percent of the pixels and the map needs them."""
    _check_loss(loss)   # before the minutes of reading frames, not at the first batch
    if real is not None and boxes is not None and real_share + box_share > 1:
        raise BadInput(f"a batch cannot be {real_share:g} real crops and {box_share:g} box-labelled crops")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y = seg_training_data(worlds)
    counts = np.bincount(y.ravel(), minlength=len(SEG_CLASSES)).astype(np.float64)
    for lab in (real[1] if real is not None else []) + (boxes[1] if boxes is not None else []):
        counts += np.bincount(lab.ravel(), minlength=256)[:len(SEG_CLASSES)]
    weight = torch.tensor(((counts.sum() + 1) / (counts + 1)) ** weight_power, dtype=torch.float32)
    weight = weight / weight.mean()
    # box-labelled frames are labelled only around their signs: every crop of them is centred on one
    sets = [(s, share, f, rare_pixels(s[1]) if f else None, p, cutouts(s[1]) if p else None)
            for s, share, f, p in ((real, real_share, focus, paste), (boxes, box_share, 1.0, 0.0)) if s is not None]

    def batch_fn(xb, yb):
        for (fx, fy), share, f, rare, p, objects in sets:
            n = int(round(share * len(xb)))
            if n:
                rx, ry = _real_seg_crops(rng, fx, fy, n, f, rare, p, objects)
                xb, yb = np.concatenate([xb[:len(xb) - n], rx]), np.concatenate([yb[:len(yb) - n], ry])
        xt, yt = to_tensor(_augment_frames(rng, xb)), torch.from_numpy(yb)
        if rng.random() < 0.5:  # a mirrored street is still a street (sign faces are not mirrored classes here)
            xt, yt = torch.flip(xt, [3]), torch.flip(yt, [2])
        return xt, yt

    net = fit_net(SegNet(width=width), x, y, epochs, batch, 3e-3, rng, batch_fn,
                  lambda out, t: seg_loss(out, t, weight, loss), progress)
    card = dict(model="SegNet", classes=SEG_CLASSES, input_size=SEG_INPUT, width=width,
                output_size=(SEG_INPUT[0] // 2, SEG_INPUT[1] // 2),
                training=dict(worlds=[str(w) for w in worlds], frames=len(x),
                              real_frames=0 if real is None else len(real[0]),
                              real_share=real_share if real is not None else 0, focus=focus,
                              paste=paste if real is not None else 0,
                              box_frames=0 if boxes is None else len(boxes[0]),
                              box_share=box_share if boxes is not None else 0,
                              # at 0 the worlds only set an epoch's length and add to the class counts
                              synthetic_share=round(1 - (real_share if real is not None else 0)
                                                    - (box_share if boxes is not None else 0), 6),
                              epochs=epochs,
                              batch=batch, seed=seed,
                              loss=f"{loss}: class-weighted cross-entropy (weights (total / count) ** {weight_power})"
                                   + (" + soft Dice" if loss == "ce+dice" else ""),
                              optimizer="AdamW + one-cycle 3e-3"))
    if out:
        save_model(net, out, card)
    return net, card


def _warp_sign(rng, cls, size):
    """A sign picture with perspective, blur and lighting, as BGRA of about ``size`` pixels."""
    s = 64
    img = draw_sign(cls, s)
    d = rng.uniform(-0.12, 0.12, (4, 2)) * s
    src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
    M = cv2.getPerspectiveTransform(src, src + d.astype(np.float32))
    img = cv2.warpPerspective(img, M, (s, s), borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.4:
        img = cv2.GaussianBlur(img, (3, 3), rng.uniform(0.3, 1.2))
    rgb = img[..., :3].astype(np.float32) * rng.uniform(0.55, 1.25) + rng.uniform(-25, 25)
    img[..., :3] = np.clip(rgb, 0, 255).astype(np.uint8)
    return img


def composites(rng, backgrounds, n_per_class=120, neg_per_class=1.5):
    """Classifier training crops: signs pasted on background crops, plus background crops (label last)."""
    xs, ys = [], []
    bg_list = list(backgrounds)
    for k, cls in enumerate(SIGN_CLASSES):
        for _ in range(n_per_class):
            bg = bg_list[rng.integers(len(bg_list))]
            size = int(rng.integers(10, 70))
            H, W = bg.shape[:2]
            y, x = int(rng.integers(0, H - size - 1)), int(rng.integers(0, W - size - 1))
            pad = int(size * rng.uniform(0.05, 0.3))
            patch = bg[max(0, y - pad):y + size + pad, max(0, x - pad):x + size + pad].copy()
            sign = _warp_sign(rng, cls, size)
            oy, ox = min(pad, y), min(pad, x)
            a = sign[..., 3:].astype(np.float32) / 255.0
            if rng.random() < 0.15:  # occlusion by a pole or a branch
                c0 = int(rng.integers(0, size))
                a[:, c0:c0 + max(1, size // 6)] = 0
            roi = patch[oy:oy + size, ox:ox + size]
            roi[:] = (sign[..., :3] * a + roi * (1 - a)).astype(np.uint8)
            # the box as the spotter gives it (shifted, resized), with the classifier's context around it
            jitter = rng.uniform(-0.12, 0.12, 4) * size
            box = (ox + jitter[0], oy + jitter[1], ox + size + jitter[2], oy + size + jitter[3])
            xs.append(crop_box(patch, pad_box(box)))
            ys.append(k)
    n_neg = int(neg_per_class * n_per_class * len(SIGN_CLASSES) / 4)
    for _ in range(n_neg):
        bg = bg_list[rng.integers(len(bg_list))]
        H, W = bg.shape[:2]
        size = int(rng.integers(8, 90))
        y, x = int(rng.integers(0, H - size - 1)), int(rng.integers(0, W - size - 1))
        xs.append(crop_box(bg, (x, y, x + size, y + size)))
        ys.append(DET_CLASSES.index(BACKGROUND))
    return np.stack(xs), np.array(ys, np.int64)


def background_frames(worlds, every=7, max_frames=200):
    """Frames of training worlds to paste composites on."""
    out = []
    for w in worlds:
        for day in sorted(Path(w).glob("day*/video.mp4")):
            out += video_frame_list(day, every, max_frames - len(out))
    if not out:
        raise BadInput("no background frames: the training worlds have no videos")
    return out


def spotter_negatives(spot_net, frames, boxes_by_frame):
    """Crops (with the classifier's context) of what ``spot_net`` (an inference copy) finds in ``frames``
    (an iterable, read one at a time) that overlaps no true sign: the classifier's hard negatives."""
    xs = []
    for i, f in enumerate(frames):
        truth = boxes_by_frame.get(i, [])
        for b in spotting.spot(spot_net, f, SPOT_WIDTH, SPOT_THRESHOLD)[0]:
            if all(box_iou(b, t) < 0.2 for t in truth):
                xs.append(crop_box(f, pad_box(b)))
    return xs


def _jittered_crops(rng, img, box, n, jitter=0.12):
    """``n`` crops of one true box as the spotter would give it: shifted and resized by ``jitter``."""
    w, h = box[2] - box[0], box[3] - box[1]
    out = []
    for _ in range(n):
        d = rng.uniform(-jitter, jitter, 4) * np.array([w, h, w, h])
        out.append(crop_box(img, pad_box(tuple(np.asarray(box) + d))))
    return out


def real_training_crops(rng, gtsdb=(), gtsrb=None, copies=4):
    """Classifier crops from real labelled data: GTSDB frames ([(path, [(box, class)])], each box
    ``copies`` times jittered) and GTSRB crops (a folder). Returns (crops, class names)."""
    xs, names = [], []
    for path, boxes in gtsdb:
        if not boxes:
            continue
        img = cv2.imread(str(path))
        for b, c in boxes:
            xs += _jittered_crops(rng, img, b, copies)
            names += [c] * copies
    if gtsrb is not None:
        gx, gn = read_gtsrb(gtsrb)
        xs += list(gx)
        names += gn
    return (np.stack(xs) if xs else np.zeros((0, CROP, CROP, 3), np.uint8)), names


def real_negatives(rng, gtsdb, n_random=4):
    """Background crops of real frames: random boxes of sign sizes that overlap no true sign."""
    xs = []
    for path, boxes in gtsdb:
        img = cv2.imread(str(path))
        H, W = img.shape[:2]
        truth = [b for b, _ in boxes]
        for _ in range(n_random):
            size = float(rng.uniform(12, 120))
            x, y = float(rng.uniform(0, W - size)), float(rng.uniform(0, H - size))
            if all(box_iou((x, y, x + size, y + size), t) < 0.2 for t in truth):
                xs.append(crop_box(img, (x, y, x + size, y + size)))
    return xs


def train_detector(worlds, out=None, epochs=10, batch=128, seed=0, n_per_class=150, extra=None, progress=None,
                   gtsdb=(), gtsrb=None, spot_steps=3000, spotter=None):
    """Train the two-stage detector; returns (DetectorNet, card).

    1. The spotter (a heat map of sign centres) on GTSDB frames ``gtsdb`` ([(path, [(box, class)])]) and
       the synthetic ``worlds``' labelled frames.
    2. The box classifier on synthetic composites, real crops (GTSDB boxes jittered as the spotter gives
       them, the GTSRB folder ``gtsrb``, ``extra`` = (crops, class names) from COCO or MTSD files) and
       negatives: random real background boxes and what the trained spotter wrongly finds.
    ``spotter``: a trained SpotNet to keep (step 1 is skipped).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gtsdb = list(gtsdb)
    spot = spotter or train_spotter(spot_frames(gtsdb, worlds), steps=spot_steps, seed=seed, progress=progress)
    net = DetectorNet()
    net.spot.load_state_dict(spot.state_dict())
    miner = for_inference(spot)   # the spotter alone, to mine its false alarms

    x, y = composites(rng, background_frames(worlds), n_per_class=n_per_class)
    hard = []
    for w in worlds:
        for bp in sorted(Path(w).glob("truth/boxes_day*.json")):
            boxes = boxes_in_sight(bp)   # a hidden sign's box is the facade in front of it: a fair negative
            # every third frame: red cars, facades and shop signs are what the spotter wrongly finds
            day_frames = video_frame_list(Path(w) / bp.stem.split("_")[-1] / "video.mp4", every=3)
            hard += spotter_negatives(miner, day_frames, {j: boxes.get(j * 3, []) for j in range(len(day_frames))})
    real_frames = (cv2.imread(str(p)) for p, _ in gtsdb)
    hard += spotter_negatives(miner, real_frames, {i: [b for b, _ in bx] for i, (_, bx) in enumerate(gtsdb)})
    hard += real_negatives(rng, gtsdb)
    bg = DET_CLASSES.index(BACKGROUND)
    rx, rn = real_training_crops(rng, gtsdb, gtsrb)
    if extra is not None and len(extra[0]):
        rx, rn = np.concatenate([rx, extra[0]]), list(rn) + list(extra[1])
    parts_x = [x] + ([np.stack(hard)] if hard else []) + ([rx] if len(rx) else [])
    parts_y = [y] + ([np.full(len(hard), bg, np.int64)] if hard else []) + \
        ([np.array([DET_CLASSES.index(n) for n in rn], np.int64)] if len(rx) else [])
    x, y = np.concatenate(parts_x), np.concatenate(parts_y)
    cls = fit_net(SignNet(), x, y, epochs, batch, 2e-3, rng,
                  lambda xb, yb: (to_tensor(_augment_frames(rng, xb)), torch.from_numpy(yb)),
                  lambda out, t: F.cross_entropy(out, t, label_smoothing=0.05), progress)
    net.cls.load_state_dict(cls.state_dict())
    net.eval()
    card = dict(model="SpotNet spotter + SignNet classifier", classes=DET_CLASSES, crop=CROP, crop_pad=CROP_PAD,
                threshold=SCORE_THRESHOLD, spotter=dict(width=SPOT_WIDTH, infer_width=SPOT_INFER_WIDTH,
                                                        stride=SPOT_STRIDE,
                                                          steps=spot_steps),
                training=dict(worlds=[str(w) for w in worlds], gtsdb_frames=len(gtsdb),
                              gtsdb_boxes=sum(len(b) for _, b in gtsdb), gtsrb=str(gtsrb) if gtsrb else None,
                              samples=len(x), hard_negatives=len(hard), real_samples=len(rx), epochs=epochs,
                              batch=batch, seed=seed, n_per_class=n_per_class))
    if out:
        save_model(net, out, card)
    return net, card


TRAINING_SEEDS = (101, 102)


def training_worlds(workdir, seeds=TRAINING_SEEDS, length_m=200, progress=None):
    """Synthetic worlds made for training (other seeds than any evaluated world), generated once into workdir."""

    out = []
    for seed in seeds:
        w = Path(workdir) / f"train_seed{seed}"
        if not (w / "world.json").exists():
            synth(w, seed=seed, length_m=length_m, days=2, width=640, height=360, fps=10, labels_every=3,
                  overwrite=True, progress=progress)
        out.append(w)
    return out


def train(kind, workdir, out=None, epochs=None, worlds=None, progress=None, seed=0, coco=(), mtsd=(), gtsdb=None,
          gtsdb_range=(100, 699), gtsrb=None, camvid=None, spot_steps=3000, loss="ce", real_share=0.6, focus=0.0,
          box_share=0.25, paste=0.0):
    """``mapstore train detector|segmenter``: train on training worlds and the real labelled sets given,
    save safetensors + card; returns the card.

    Detector: ``gtsdb`` (a GTSDB-layout folder; frames numbered within ``gtsdb_range``), ``gtsrb`` (a GTSRB
    folder), ``coco`` (COCO files) and ``mtsd`` (MTSD folders) add real frames and crops. Segmenter:
    ``camvid`` (CamVid as SegNet splits it; its ``train`` split) adds real frames, ``real_share`` of each batch;
    ``gtsdb`` (frames in ``gtsdb_range``) adds box-labelled frames (:func:`sign_box_labels`), ``box_share``;
    ``loss``: see :func:`seg_loss`, ``focus`` and ``paste``: see :func:`_real_seg_crops`.
    """
    worlds = [Path(w) for w in worlds] if worlds else training_worlds(workdir, progress=progress)
    out = Path(out) if out else MODELS_DIR / kind
    t0 = time.perf_counter()
    if kind == "segmenter":
        real = read_camvid(camvid, "train") if camvid else None
        boxes = sign_box_labels([f for f in read_gtsdb(gtsdb, *gtsdb_range) if f[1]]) if gtsdb else None
        net, card = train_segmenter(worlds, epochs=epochs or 12, seed=seed, progress=progress, real=real, loss=loss,
                                    real_share=real_share, focus=focus, boxes=boxes, box_share=box_share,
                                    paste=paste)
        card["training"]["camvid"] = str(camvid) if camvid else None
        card["training"]["gtsdb"] = dict(folder=str(gtsdb), frames=list(gtsdb_range)) if gtsdb else None
    elif kind == "detector":
        extra_x, extra_n, skipped = [], [], 0
        for c in coco:
            x, n, k = crops_from_coco(c)
            extra_x.append(x), extra_n.extend(n)
            skipped += k
        for m in mtsd:
            x, n, k = crops_from_mtsd(m)
            extra_x.append(x), extra_n.extend(n)
            skipped += k
        extra = (np.concatenate(extra_x), extra_n) if extra_x else None
        frames = read_gtsdb(gtsdb, *gtsdb_range) if gtsdb else []
        net, card = train_detector(worlds, epochs=epochs or 14, seed=seed, progress=progress, extra=extra,
                                   gtsdb=frames, gtsrb=gtsrb, spot_steps=spot_steps)
        card["training"]["real_skipped_labels"] = skipped
        card["training"]["gtsdb"] = dict(folder=str(gtsdb), frames=list(gtsdb_range)) if gtsdb else None
    else:
        raise BadInput(f"unknown model {kind!r}; train detector or segmenter")
    card["training"]["seconds"] = round(time.perf_counter() - t0, 1)
    card["training"]["threads"] = torch.get_num_threads()
    card["licences"] = DATA_LICENCES
    save_model(net, out, card)
    return card, out


# what each real set allows (their READMEs), written into the cards of models trained on them
DATA_LICENCES = {
    "gtsdb": "GTSDB (Houben et al., IJCNN 2013): free to use for any purpose (its ReadMe.txt)",
    "gtsrb": "GTSRB (Stallkamp et al., IJCNN 2011): the benchmark's training set, as GTSDB",
    "camvid": "CamVid (Brostow et al. 2009), SegNet's split: research use",
    "synthetic": "mapstore synth worlds: the project's own",
}


SPOT_CROP = 256   # training crops of the scaled frames: four crops cost about one frame


def _spot_batch(rng, frames, n, crop=SPOT_CROP, zoom=(0.7, 1.5)):
    """A batch of spotter crops: (images uint8, heat, box, mask); most crops hold a sign (signs are rare)."""
    xs, hs, bs, ms = [], [], [], []
    out = crop // SPOT_STRIDE
    for _ in range(n):
        img, boxes = frames[rng.integers(len(frames))]
        H, W = img.shape[:2]
        z = rng.uniform(*zoom)
        c = crop / z   # the crop's side in the scaled frame
        if len(boxes) and rng.random() < 0.7:
            b = boxes[rng.integers(len(boxes))]
            cx, cy = (b[0] + b[2]) / 2 + rng.uniform(-0.4, 0.4) * c, (b[1] + b[3]) / 2 + rng.uniform(-0.4, 0.4) * c
        else:
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        x0, y0 = cx - c / 2, cy - c / 2
        M = np.float32([[z, 0, -x0 * z], [0, z, -y0 * z]])
        if rng.random() < 0.5:   # a mirrored sign is still a sign to the spotter (it has no classes)
            M = np.float32([[-1, 0, crop], [0, 1, 0]]) @ np.vstack([M, [0, 0, 1]])
        xs.append(cv2.warpAffine(img, M, (crop, crop), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
        tb = []
        for b in boxes:
            p = np.array([[b[0], b[1], 1], [b[2], b[3], 1]]) @ M.T
            tb.append((min(p[:, 0]), min(p[:, 1]), max(p[:, 0]), max(p[:, 1])))
        h, bx, m = targets(tb, out, out)
        hs.append(h), bs.append(bx), ms.append(m)
    return (np.stack(xs), torch.from_numpy(np.stack(hs)), torch.from_numpy(np.stack(bs)),
            torch.from_numpy(np.stack(ms)))


def spot_frames(real=(), worlds=(), every=3, width=SPOT_WIDTH):
    """Spotter training frames, scaled to ``width``: [(image, boxes in scaled pixels)].

    ``real``: [(image path, [(box, class)])] as :func:`datasets.read_gtsdb` gives; ``worlds``:
    synthetic worlds with truth/boxes_dayN.json (every ``every``-th frame).
    """
    out = []
    for path, boxes in real:
        img = cv2.imread(str(path))
        if img is None:
            raise BadInput(f"cannot read training image {path}")
        s, (sx, sy) = scaled(img, width)
        out.append((s, [(b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy) for b, _ in boxes]))
    for w in worlds:
        for bp in sorted(Path(w).glob("truth/boxes_day*.json")):
            by_frame = boxes_in_sight(bp)   # not signs behind a facade or a tree: the spotter would learn walls
            video = Path(w) / bp.stem.split("_")[-1] / "video.mp4"
            for i, img in video_frames(video, every):
                s, (sx, sy) = scaled(img, width)
                out.append((s, [(b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy) for b in by_frame.get(i, [])]))
    if not out:
        raise BadInput("no spotter training frames")
    return out


def train_spotter(frames, steps=3000, batch=16, lr=3e-3, seed=0, progress=None):
    """Train the sign spotter on :func:`spot_frames` crops (AdamW, one-cycle); returns the net."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = SpotNet()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    net.train()
    for step in range(steps):
        x, h, b, m = _spot_batch(rng, frames, batch)
        loss = spotting.loss(net(to_tensor(_augment_frames(rng, x))), h, b, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if progress:
            progress("train spotter", step + 1, steps)
    net.eval()
    return net
