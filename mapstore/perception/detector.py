"""Sign detection (step A.2.2): a learned sign spotter whose boxes a small CNN classifies, the older
colour-proposal detector (kept as the benchmarks' baseline), or an ONNX detector of the user's own.
"""

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception import spotting
from mapstore.perception.nets import (
    CROP,
    REFINE_PAD,
    REFINE_SIZE,
    BoxNet,
    SignNet,
    SpotNet,
    bf16_native,
    for_inference,
    load_weights,
    named_weights,
    read_card,
    to_tensor,
)
from mapstore.taxonomy import BACKGROUND, DET_CLASSES, OTHER_SIGN, SIGN_CLASSES

log = logging.getLogger(__name__)


SCORE_THRESHOLD = 0.4  # the paper's detection threshold


SIGN_PROB_PROPOSAL = 0.3  # segmenter sign probability that makes a region a candidate


SPOT_THRESHOLD = 0.05  # spotter heat under which a peak is not worth classifying
# The spotter learned frames at SPOT_WIDTH (640) wide but looks at them at up to this width (never upscaled),
# so far signs stay a few pixels larger. Chosen over 640 on a synthetic validation world (seed 201) and
# GTSDB's held-out frames 700-799, which agreed.
SPOT_INFER_WIDTH = 960
CROP_PAD = 0.1         # the classifier sees each spotted box with this much context on each side
KNOWN_SHARE = 0.5      # a sign whose best class holds less of its sign probability is other-sign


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
        m = cv2.resize((sign_prob > SIGN_PROB_PROPOSAL).astype(np.uint8), (small.shape[1], small.shape[0]),
                       interpolation=cv2.INTER_NEAREST)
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


def box_iou(a, b):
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


def crop_box(frame, box):
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    c = frame[max(0, y0):max(y0 + 1, y1), max(0, x0):max(x0 + 1, x1)]
    return cv2.resize(c, (CROP, CROP), interpolation=cv2.INTER_AREA if c.shape[0] > CROP else cv2.INTER_LINEAR)


def refine_window(frame, box, pad=REFINE_PAD, size=REFINE_SIZE):
    """The box refiner's input for one box: the box grown by ``pad`` of its size on each side, scaled to
    ``size`` square (the frame's edge repeated past it), and the window (x0, y0, width, height) in frame
    pixels."""
    x0, y0, x1, y1 = box
    w, h = max(x1 - x0, 2.0), max(y1 - y0, 2.0)
    win = (x0 - pad * w, y0 - pad * h, w * (1 + 2 * pad), h * (1 + 2 * pad))
    kx, ky = size / win[2], size / win[3]
    M = np.array([[kx, 0, -win[0] * kx], [0, ky, -win[1] * ky]], np.float32)
    return cv2.warpAffine(frame, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), win


def box_in_window(box, win):
    """A frame box's corners as shares of a window (the refiner's target)."""
    x0, y0, w, h = win
    return np.array([(box[0] - x0) / w, (box[1] - y0) / h, (box[2] - x0) / w, (box[3] - y0) / h], np.float32)


def box_from_window(t, win):
    """The frame box whose corners are the shares ``t`` of a window."""
    x0, y0, w, h = win
    return (x0 + float(t[0]) * w, y0 + float(t[1]) * h, x0 + float(t[2]) * w, y0 + float(t[3]) * h)


@torch.no_grad()
def refine_boxes(box_net, frame, boxes):
    """The refiner's boxes for spotted ``boxes`` of one frame (float32: its corners are the output)."""
    if not len(boxes):
        return []
    images, windows = zip(*[refine_window(frame, b) for b in boxes])
    t = box_net(to_tensor(list(images)).contiguous(memory_format=torch.channels_last)).numpy()
    return [box_from_window(t[i], w) for i, w in enumerate(windows)]


class DetectorNet(torch.nn.Module):
    """The two-stage detector's networks in one weights file: the spotter, the box classifier and (in
    weights whose card has a ``refiner``) the box refiner."""

    def __init__(self, n_classes=len(DET_CLASSES), refiner=False):
        super().__init__()
        self.spot = SpotNet()
        self.cls = SignNet(n_classes)
        if refiner:
            self.box = BoxNet()


def pad_box(box, pad=CROP_PAD):
    x0, y0, x1, y1 = box
    px, py = pad * (x1 - x0), pad * (y1 - y0)
    return (x0 - px, y0 - py, x1 + px, y1 + py)


def classify(probs, classes, threshold):
    """(class, score) of one box from the classifier's probabilities, or None for background.

    The score is the probability of a sign of any class; a sign none of whose known classes holds
    KNOWN_SHARE of it is other-sign (a class the model never learned is never given a wrong name)."""
    bg = classes.index(BACKGROUND)
    sign = 1.0 - float(probs[bg])
    if sign < threshold:
        return None
    p = probs.copy()
    p[bg] = 0
    k = int(np.argmax(p))
    return (classes[k] if p[k] >= KNOWN_SHARE * sign else OTHER_SIGN), sign


class Detector:
    """Boxes with a Mapillary class and a score; scores under SCORE_THRESHOLD are dropped.

    Weights whose card has a ``spotter`` (``real``, trained on real frames) spot signs with a learned heat
    map (SpotNet) and classify each spotted box (SignNet); the default's card names the colour proposals,
    whose boxes the same kind of classifier takes."""

    def __init__(self, weights=None, threshold=SCORE_THRESHOLD, fast=False, bf16=None):
        path = weights_path(weights)
        # The spotter and the box classifier in bfloat16 where the CPU runs it natively, each about twice
        # as quick for the same boxes and classes (bench/perception.py, tests/test_perception.py).
        # None: wherever native; False: always float32.
        self.bf16 = bf16_native() if bf16 is None else bool(bf16)
        card = read_card(path)
        self.classes = card.get("classes", DET_CLASSES)
        self.two_stage = "spotter" in card
        # fast: colour proposals at half resolution with padded boxes, about twice as quick
        self.proposal = dict(scale=0.5, pad=0.12) if fast else {}
        if self.two_stage:
            self.net = DetectorNet(len(self.classes), refiner="refiner" in card)
            self.card = load_weights(self.net, path)
            self.spot_net, self.infer_net = for_inference(self.net.spot), for_inference(self.net.cls)
            self.box_net = for_inference(self.net.box) if "refiner" in card else None
            self.spot_width = int(card["spotter"].get("infer_width", SPOT_INFER_WIDTH))
            if fast:   # the spotter on a smaller frame: quicker, fewer far signs
                self.spot_width = self.spot_width * 3 // 4 // 16 * 16
        else:
            self.net = SignNet(len(self.classes))
            self.card = load_weights(self.net, path)
            self.infer_net = for_inference(self.net)
            self.box_net = None
        self.threshold = threshold

    @torch.no_grad()
    def spot(self, frame_bgr):
        """The spotter's candidate boxes (frame pixels) and heat scores: the frame at ``spot_width`` pixels
        wide, or its own width (to a multiple of 16) when narrower."""
        width = max(16, min(self.spot_width, frame_bgr.shape[1] // 16 * 16))
        return spotting.spot(self.spot_net, frame_bgr, width, SPOT_THRESHOLD, bf16=self.bf16)

    @torch.no_grad()
    def candidates(self, frame_bgr, min_heat=SPOT_THRESHOLD):
        """The boxes (frame pixels) the classifier is given, and their heat: the spotter's peaks of at
        least ``min_heat``, each box redrawn by the refiner where the weights have one, cut to the frame."""
        boxes, heat = self.spot(frame_bgr)
        keep = heat >= min_heat
        boxes, heat = boxes[keep], heat[keep]
        if self.box_net is not None and len(boxes):
            boxes = np.asarray(refine_boxes(self.box_net, frame_bgr, boxes)).reshape(-1, 4)
        # boxes of signs at the frame's edge reach past it: the stored box is the part in view
        H, W = frame_bgr.shape[:2]
        boxes = np.clip(boxes, 0, [W - 1, H - 1, W - 1, H - 1])
        ok = (boxes[:, 2] - boxes[:, 0] >= 2) & (boxes[:, 3] - boxes[:, 1] >= 2)
        return [tuple(float(v) for v in b) for b in boxes[ok]], heat[ok]

    @property
    def least_sign_probability(self):
        """The least classifier probability of a sign that a detection can have: two-stage, the score is
        sqrt(heat x sign probability) with heat at most 1; otherwise the class's own probability."""
        return self.threshold ** 2 if self.two_stage else self.threshold

    @torch.no_grad()
    def sign_probability(self, frame_bgr, boxes):
        """The classifier's probability that each box (frame pixels) holds a sign of any class, from the crop
        :meth:`detect` gives it."""
        if not len(boxes):
            return np.zeros(0)
        crops = [crop_box(frame_bgr, pad_box(b) if self.two_stage else b) for b in boxes]
        return 1.0 - self._class_probabilities(crops)[:, self.classes.index(BACKGROUND)]

    def _class_probabilities(self, crops):
        """The classifier's class probabilities (N, classes) of box crops."""
        x = to_tensor(crops).contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            logits = self.infer_net(x)
        return torch.softmax(logits.float(), 1).numpy()

    @torch.no_grad()
    def detect(self, frame_bgr, sign_prob=None):
        if self.two_stage:
            # the score is sqrt(heat x sign probability), so a peak under threshold squared cannot pass:
            # neither the refiner nor the classifier need see it
            boxes, heat = self.candidates(frame_bgr, min_heat=self.threshold ** 2)
            crops = [crop_box(frame_bgr, pad_box(b)) for b in boxes]
        else:
            boxes = propose(frame_bgr, sign_prob, **self.proposal)
            crops = [crop_box(frame_bgr, b) for b in boxes]
        if not boxes:
            return []
        p = self._class_probabilities(crops)
        out = []
        for i, (b, row) in enumerate(zip(boxes, p)):
            if self.two_stage:
                c = classify(row, self.classes, 0.0)
                if c is None:
                    continue
                # a box is a sign when the spotter saw one there and the classifier agrees
                score = float(np.sqrt(heat[i] * c[1]))
                if score >= self.threshold:
                    out.append(Detection(b, c[0], score))
            else:
                k = int(np.argmax(row))
                if self.classes[k] != BACKGROUND and row[k] >= self.threshold:
                    out.append(Detection(b, self.classes[k], float(row[k])))
        keep = _nms_boxes([d.box for d in out], 0.4, [d.score for d in out])
        return [out[i] for i in keep]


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


# shipped detectors by name. ``real`` is the default itself (trained on real frames and synthetic worlds),
# the name users' scripts give; ``synthetic`` is the earlier default, trained on synthetic worlds alone,
# kept to compare against
NAMED = {"real": "detector", "synthetic": "detector-synthetic"}


def weights_path(weights):
    """The weights a ``--detector`` value names: None (the default), a shipped name (NAMED), or a path."""
    return named_weights(weights, "detector", NAMED)


def load_detector(weights=None, fast=False):
    """The default detector (the two-stage one trained on real frames and synthetic worlds; ``real`` names
    it too), a shipped one by name, a retrained one (``.safetensors``), or a user's ONNX model (``.onnx``)."""
    if weights is not None and str(weights).endswith(".onnx"):
        return OnnxDetector(weights)
    return Detector(weights, fast=fast)
