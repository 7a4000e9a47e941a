"""Perception speed on this machine: milliseconds per 1280x720 frame, and frames/s with batching.

    python bench/perception.py [--world sample_data/world] [--frames 40]

Times the segmenter alone (batch 1 and batch 8), the detector's proposals and
classifier given the segmenter's sign map, and both together, on real frames
of the sample world. The paper's detector took 60 ms a frame on an RTX 3070.
"""

import argparse
import time
from pathlib import Path

import cv2
import torch

from mapstore.perception.detector import Detector, propose
from mapstore.perception.segmenter import Segmenter
from mapstore.taxonomy import SEG_SIGN


def frames(world, n):
    cap = cv2.VideoCapture(str(Path(world) / "day2" / "video.mp4"))
    out = []
    while len(out) < n:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="sample_data/world")
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    imgs = frames(args.world, args.frames)
    seg, det = Segmenter(), Detector()
    k = SEG_SIGN
    seg.probabilities(imgs[:2])  # warm up
    rows = []

    def timed(name, fn, n):
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        rows.append((name, 1000 * dt / n, n / dt))

    timed("segmenter, batch 1", lambda: [seg.probabilities([f]) for f in imgs], len(imgs))
    probs = []
    timed("segmenter, batch 8", lambda: [probs.extend(seg.probabilities(imgs[i:i + 8])) for i in range(0, len(imgs), 8)],
          len(imgs))
    timed("proposals only", lambda: [propose(f, p[k]) for f, p in zip(imgs, probs)], len(imgs))
    timed("detector (proposals + classifier)", lambda: [det.detect(f, p[k]) for f, p in zip(imgs, probs)], len(imgs))
    fast = Detector(fast=True)
    timed("detector --fast (half-res proposals)", lambda: [fast.detect(f, p[k]) for f, p in zip(imgs, probs)],
          len(imgs))

    def both():
        for i in range(0, len(imgs), 8):
            for f, p in zip(imgs[i:i + 8], seg.probabilities(imgs[i:i + 8])):
                det.detect(f, p[k])

    timed("segmenter + detector, batch 8", both, len(imgs))
    h, w = imgs[0].shape[:2]
    print(f"perception benchmark: {len(imgs)} frames {w}x{h}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'step':<36}{'ms/frame':>10}{'frames/s':>10}")
    for name, ms, fps in rows:
        print(f"{name:<36}{ms:>10.1f}{fps:>10.1f}")
    print(f"detector vs the paper's 60 ms/frame (RTX 3070): {rows[3][1] / 60:.2f}x")


if __name__ == "__main__":
    main()
