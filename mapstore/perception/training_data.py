"""The training data of the segmenter and the detector: augmented crops of real and synthetic frames,
composites of drawn signs, hard negatives, the spotter's crops, and the synthetic training worlds.
"""

from pathlib import Path

import cv2
import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception import spotting
from mapstore.perception.datasets import (
    read_gtsrb,
    video_frame_list,
    video_frames,
)
from mapstore.perception.detector import (
    SPOT_THRESHOLD,
    box_in_window,
    box_iou,
    crop_box,
    pad_box,
    refine_window,
)
from mapstore.perception.nets import (
    CROP,
    REFINE_SIZE,
    SEG_INPUT,
    SPOT_STRIDE,
    SPOT_WIDTH,
)
from mapstore.perception.spotting import scaled, targets
from mapstore.synth.signs import draw_sign
from mapstore.synth.world import synth
from mapstore.synth.writers import boxes_in_sight
from mapstore.taxonomy import BACKGROUND, DET_CLASSES, SEG_CLASSES, SIGN_CLASSES


def augment_frames(rng, x):
    """Brightness, contrast and colour jitter on a uint8 batch (the days differ in light)."""
    x = x.astype(np.float32)
    gain = rng.uniform(0.7, 1.3, (len(x), 1, 1, 1)) * rng.uniform(0.9, 1.1, (len(x), 1, 1, 3))
    x = x * gain + rng.uniform(-20, 20, (len(x), 1, 1, 1))
    return np.clip(x, 0, 255).astype(np.uint8)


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


def real_seg_crops(rng, frames, labels, n, focus=0.0, rare=None, paste=0.0, objects=None, zoom=0.6):
    """``n`` random crops of real frames at SEG_INPUT's aspect (16:9, scale-jittered), resized to SEG_INPUT
    with labels at half that (255 unlabelled). A crop is ``zoom`` to 1.0 of the frame's largest 16:9 crop.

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
        cw = int(min(fw, fh * W / H) * rng.uniform(zoom, 1.0))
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


def _warp_sign(rng, picture, size):
    """A sign ``picture`` (64x64 BGRA: a drawn sign, or a photograph of :func:`datasets.read_gtsrb_photos`)
    with perspective, blur and lighting, as BGRA of about ``size`` pixels."""
    s = 64
    img = picture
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


def _blend(roi, sign, alpha):
    """Paint a drawn sign (BGRA) over ``roi`` in place, through ``alpha`` (its shape, 0-1)."""
    roi[:] = (sign[..., :3] * alpha + roi * (1 - alpha)).astype(np.uint8)


def composites(rng, backgrounds, n_per_class=120, neg_per_class=1.5):
    """Classifier training crops: signs pasted on background crops, plus background crops (label last)."""
    xs, ys = [], []
    bg_list = list(backgrounds)
    for k, cls in enumerate(SIGN_CLASSES):
        for _ in range(n_per_class):
            xs.append(_composite_crop(rng, bg_list, draw_sign(cls, 64)))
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


def photo_composites(rng, backgrounds, photos, names, copies):
    """Classifier crops of sign photographs (:func:`datasets.read_gtsrb_photos` with its class names), each
    pasted ``copies`` times on background crops as :func:`composites` pastes drawn signs: the classifier
    must read a photographed face at a dashcam's sizes on another street, not only its own crop with the
    sky or the wall it was photographed against (a backlit yield is a dark triangle on white)."""
    bg_list = list(backgrounds)
    # no pole or branch drawn across: a photograph brings its own (twigs, stickers, shadows); and small to
    # middling sizes, where a dark or washed-out face is hardest to read (GTSRB crops are themselves small)
    xs = [_composite_crop(rng, bg_list, photo, size_range=(10, 60), occlude=0.0)
          for photo in photos for _ in range(copies)]
    return (np.stack(xs) if xs else np.zeros((0, CROP, CROP, 3), np.uint8)), [n for n in names for _ in range(copies)]


def _composite_crop(rng, bg_list, picture, size_range=(10, 70), occlude=0.15):
    """One classifier crop: ``picture`` (64x64 BGRA) warped and pasted on a random place of a random
    background, sometimes cut by a pole or a branch, boxed as the spotter gives boxes."""
    bg = bg_list[rng.integers(len(bg_list))]
    size = int(rng.integers(*size_range))
    H, W = bg.shape[:2]
    y, x = int(rng.integers(0, H - size - 1)), int(rng.integers(0, W - size - 1))
    pad = int(size * rng.uniform(0.05, 0.3))
    patch = bg[max(0, y - pad):y + size + pad, max(0, x - pad):x + size + pad].copy()
    sign = _warp_sign(rng, picture, size)
    oy, ox = min(pad, y), min(pad, x)
    a = sign[..., 3:].astype(np.float32) / 255.0
    if occlude and rng.random() < occlude:  # occlusion by a pole or a branch
        c0 = int(rng.integers(0, size))
        a[:, c0:c0 + max(1, size // 6)] = 0
    _blend(patch[oy:oy + size, ox:ox + size], sign, a)
    # the box as the spotter gives it (shifted, resized), with the classifier's context around it
    jitter = rng.uniform(-0.12, 0.12, 4) * size
    box = (ox + jitter[0], oy + jitter[1], ox + size + jitter[2], oy + size + jitter[3])
    return crop_box(patch, pad_box(box))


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


def jitter_box(rng, box, shift=0.3, scale=0.3):
    """A true box as a spotter might miss it: its centre moved by up to ``shift`` of its size, its size
    scaled by a log-normal factor (sigma ``scale``) and its aspect by half that."""
    w, h = box[2] - box[0], box[3] - box[1]
    cx = (box[0] + box[2]) / 2 + rng.uniform(-shift, shift) * w
    cy = (box[1] + box[3]) / 2 + rng.uniform(-shift, shift) * h
    s, a = np.exp(rng.normal(0, scale)), np.exp(rng.normal(0, scale / 2))
    nw, nh = w * s * a, h * s / a
    return (cx - nw / 2, cy - nh / 2, cx + nw / 2, cy + nh / 2)


def refiner_samples(rng, frames, copies, min_px=6, shift=0.3, scale=0.3):
    """Box refiner samples from [(image, true boxes)]: each box ``copies`` times jittered
    (:func:`jitter_box` with ``shift`` and ``scale``), its window (:func:`detector.refine_window`) and the true
    box in it. Returns (windows uint8 (N, S, S, 3), targets float32 (N, 4))."""
    xs, ys = [], []
    for img, boxes in frames:
        for b in boxes:
            if min(b[2] - b[0], b[3] - b[1]) < min_px:
                continue
            for _ in range(copies):
                x, win = refine_window(img, jitter_box(rng, b, shift, scale))
                xs.append(x)
                ys.append(box_in_window(b, win))
    if not xs:
        return np.zeros((0, REFINE_SIZE, REFINE_SIZE, 3), np.uint8), np.zeros((0, 4), np.float32)
    return np.stack(xs), np.stack(ys)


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


TRAINING_SEEDS = (101, 102, 103, 104)   # 9 or so classes each: the four hold 20 of the 24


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


SPOT_CROP = 256   # training crops of the scaled frames: four crops cost about one frame


def spot_batch(rng, frames, n, crop=SPOT_CROP, zoom=(0.7, 1.5)):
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


def paste_signs(rng, img, boxes, count, size=(10, 56), photos=None, n_photos=0):
    """``img`` (changed in place) with ``count`` drawn signs of classes drawn evenly from SIGN_CLASSES, then
    ``n_photos`` of ``photos`` (BGRA sign photographs, :func:`datasets.read_gtsrb_photos`) drawn evenly,
    pasted where no box is; returns the boxes with theirs added.

    A world holds nine or so of the map's classes: without these the spotter never sees the others (a
    supplementary plate, say) and no classifier can name what it does not propose. A drawn face is clean
    and bright; a photographed one may be dark, washed out or faded, and the spotter must find it too. The
    photographs come on top of the drawn signs: in their place they would halve how often the spotter sees
    the drawn classes GTSRB lacks (a supplementary plate)."""
    H, W = img.shape[:2]
    boxes = list(boxes)
    for k in range(count + (n_photos if photos is not None else 0)):
        s = int(rng.integers(*size))
        for _try in range(10):
            # above the road's vanishing height or a little under it, where signs stand
            x, y = int(rng.integers(0, W - s)), int(rng.integers(0, max(1, int(0.6 * H) - s)))
            b = (x, y, x + s, y + s)
            if all(box_iou(b, o) == 0 for o in boxes):
                break
        else:
            continue
        if k < count:
            picture = draw_sign(SIGN_CLASSES[int(rng.integers(len(SIGN_CLASSES)))], 64)
        else:
            picture = photos[int(rng.integers(len(photos)))]
        box = paste_sign(rng, img, picture, x, y, s)
        if box is not None:
            boxes.append(box)
    return boxes


def paste_sign(rng, img, picture, x, y, size):
    """``picture`` (64x64 BGRA) warped (:func:`_warp_sign`) into the ``size``-pixel square of ``img`` at
    (``x``, ``y``), in place; returns the plate's own box (a plate is wider than tall), None if none shows."""
    sign = _warp_sign(rng, picture, size)
    a = sign[..., 3:].astype(np.float32) / 255.0
    _blend(img[y:y + size, x:x + size], sign, a)
    ys, xs = np.nonzero(a[..., 0] > 0.5)
    if not len(xs):
        return None
    return float(x + xs.min()), float(y + ys.min()), float(x + xs.max() + 1), float(y + ys.max() + 1)


def spot_frames(real=(), worlds=(), every=3, width=SPOT_WIDTH, paste=0.0, seed=0, photos=None, photo_share=0.0):
    """Spotter training frames, scaled to ``width``: [(image, boxes in scaled pixels)].

    ``real``: [(image path, [(box, class)])] as :func:`datasets.read_gtsdb` gives; ``worlds``:
    synthetic worlds with truth/boxes_dayN.json (every ``every``-th frame). ``paste``: the share of the
    worlds' frames given one to three drawn signs of any class (:func:`paste_signs`), ``photo_share`` of
    those frames one or two of ``photos`` as well.
    """
    rng = np.random.default_rng(seed)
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
                boxes = [(b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy) for b in by_frame.get(i, [])]
                if paste and rng.random() < paste:
                    s = s.copy()
                    n_photos = int(rng.integers(1, 3)) if photos is not None and rng.random() < photo_share else 0
                    boxes = paste_signs(rng, s, boxes, int(rng.integers(1, 4)), photos=photos, n_photos=n_photos)
                out.append((s, boxes))
    if not out:
        raise BadInput("no spotter training frames")
    return out
