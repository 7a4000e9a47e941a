"""The sign spotter's targets, loss and decoding (CenterNet's: Zhou et al. 2019, "Objects as Points"):
a heat map of box centres with a Gaussian bump per sign, the box size and centre offset at each centre.
"""

import math

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from mapstore.perception.nets import SPOT_STRIDE, to_tensor


def targets(boxes, out_h, out_w):
    """Heat map (out_h, out_w), box targets (4, out_h, out_w) and a centre mask for boxes in scaled-frame
    pixels: log width and height in cells, and the centre's offset inside its cell."""
    heat = np.zeros((out_h, out_w), np.float32)
    box = np.zeros((4, out_h, out_w), np.float32)
    mask = np.zeros((out_h, out_w), np.float32)
    ys, xs = np.mgrid[0:out_h, 0:out_w]
    for x0, y0, x1, y1 in boxes:
        w, h = (x1 - x0) / SPOT_STRIDE, (y1 - y0) / SPOT_STRIDE
        cx, cy = (x0 + x1) / 2 / SPOT_STRIDE, (y0 + y1) / 2 / SPOT_STRIDE
        ix, iy = int(cx), int(cy)
        if not (0 <= ix < out_w and 0 <= iy < out_h) or w <= 0 or h <= 0:
            continue
        # the bump's spread follows the box (CenterNet sizes it by the IoU a shifted box keeps)
        sigma = max(0.5, min(w, h) / 6)
        heat = np.maximum(heat, np.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2 * sigma ** 2)))
        box[:, iy, ix] = (math.log(w), math.log(h), cx - ix, cy - iy)
        mask[iy, ix] = 1
    return heat, box, mask


def loss(out, heat, box, mask):
    """CenterNet's penalty-reduced focal loss on the heat map plus an L1 box loss at the centres."""
    p = torch.sigmoid(out[:, 0]).clamp(1e-4, 1 - 1e-4)
    pos = heat.eq(1).float()
    neg_w = (1 - heat) ** 4
    pos_l = (torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_l = (torch.log(1 - p) * p ** 2 * neg_w * (1 - pos)).sum()
    n = pos.sum().clamp(min=1)
    focal = -(pos_l + neg_l) / n
    m = mask.unsqueeze(1)
    l1 = (F.l1_loss(out[:, 1:], box, reduction="none") * m).sum() / (m.sum() * 4).clamp(min=1)
    return focal + l1


def decode(out, scale, threshold=0.05, top_k=100):
    """Boxes (frame pixels) and scores from one frame's spotter output (5, h, w); ``scale`` is (x, y):
    the scaled frame's size over the frame's. Peaks are 3x3 local maxima over ``threshold``."""
    heat = torch.sigmoid(out[0:1])
    peaks = (heat == F.max_pool2d(heat, 3, 1, 1)) & (heat > threshold)
    ys, xs = torch.nonzero(peaks[0], as_tuple=True)
    if len(ys) == 0:
        return np.zeros((0, 4)), np.zeros(0)
    s = heat[0, ys, xs]
    order = torch.argsort(s, descending=True)[:top_k]
    ys, xs, s = ys[order], xs[order], s[order]
    lw, lh, ox, oy = (out[c, ys, xs] for c in range(1, 5))
    cx, cy = (xs.float() + ox) * SPOT_STRIDE, (ys.float() + oy) * SPOT_STRIDE
    w, h = torch.exp(lw.clamp(max=6)) * SPOT_STRIDE, torch.exp(lh.clamp(max=6)) * SPOT_STRIDE
    b = torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1).numpy()
    return b / np.array([scale[0], scale[1], scale[0], scale[1]]), s.numpy()


def scaled(frame_bgr, width):
    """The frame at ``width`` pixels wide (height rounded to a multiple of 16, the net's coarsest
    stride), and the (x, y) scale."""
    H, W = frame_bgr.shape[:2]
    h = max(16, int(round(H * width / W / 16)) * 16)
    return cv2.resize(frame_bgr, (width, h), interpolation=cv2.INTER_AREA), (width / W, h / H)


@torch.no_grad()
def spot(net, frame_bgr, width, threshold, bf16=False):
    """Candidate sign boxes (frame pixels) and heat scores of one frame: ``net`` (an inference copy of
    a SpotNet) on the frame scaled to ``width``; ``bf16``: the net in bfloat16 (decoded in float32)."""
    small, scale = scaled(frame_bgr, width)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = net(to_tensor([small]).contiguous(memory_format=torch.channels_last))
    return decode(out[0].float(), scale, threshold)
