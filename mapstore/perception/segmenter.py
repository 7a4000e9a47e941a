"""Per-pixel semantic segmentation of frames (step A.2.1): the shipped U-Net at inference.
"""

import cv2
import numpy as np
import torch

from mapstore.perception.nets import (
    SEG_INPUT,
    SegNet,
    for_inference,
    load_weights,
    named_weights,
    read_card,
    to_tensor,
)

# segmenters shipped beside the default, by name: ``--segmenter real``
NAMED = {"real": "segmenter-real"}


def weights_path(weights):
    """The weights a ``--segmenter`` value names: None (the default), a shipped name (NAMED), or a path."""
    return named_weights(weights, "segmenter", NAMED)


class Segmenter:
    """Per-pixel class probabilities at a quarter of SEG_INPUT... of the frame (160x90).

    ``weights``: None (the default, trained on synthetic worlds), ``real`` (trained on CamVid's real
    street frames), or a path of weights without suffix."""

    def __init__(self, weights=None):
        path = weights_path(weights)
        self.net = SegNet(width=int(read_card(path).get("width", 16)))
        self.card = load_weights(self.net, path)
        self.infer_net = for_inference(self.net)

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
