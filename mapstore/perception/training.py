"""Training the segmenter and the detector on labelled synthetic worlds (and real crops).
"""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from mapstore.errors import BadInput
from mapstore.perception.datasets import crops_from_coco, crops_from_mtsd, seg_training_data, video_frame_list
from mapstore.perception.detector import SCORE_THRESHOLD, box_iou, crop_box, propose
from mapstore.perception.nets import CROP, MODELS_DIR, SEG_INPUT, SegNet, SignNet, save_model, to_tensor
from mapstore.synth.signs import draw_sign
from mapstore.synth.world import synth
from mapstore.taxonomy import DET_CLASSES, SEG_CLASSES, SIGN_CLASSES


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


def train_segmenter(worlds, out=None, epochs=12, batch=16, seed=0, progress=None):
    """Train the segmenter on labelled synthetic worlds; returns (model, card)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y = seg_training_data(worlds)
    freq = np.bincount(y.ravel(), minlength=len(SEG_CLASSES)).astype(np.float64) + 1
    weight = torch.tensor((freq.sum() / freq) ** 0.5, dtype=torch.float32)
    weight = weight / weight.mean()

    def batch_fn(xb, yb):
        xt, yt = to_tensor(_augment_frames(rng, xb)), torch.from_numpy(yb)
        if rng.random() < 0.5:  # a mirrored street is still a street (sign faces are not mirrored classes here)
            xt, yt = torch.flip(xt, [3]), torch.flip(yt, [2])
        return xt, yt

    net = fit_net(SegNet(), x, y, epochs, batch, 3e-3, rng, batch_fn, lambda out, t: F.cross_entropy(out, t, weight=weight),
               progress)
    card = dict(model="SegNet", classes=SEG_CLASSES, input_size=SEG_INPUT, output_size=(SEG_INPUT[0] // 2, SEG_INPUT[1] // 2),
                training=dict(worlds=[str(w) for w in worlds], frames=len(x), epochs=epochs, batch=batch, seed=seed,
                              loss="class-weighted cross-entropy", optimizer="AdamW + one-cycle 3e-3"))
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
            jitter = rng.uniform(-0.08, 0.08, 4) * size
            box = (ox + jitter[0], oy + jitter[1], ox + size + jitter[2], oy + size + jitter[3])
            xs.append(crop_box(patch, box))
            ys.append(k)
    n_neg = int(neg_per_class * n_per_class * len(SIGN_CLASSES) / 4)
    for _ in range(n_neg):
        bg = bg_list[rng.integers(len(bg_list))]
        H, W = bg.shape[:2]
        size = int(rng.integers(8, 90))
        y, x = int(rng.integers(0, H - size - 1)), int(rng.integers(0, W - size - 1))
        xs.append(crop_box(bg, (x, y, x + size, y + size)))
        ys.append(len(SIGN_CLASSES))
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


def proposal_negatives(frames, boxes_by_frame):
    """Crops of colour proposals that overlap no true sign: the detector's hard negatives."""
    xs = []
    for i, f in enumerate(frames):
        truth = boxes_by_frame.get(i, [])
        for b in propose(f):
            if all(box_iou(b, t) < 0.2 for t in truth):
                xs.append(crop_box(f, b))
    return xs


def train_detector(worlds, out=None, epochs=10, batch=128, seed=0, n_per_class=150, extra=None, progress=None):
    """Train the sign classifier on synthetic composites (and optional real crops); returns (model, card).

    ``extra`` is (crops uint8 (N, 32, 32, 3), class names) from real annotated data (COCO or MTSD).
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    frames = background_frames(worlds)
    # backgrounds for pasting: frames with signs blurred away would be ideal; signs are small and rare
    x, y = composites(rng, frames, n_per_class=n_per_class)
    hard = []
    for w in worlds:
        for bp in sorted(Path(w).glob("truth/boxes_day*.json")):
            boxes = {}
            for b in json.loads(bp.read_text()):
                boxes.setdefault(b["frame"], []).append(b["box"])
            # every third frame: red cars, facades and shop signs are what the proposals wrongly find
            day_frames = video_frame_list(Path(w) / bp.stem.split("_")[-1] / "video.mp4", every=3)
            hard += proposal_negatives(day_frames, {j: boxes.get(j * 3, []) for j in range(len(day_frames))})
    if hard:
        x = np.concatenate([x, np.stack(hard)])
        y = np.concatenate([y, np.full(len(hard), len(SIGN_CLASSES), np.int64)])
    if extra is not None and len(extra[0]):
        ex, names = extra
        ey = np.array([DET_CLASSES.index(n) for n in names], np.int64)
        x, y = np.concatenate([x, ex]), np.concatenate([y, ey])
    net = fit_net(SignNet(), x, y, epochs, batch, 2e-3, rng,
               lambda xb, yb: (to_tensor(_augment_frames(rng, xb)), torch.from_numpy(yb)),
               lambda out, t: F.cross_entropy(out, t, label_smoothing=0.05), progress)
    card = dict(model="SignNet + colour/segment proposals", classes=DET_CLASSES, crop=CROP, threshold=SCORE_THRESHOLD,
                training=dict(worlds=[str(w) for w in worlds], samples=len(x), hard_negatives=len(hard),
                              real_samples=0 if extra is None else len(extra[0]), epochs=epochs, batch=batch,
                              seed=seed, n_per_class=n_per_class))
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


def train(kind, workdir, out=None, epochs=None, worlds=None, progress=None, seed=0, coco=(), mtsd=()):
    """``mapstore train detector|segmenter``: train on training worlds, save safetensors + card; returns the card.

    ``coco`` (COCO json files) and ``mtsd`` (MTSD-layout folders) add real annotated crops to the detector.
    """
    worlds = [Path(w) for w in worlds] if worlds else training_worlds(workdir, progress=progress)
    out = Path(out) if out else MODELS_DIR / kind
    if kind == "segmenter":
        net, card = train_segmenter(worlds, epochs=epochs or 12, seed=seed, progress=progress)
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
        net, card = train_detector(worlds, epochs=epochs or 14, seed=seed, progress=progress, extra=extra)
        card["training"]["real_skipped_labels"] = skipped
    else:
        raise BadInput(f"unknown model {kind!r}; train detector or segmenter")
    save_model(net, out, card)
    return card, out
