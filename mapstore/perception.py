"""Sign perception (steps A.2.1, A.2.2, B.1.2): a semantic segmenter and a traffic-sign detector.

Both are small torch networks trained here (nothing is downloaded):

* the **segmenter** is a little encoder-decoder giving per-pixel probabilities
  of ``SEG_CLASSES`` at a quarter of the frame's resolution, trained on the
  rendered label maps of synthetic worlds made for training (never the world
  it is evaluated on);
* the **detector** proposes sign-coloured regions and the segmenter's
  traffic-sign blobs (OpenCV), and classifies each crop into the 24 Mapillary
  classes or background with a small CNN trained on synthetic composites:
  sign pictures warped and pasted onto background crops.

Weights are stored as safetensors with a JSON card (classes, training
configuration, data seed, evaluation figures) beside them; loading never
unpickles anything.
"""

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .errors import BadInput
from .signs import SIGN_CLASSES, draw_sign
from .synth import SEG_CLASSES

log = logging.getLogger(__name__)

MODELS_DIR = Path(__file__).parent / "models"
SEG_INPUT = (320, 180)  # width, height the segmenter sees
CROP = 32  # detector classifier input size
SCORE_THRESHOLD = 0.4  # the paper's detection threshold
SIGN_PROB_PROPOSAL = 0.3  # segmenter sign probability that makes a region a candidate
BACKGROUND = "background"
DET_CLASSES = SIGN_CLASSES + [BACKGROUND]


# --- networks ---------------------------------------------------------------------------------

def _block(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SegNet(nn.Module):
    """A small U-Net: 320x180 RGB in, class logits at 160x90 out (about 0.3 M parameters)."""

    def __init__(self, n_classes=len(SEG_CLASSES), width=16):
        super().__init__()
        w = width
        self.e1 = _block(3, w, 2)        # 1/2
        self.e2 = _block(w, 2 * w, 2)    # 1/4
        self.e3 = _block(2 * w, 4 * w, 2)  # 1/8
        self.e4 = _block(4 * w, 6 * w, 2)  # 1/16
        self.d3 = _block(6 * w + 4 * w, 4 * w)
        self.d2 = _block(4 * w + 2 * w, 2 * w)
        self.d1 = _block(2 * w + w, w)
        self.head = nn.Conv2d(w, n_classes, 1)

    def forward(self, x):
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        e4 = self.e4(e3)
        d3 = self.d3(torch.cat([F.interpolate(e4, size=e3.shape[-2:], mode="bilinear", align_corners=False), e3], 1))
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2], 1))
        d1 = self.d1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1], 1))
        return self.head(d1)


class SignNet(nn.Module):
    """A small CNN classifying 32x32 crops into the sign classes and background."""

    def __init__(self, n_classes=len(DET_CLASSES)):
        super().__init__()
        self.f = nn.Sequential(_block(3, 24), nn.MaxPool2d(2), _block(24, 48), nn.MaxPool2d(2), _block(48, 96),
                               nn.AdaptiveAvgPool2d(2))
        self.head = nn.Sequential(nn.Flatten(), nn.Dropout(0.2), nn.Linear(96 * 4, 128), nn.ReLU(inplace=True),
                                  nn.Linear(128, n_classes))

    def forward(self, x):
        return self.head(self.f(x))


def to_tensor(bgr_images):
    """uint8 BGR images (N, H, W, 3) to a float tensor (N, 3, H, W) in RGB, 0..1."""
    arr = np.ascontiguousarray(np.asarray(bgr_images)[..., ::-1]).astype(np.float32) / 255.0
    return torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous()


# --- safe weights -------------------------------------------------------------------------------

def save_model(model, path, card):
    """Weights as safetensors and a JSON card beside them (``path`` without suffix)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path.with_suffix(".safetensors")))
    path.with_suffix(".json").write_text(json.dumps(card, indent=1, default=str))


def load_weights(model, path):
    """Load safetensors weights into ``model``; a corrupt or foreign file is a clear BadInput."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if path.suffix != ".safetensors":
        path = path.with_suffix(".safetensors")
    if not path.exists():
        raise BadInput(f"no model weights at {path}; train them with mapstore train")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise BadInput(f"{path.name} is not a readable safetensors file ({e})") from None
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise BadInput(f"{path.name} does not hold weights of a {type(model).__name__} "
                       f"({str(e).splitlines()[0][:160]})") from None
    model.eval()
    card = path.with_suffix(".json")
    return json.loads(card.read_text()) if card.exists() else {}


def for_inference(model):
    """An evaluation copy of ``model`` for CPU inference: each convolution's batch norm folded into it
    (torch's fuse_conv_bn_eval) and activations in channels-last layout, which oneDNN's convolutions run
    about twice as fast on small crops. Outputs agree with the model's to float rounding."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    m = copy.deepcopy(model).eval()
    for seq in [x for x in m.modules() if isinstance(x, nn.Sequential)]:
        for i in range(len(seq) - 1):
            if isinstance(seq[i], nn.Conv2d) and isinstance(seq[i + 1], nn.BatchNorm2d):
                seq[i], seq[i + 1] = fuse_conv_bn_eval(seq[i], seq[i + 1]), nn.Identity()
    return m.to(memory_format=torch.channels_last)


# --- segmentation -------------------------------------------------------------------------------

class Segmenter:
    """Per-pixel class probabilities at a quarter of SEG_INPUT... of the frame (160x90)."""

    def __init__(self, weights=None):
        self.net = SegNet()
        self.card = load_weights(self.net, weights or MODELS_DIR / "segmenter")
        self.infer_net = for_inference(self.net)

    @torch.no_grad()
    def probabilities(self, frames_bgr):
        """(N, C, 90, 160) float32 class probabilities for a batch of frames of any size."""
        x = to_tensor([cv2.resize(f, SEG_INPUT, interpolation=cv2.INTER_AREA) for f in frames_bgr])
        return torch.softmax(self.infer_net(x.contiguous(memory_format=torch.channels_last)), 1).contiguous().numpy()


def seg_training_data(worlds, every=1):
    """(frames at SEG_INPUT, labels at half that) from synthetic worlds' videos and truth/labels_dayN."""
    xs, ys = [], []
    for w in worlds:
        w = Path(w)
        for labdir in sorted((w / "truth").glob("labels_day*")):
            day = labdir.name.split("_")[-1]
            cap = cv2.VideoCapture(str(w / day / "video.mp4"))
            idx = 0
            wanted = {int(p.stem): p for p in labdir.glob("*.png")}
            while True:
                ok, img = cap.read()
                if not ok:
                    break
                if idx in wanted and (idx // max(1, every)) * every == idx:
                    lab = cv2.imread(str(wanted[idx]), cv2.IMREAD_GRAYSCALE)
                    xs.append(cv2.resize(img, SEG_INPUT, interpolation=cv2.INTER_AREA))
                    ys.append(cv2.resize(lab, (SEG_INPUT[0] // 2, SEG_INPUT[1] // 2), interpolation=cv2.INTER_NEAREST))
                idx += 1
            cap.release()
    if not xs:
        raise BadInput("no labelled frames found (worlds need truth/labels_dayN, see mapstore synth --labels-every)")
    return np.stack(xs), np.stack(ys).astype(np.int64)


def _augment_frames(rng, x):
    """Brightness, contrast and colour jitter on a uint8 batch (the days differ in light)."""
    x = x.astype(np.float32)
    gain = rng.uniform(0.7, 1.3, (len(x), 1, 1, 1)) * rng.uniform(0.9, 1.1, (len(x), 1, 1, 3))
    x = x * gain + rng.uniform(-20, 20, (len(x), 1, 1, 1))
    return np.clip(x, 0, 255).astype(np.uint8)


def _fit(net, x, y, epochs, batch, lr, rng, batch_fn, loss_fn, progress=None):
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

    net = _fit(SegNet(), x, y, epochs, batch, 3e-3, rng, batch_fn, lambda out, t: F.cross_entropy(out, t, weight=weight),
               progress)
    card = dict(model="SegNet", classes=SEG_CLASSES, input_size=SEG_INPUT, output_size=(SEG_INPUT[0] // 2, SEG_INPUT[1] // 2),
                training=dict(worlds=[str(w) for w in worlds], frames=len(x), epochs=epochs, batch=batch, seed=seed,
                              loss="class-weighted cross-entropy", optimizer="AdamW + one-cycle 3e-3"))
    if out:
        save_model(net, out, card)
    return net, card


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


# --- detection --------------------------------------------------------------------------------

@dataclass
class Detection:
    box: tuple  # x0, y0, x1, y1 in frame pixels
    sign_class: str
    score: float


def _colour_masks(hsv):
    # OpenCV's inRange (inclusive bounds) is several times quicker than numpy comparisons at full resolution;
    # the bounds are the integer forms of: red h < 10 or h > 165, s > 90, v > 60; blue 95 < h < 130, s > 110,
    # v > 50; yellow 15 < h < 35, s > 110, v > 110
    red = cv2.inRange(hsv, (0, 91, 61), (9, 255, 255)) | cv2.inRange(hsv, (166, 91, 61), (180, 255, 255))
    blue = cv2.inRange(hsv, (96, 111, 51), (129, 255, 255))
    yellow = cv2.inRange(hsv, (16, 111, 111), (34, 255, 255))
    return [red, blue, yellow]


PROPOSAL_SCALE = 1.0   # full resolution: at half, the 10-20 px signs of far frames fell under the blob size
PROPOSAL_PAD = 0.0     # boxes as tight as their blobs (chosen on a validation world, seed 201, not the sample world)


def propose(frame_bgr, sign_prob=None, scale=PROPOSAL_SCALE, min_px=6, max_px=260, pad=PROPOSAL_PAD):
    """Candidate sign boxes (frame pixels): sign-coloured blobs, and blobs of the segmenter's sign class."""
    small = frame_bgr if scale == 1 else cv2.resize(frame_bgr, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
    masks = _colour_masks(hsv)
    if sign_prob is not None:
        m = cv2.resize((sign_prob > SIGN_PROB_PROPOSAL).astype(np.uint8), (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST)
        masks.append(m)
    boxes = []
    H, W = frame_bgr.shape[:2]
    for m in masks:
        m = cv2.morphologyEx((m > 0).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        for x, y, w, h, area in stats[1:]:
            bw, bh = w / scale, h / scale
            if not (min_px <= max(bw, bh) <= max_px) or not (0.33 < bw / max(bh, 1) < 3.0) or area < 6:
                continue
            p = pad * max(bw, bh)
            boxes.append((max(0.0, x / scale - p), max(0.0, y / scale - p), min(W - 1.0, (x + w) / scale + p),
                          min(H - 1.0, (y + h) / scale + p)))
    return _nms_boxes(boxes, 0.6)


def _iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / u if u > 0 else 0.0


def _nms_boxes(boxes, thr, scores=None):
    """Greedy non-maximum suppression (OpenCV's): by score, or by area when no scores are given.
    Returns the kept boxes (no scores) or the kept indices (scores)."""
    if not boxes:
        return []
    b = np.asarray(boxes, float)
    s = np.asarray(scores, float) if scores is not None else (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    keep = np.asarray(cv2.dnn.NMSBoxes(np.column_stack([b[:, :2], b[:, 2:] - b[:, :2]]).tolist(), s.tolist(),
                                       0.0, thr)).ravel().tolist()
    return [boxes[i] for i in keep] if scores is None else keep


def _crop(frame, box):
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    c = frame[max(0, y0):max(y0 + 1, y1), max(0, x0):max(x0 + 1, x1)]
    return cv2.resize(c, (CROP, CROP), interpolation=cv2.INTER_AREA if c.shape[0] > CROP else cv2.INTER_LINEAR)


class Detector:
    """Boxes with a Mapillary class and a score; scores under SCORE_THRESHOLD are dropped."""

    def __init__(self, weights=None, segmenter=None, threshold=SCORE_THRESHOLD, fast=False):
        # fast: proposals at half resolution with padded boxes, about twice as quick, misses more far signs
        self.proposal = dict(scale=0.5, pad=0.12) if fast else {}
        self.net = SignNet()
        self.card = load_weights(self.net, weights or MODELS_DIR / "detector")
        self.infer_net = for_inference(self.net)
        self.segmenter = segmenter
        self.threshold = threshold

    @torch.no_grad()
    def detect(self, frame_bgr, sign_prob=None):
        boxes = propose(frame_bgr, sign_prob, **self.proposal)
        if not boxes:
            return []
        x = to_tensor([_crop(frame_bgr, b) for b in boxes]).contiguous(memory_format=torch.channels_last)
        p = torch.softmax(self.infer_net(x), 1).numpy()
        out = []
        for b, row in zip(boxes, p):
            k = int(np.argmax(row))
            if DET_CLASSES[k] != BACKGROUND and row[k] >= self.threshold:
                out.append(Detection(tuple(float(v) for v in b), DET_CLASSES[k], float(row[k])))
        keep = _nms_boxes([d.box for d in out], 0.4, [d.score for d in out])
        return [out[i] for i in keep]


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
            xs.append(_crop(patch, box))
            ys.append(k)
    n_neg = int(neg_per_class * n_per_class * len(SIGN_CLASSES) / 4)
    for _ in range(n_neg):
        bg = bg_list[rng.integers(len(bg_list))]
        H, W = bg.shape[:2]
        size = int(rng.integers(8, 90))
        y, x = int(rng.integers(0, H - size - 1)), int(rng.integers(0, W - size - 1))
        xs.append(_crop(bg, (x, y, x + size, y + size)))
        ys.append(len(SIGN_CLASSES))
    return np.stack(xs), np.array(ys, np.int64)


def _video_frames(path, every=1, max_frames=10**6):
    out = []
    cap = cv2.VideoCapture(str(path))
    i = 0
    while len(out) < max_frames:
        ok, img = cap.read()
        if not ok:
            break
        if i % every == 0:
            out.append(img)
        i += 1
    cap.release()
    return out


def background_frames(worlds, every=7, max_frames=200):
    """Frames of training worlds to paste composites on."""
    out = []
    for w in worlds:
        for day in sorted(Path(w).glob("day*/video.mp4")):
            out += _video_frames(day, every, max_frames - len(out))
    if not out:
        raise BadInput("no background frames: the training worlds have no videos")
    return out


def proposal_negatives(frames, boxes_by_frame):
    """Crops of colour proposals that overlap no true sign: the detector's hard negatives."""
    xs = []
    for i, f in enumerate(frames):
        truth = boxes_by_frame.get(i, [])
        for b in propose(f):
            if all(_iou(b, t) < 0.2 for t in truth):
                xs.append(_crop(f, b))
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
            day_frames = _video_frames(Path(w) / bp.stem.split("_")[-1] / "video.mp4", every=3)
            hard += proposal_negatives(day_frames, {j: boxes.get(j * 3, []) for j in range(len(day_frames))})
    if hard:
        x = np.concatenate([x, np.stack(hard)])
        y = np.concatenate([y, np.full(len(hard), len(SIGN_CLASSES), np.int64)])
    if extra is not None and len(extra[0]):
        ex, names = extra
        ey = np.array([DET_CLASSES.index(n) for n in names], np.int64)
        x, y = np.concatenate([x, ex]), np.concatenate([y, ey])
    net = _fit(SignNet(), x, y, epochs, batch, 2e-3, rng,
               lambda xb, yb: (to_tensor(_augment_frames(rng, xb)), torch.from_numpy(yb)),
               lambda out, t: F.cross_entropy(out, t, label_smoothing=0.05), progress)
    card = dict(model="SignNet + colour/segment proposals", classes=DET_CLASSES, crop=CROP, threshold=SCORE_THRESHOLD,
                training=dict(worlds=[str(w) for w in worlds], samples=len(x), hard_negatives=len(hard),
                              real_samples=0 if extra is None else len(extra[0]), epochs=epochs, batch=batch,
                              seed=seed, n_per_class=n_per_class))
    if out:
        save_model(net, out, card)
    return net, card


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
            o = _iou(box, t)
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
    cap = cv2.VideoCapture(str(world / f"day{day}" / "video.mp4"))
    i = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        if i % every == 0:
            prob = segmenter.probabilities([img])[0][SEG_CLASSES.index("traffic-sign")] if segmenter else None
            for d in detector.detect(img, prob):
                if any(_iou(d.box, s) > 0.3 for s in small.get(i, [])):
                    continue  # a sign too far to be scored either way
                dets.setdefault(d.sign_class, []).append((i, d.score, d.box))
        i += 1
    cap.release()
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
    return dict(frames=i, mAP=float(np.mean(aps)) if aps else 0.0, iou=0.4, per_class=per_class)


# --- training worlds and the commands' library side ----------------------------------------------

TRAINING_SEEDS = (101, 102)


def training_worlds(workdir, seeds=TRAINING_SEEDS, length_m=200, progress=None):
    """Synthetic worlds made for training (other seeds than any evaluated world), generated once into workdir."""
    from .synth import synth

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


# --- real annotated data ----------------------------------------------------------------------------

def _crops_from(image_path, boxes, cache):
    img = cache.get(image_path)
    if img is None:
        img = cv2.imread(str(image_path))
        if img is None:
            raise BadInput(f"cannot read annotated image {image_path}")
        cache.clear()
        cache[image_path] = img
    return [_crop(img, b) for b in boxes]


def crops_from_coco(json_path, images_dir=None):
    """Classifier crops from a COCO detection file whose category names are Mapillary sign classes.

    Returns (crops, class names, skipped): annotations of other categories are skipped and counted.
    """
    json_path = Path(json_path)
    try:
        doc = json.loads(json_path.read_text())
        cats = {c["id"]: c["name"] for c in doc["categories"]}
        images = {im["id"]: im["file_name"] for im in doc["images"]}
        anns = doc["annotations"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BadInput(f"{json_path.name}: not a COCO detection file ({e})") from None
    root = Path(images_dir) if images_dir else json_path.parent
    crops, names, skipped, cache = [], [], 0, {}
    for a in sorted(anns, key=lambda a: a["image_id"]):
        name = cats.get(a.get("category_id"))
        if name not in SIGN_CLASSES:
            skipped += 1
            continue
        x, y, w, h = a["bbox"]
        crops += _crops_from(root / images[a["image_id"]], [(x, y, x + w, y + h)], cache)
        names.append(name)
    return np.array(crops).reshape(-1, CROP, CROP, 3), names, skipped


def crops_from_mtsd(root):
    """Classifier crops from a folder in the Mapillary Traffic Sign Dataset layout.

    ``root/annotations/KEY.json`` (``objects`` with ``label`` and ``bbox`` xmin/ymin/xmax/ymax)
    and ``root/images/KEY.jpg``. Labels outside the sign classes are skipped and counted.
    """
    root = Path(root)
    ann_dir = root / "annotations"
    if not ann_dir.is_dir():
        raise BadInput(f"{root}: no annotations/ folder; the MTSD layout is annotations/KEY.json and images/KEY.jpg")
    crops, names, skipped, cache = [], [], 0, {}
    for p in sorted(ann_dir.glob("*.json")):
        try:
            objs = json.loads(p.read_text())["objects"]
        except (ValueError, KeyError) as e:
            raise BadInput(f"{p.name}: not an MTSD annotation ({e})") from None
        for o in objs:
            if o.get("label") not in SIGN_CLASSES:
                skipped += 1
                continue
            b = o["bbox"]
            crops += _crops_from(root / "images" / f"{p.stem}.jpg", [(b["xmin"], b["ymin"], b["xmax"], b["ymax"])], cache)
            names.append(o["label"])
    return np.array(crops).reshape(-1, CROP, CROP, 3), names, skipped


# --- detectors users bring ----------------------------------------------------------------------------

class OnnxDetector:
    """A user's detector as an ONNX model, so a detector trained on real imagery plugs in without code.

    Layout: one input, float32 (1, 3, H, W), RGB in [0, 1], at the frame's size;
    three outputs in this order: boxes float32 (N, 4) as x0, y0, x1, y1 in frame
    pixels, scores float32 (N,), labels int64 (N,) indexing the class list of the
    JSON file beside the model (``MODEL.json``: ``{"classes": [...]}``, Mapillary
    names; default: the paper's 24 classes in ``SIGN_CLASSES`` order). ONNX is a
    graph, not code: loading it runs nothing of the file's author.
    """

    def __init__(self, path, threshold=SCORE_THRESHOLD):
        import onnxruntime as ort

        path = Path(path)
        if not path.exists():
            raise BadInput(f"no detector model at {path}")
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for malformed files
            raise BadInput(f"{path.name} is not a readable ONNX model ({str(e).splitlines()[0][:160]})") from None
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if len(ins) != 1 or len(outs) < 3:
            raise BadInput(f"{path.name}: expected 1 input and 3 outputs (boxes, scores, labels), found "
                           f"{len(ins)} and {len(outs)}")
        self.input = ins[0].name
        card = path.with_suffix(".json")
        self.classes = json.loads(card.read_text()).get("classes", SIGN_CLASSES) if card.exists() else SIGN_CLASSES
        self.threshold = threshold
        self.card = dict(model=f"onnx:{path.name}", classes=self.classes)

    def detect(self, frame_bgr, sign_prob=None):
        x = to_tensor([frame_bgr]).numpy()
        boxes, scores, labels = self.session.run(None, {self.input: x})[:3]
        out = []
        for b, s, k in zip(np.asarray(boxes).reshape(-1, 4), np.asarray(scores).ravel(), np.asarray(labels).ravel()):
            k = int(k)
            if s >= self.threshold and 0 <= k < len(self.classes):
                out.append(Detection(tuple(float(v) for v in b), self.classes[k], float(s)))
        return out


def load_detector(weights=None, fast=False):
    """The default detector, a retrained one (``.safetensors``), or a user's ONNX model (``.onnx``)."""
    if weights is not None and str(weights).endswith(".onnx"):
        return OnnxDetector(weights)
    return Detector(weights, fast=fast)
