"""Per-pixel semantic segmentation of frames (step A.2.1): the shipped U-Net at inference.
"""

import cv2
import numpy as np
import torch

from mapstore.errors import BadInput
from mapstore.perception.nets import (
    SEG_INPUT,
    SegNet,
    bf16_native,
    for_inference,
    load_weights,
    named_weights,
    read_card,
    to_tensor,
)
from mapstore.taxonomy import SEG_SIGN

# shipped segmenters by name, as the detectors (``real`` is the default; ``synthetic`` the earlier one)
NAMED = {"real": "segmenter", "synthetic": "segmenter-synthetic"}


def weights_path(weights):
    """The weights a ``--segmenter`` value names: None (the default), a shipped name (NAMED), or a path."""
    return named_weights(weights, "segmenter", NAMED)


class Segmenter:
    """Per-pixel class probabilities at a quarter of SEG_INPUT... of the frame (160x90).

    ``weights``: None or ``real`` (the default, trained on CamVid's real street frames, GTSDB's boxed signs
    and synthetic worlds), ``synthetic`` (synthetic worlds alone), or a path of weights without suffix."""

    def __init__(self, weights=None, bf16=None):
        path = weights_path(weights)
        # the windowed gate's pass in bfloat16 where the CPU runs it natively, as the detector: 0.6x the
        # time, its shares within 0.02. The frame's own maps stay float32: build-map averages them.
        self.bf16 = bf16_native() if bf16 is None else bool(bf16)
        self.net = SegNet(width=int(read_card(path).get("width", 16)))
        self.card = load_weights(self.net, path)
        self.infer_net = for_inference(self.net)
        # the windowed sign gate the card's calibration chose (eval segmenter --calibrate-gate; None: the
        # whole-frame gate only)
        self.sign_gate = _gate_of(self.card)

    @torch.no_grad()
    def probabilities(self, frames_bgr, keep_aspect=False):
        """(N, C, 90, 160) float32 class probabilities for a batch of frames of any size.

        ``keep_aspect``: the frames scaled to SEG_INPUT's width only (a 4:3 frame is not squeezed into
        16:9), the output half that size; the stages keep 160x90 whatever the camera."""
        size = SEG_INPUT
        if keep_aspect:
            h, w = frames_bgr[0].shape[:2]
            size = (SEG_INPUT[0], int(round(SEG_INPUT[0] * h / w / 2)) * 2)
        x = to_tensor([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames_bgr])
        return torch.softmax(self.infer_net(x.contiguous(memory_format=torch.channels_last)), 1).contiguous().numpy()

    @torch.no_grad()
    def window_supports(self, frame_bgr, boxes, factor, min_share):
        """Sign share of each box (frame pixels) segmented in a window around it alone: ``factor`` times
        the box's width, at least ``min_share`` of the frame's width, 16:9, scaled to the segmenter's input.

        A far sign is 3 or 4 cells of the whole frame's 160x90 map, too few to be called sign; in a window
        it is as large as the signs the segmenter learned. One batch for all the boxes of a frame."""
        if not len(boxes):
            return []
        H, W = frame_bgr.shape[:2]
        crops, cells = [], []
        for x0, y0, x1, y1 in boxes:
            ww = max(factor * (x1 - x0), min_share * W)
            wh = ww * SEG_INPUT[1] / SEG_INPUT[0]
            ox, oy = (x0 + x1 - ww) / 2, (y0 + y1 - wh) / 2
            sx, sy = SEG_INPUT[0] / ww, SEG_INPUT[1] / wh
            M = np.array([[sx, 0, -ox * sx], [0, sy, -oy * sy]])
            # outside the frame: its edge mirrored, so a sign at the border keeps a window of street around it
            # (warpAffine has no area interpolation: it would take INTER_AREA as linear, so say linear)
            crops.append(cv2.warpAffine(frame_bgr, M, SEG_INPUT, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
            cells.append(((x0 - ox) / ww, (y0 - oy) / wh, (x1 - ox) / ww, (y1 - oy) / wh))
        x = to_tensor(crops).contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            logits = self.infer_net(x)
        sign = logits.float().argmax(1).numpy() == SEG_SIGN   # argmax of the logits is argmax of the softmax
        return [box_support(m, c, 1.0, 1.0) for m, c in zip(sign, cells)]

    def box_supports(self, frame_bgr, probs, boxes):
        """The gate's support of each box by the card's windowed rule: the larger of the box's sign share in
        the whole frame's map (``probs``, all classes) and in its own window; None without a calibrated gate
        (the stages then read the stored maps as before)."""
        if self.sign_gate is None:
            return None
        full = probs.argmax(0) == SEG_SIGN
        H, W = frame_bgr.shape[:2]
        win = self.window_supports(frame_bgr, boxes, self.sign_gate["window_factor"],
                                   self.sign_gate["window_min_share"])
        return [max(box_support(full, b, W, H), w) for b, w in zip(boxes, win)]


def _gate_of(card):
    g = card.get("sign_gate")
    if g is None:
        return None
    try:
        return dict(g, window_factor=float(g["window_factor"]), window_min_share=float(g["window_min_share"]))
    except (KeyError, TypeError, ValueError):
        raise BadInput("the segmenter's card has a sign_gate without window_factor and window_min_share; "
                       "calibrate it again with mapstore eval segmenter --calibrate-gate") from None


def box_support(sign_mask, box, width, height):
    """Share of a box's cells that the segmenter calls sign (a red car read as a stop sign is a vehicle).

    ``sign_mask``: a boolean map of sign cells at the segmenter's resolution, ``box`` in the frame's pixels
    (``width`` x ``height``). build-map, which has every class, takes the cells whose most probable class
    is sign; observe, which keeps only the sign channel, the cells over 0.5 (a stricter rule, same meaning).
    """
    h, w = sign_mask.shape
    x0, x1 = int(box[0] * w / width), int(np.ceil(box[2] * w / width))
    y0, y1 = int(box[1] * h / height), int(np.ceil(box[3] * h / height))
    return float(sign_mask[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)].mean())
