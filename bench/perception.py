"""Perception speed on this machine: milliseconds per 1280x720 frame, the default pair (the detector and
segmenter trained on real frames and synthetic worlds: spotter + classifier, and the segmenter's windowed
sign gate on every box) beside the baseline pair (``synthetic``: the earlier default, colour proposals and
the segmenter trained on synthetic worlds alone), in one run, so the ratio holds whatever the machine.

    python bench/perception.py [--world sample_data/world] [--frames 40]

Each pair: the segmenter (batch 1), the detector given the segmenter's sign map, and all that detect does
for a frame (the windowed gate too, where the segmenter has one). The paper's detector took 60 ms a frame
on an RTX 3070. The last line is for scripts:
``result: pair_ms=... baseline_pair_ms=... pair_vs_baseline=...`` (a time ratio, under 1 is quicker).
"""

import argparse
import time
from pathlib import Path

import cv2
import torch

from mapstore.perception.detector import load_detector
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
    pairs = {"default": (Segmenter(), load_detector()),
             "baseline": (Segmenter("synthetic"), load_detector("synthetic"))}
    k = SEG_SIGN
    rows, per = [], {}
    for name, (seg, det) in pairs.items():
        seg.probabilities(imgs[:2])  # warm up
        det.detect(imgs[0], seg.probabilities(imgs[:1])[0][k])

        def timed(step, fn):
            t = time.perf_counter()
            fn()
            dt = time.perf_counter() - t
            rows.append((f"{name}: {step}", 1000 * dt / len(imgs)))
            return 1000 * dt / len(imgs)

        probs = []
        timed("segmenter", lambda: [probs.extend(seg.probabilities([f])) for f in imgs])
        timed(f"detector ({det.card.get('model', '?')})", lambda: [det.detect(f, p[k]) for f, p in zip(imgs, probs)])
        def frame(f, seg=seg, det=det):
            p = seg.probabilities([f])[0]
            found = det.detect(f, p[k])
            seg.box_supports(f, p, [d.box for d in found])   # None without a windowed gate

        per[name] = timed("segmenter + detector + gate", lambda: [frame(f) for f in imgs])
    h, w = imgs[0].shape[:2]
    print(f"perception benchmark: {len(imgs)} frames {w}x{h}, torch {torch.__version__}, {torch.get_num_threads()} "
          "threads")
    print(f"{'step':<72}{'ms/frame':>10}")
    for step, ms in rows:
        print(f"{step:<72}{ms:>10.1f}")
    ratio = per["default"] / per["baseline"]
    print(f"default pair vs baseline (synthetic) pair: {ratio:.2f}x the time; vs the paper's 60 ms detector: "
          f"{per['default'] / 60:.2f}x")
    print(f"result: pair_ms={per['default']:.1f} baseline_pair_ms={per['baseline']:.1f} pair_vs_baseline={ratio:.3f}")


if __name__ == "__main__":
    main()
