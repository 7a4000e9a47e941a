"""How well a detector's box refiner redraws boxes of every class, on a world it never learned.

Drawn signs of each of the map's classes are pasted into frames of WORLD's first day (as the spotter's
training pastes them), each true box is moved and resized as the refiner's training moves them
(`training_data.jitter_box`), and the refiner redraws it. Prints the mean IoU with the true box per class,
as moved and as redrawn by each detector given.

    python scripts/refiner_check.py out/val201 [--weights real --weights out/models/other] [--per-class 12]
"""

import argparse

import numpy as np

from mapstore.perception import detector as detector_mod
from mapstore.perception.datasets import video_frame_list
from mapstore.perception.nets import SPOT_WIDTH
from mapstore.perception.spotting import scaled
from mapstore.perception.training_data import jitter_box, paste_sign
from mapstore.synth.signs import draw_sign
from mapstore.taxonomy import SIGN_CLASSES


def pasted(rng, frame, cls):
    """``frame`` with one drawn ``cls`` sign pasted above the road, and the plate's own box."""
    img = frame.copy()
    H, W = img.shape[:2]
    s = int(rng.integers(14, 56))
    x, y = int(rng.integers(0, W - s)), int(rng.integers(0, int(0.6 * H) - s))
    return img, paste_sign(rng, img, draw_sign(cls, 64), x, y, s)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("world")
    ap.add_argument("--weights", action="append", help="detectors to compare (default: the shipped one)")
    ap.add_argument("--per-class", type=int, default=12)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    frames = [scaled(f, SPOT_WIDTH)[0] for f in video_frame_list(f"{a.world}/day1/video.mp4", every=10)]
    names = a.weights or [None]
    dets = [detector_mod.load_detector(w) for w in names]
    for w, d in zip(names, dets):
        if getattr(d, "box_net", None) is None:
            ap.error(f"{w or 'the default detector'} has no box refiner")
    moved, redrawn = {}, [{} for _ in dets]
    for cls in SIGN_CLASSES:
        for _ in range(a.per_class):
            img, truth = pasted(rng, frames[int(rng.integers(len(frames)))], cls)
            if truth is None:   # warped out of sight
                continue
            box = jitter_box(rng, truth)
            moved.setdefault(cls, []).append(detector_mod.box_iou(truth, box))
            for d, out in zip(dets, redrawn):
                out.setdefault(cls, []).append(detector_mod.box_iou(truth, detector_mod.refine_boxes(d.box_net, img,
                                                                                                     [box])[0]))
    cols = [str(w or "default")[-16:] for w in names]
    print(f"{'class':58s} {'moved':>6s} " + " ".join(f"{c:>16s}" for c in cols))
    for cls in SIGN_CLASSES:
        print(f"{cls:58s} {np.mean(moved[cls]):6.2f} " + " ".join(f"{np.mean(o[cls]):16.2f}" for o in redrawn))
    every = [np.mean(sum(o.values(), [])) for o in redrawn]
    print(f"{'all':58s} {np.mean(sum(moved.values(), [])):6.2f} " + " ".join(f"{v:16.2f}" for v in every))
    print("result: " + " ".join(f"iou_{i}={v:.3f}" for i, v in enumerate(every)))


if __name__ == "__main__":
    main()
