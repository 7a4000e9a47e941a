"""Perception speed on this machine: milliseconds per 1280x720 frame, the default pair (the detector and
segmenter trained on real frames and synthetic worlds: spotter + classifier, and the segmenter's windowed
sign gate on every box) beside the baseline pair (``synthetic``: the earlier default, colour proposals and
the segmenter trained on synthetic worlds alone), in one run, so the ratio holds whatever the machine.

    python bench/perception.py [--world sample_data/world] [--frames 40] [--rounds 5]

Each pair: the segmenter (batch 1), the detector given the segmenter's sign map, and all that detect does
for a frame (the windowed gate too, where the segmenter has one); each the best of ``--rounds`` rounds, the
two pairs taking turns within a round, so that a slow moment of a shared machine does not fall on one pair
alone. The paper's detector took 60 ms a frame
on an RTX 3070. The last line is for scripts:
``result: pair_ms=... baseline_pair_ms=... pair_vs_baseline=...`` (a time ratio, under 1 is quicker).
"""

import argparse
import time
from pathlib import Path

import cv2
import torch

from mapstore.perception.detector import Detector, load_detector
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
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    imgs = frames(args.world, args.frames)
    pairs = {"default": (Segmenter(), load_detector()),
             "baseline": (Segmenter("synthetic"), load_detector("synthetic"))}
    k = SEG_SIGN
    best = {}
    if pairs["default"][1].bf16:   # what bfloat16 gives, beside
        pairs["default, float32"] = (Segmenter(bf16=False), Detector(bf16=False))
    for seg, det in pairs.values():
        seg.probabilities(imgs[:2])  # warm up
        det.detect(imgs[0], seg.probabilities(imgs[:1])[0][k])

    def timed(key, fn):
        t = time.perf_counter()
        fn()
        ms = 1000 * (time.perf_counter() - t) / len(imgs)
        best[key] = min(best.get(key, ms), ms)

    for _ in range(args.rounds):
        for name, (seg, det) in pairs.items():
            probs = []
            timed((name, "segmenter"),
                  lambda seg=seg, probs=probs: [probs.extend(seg.probabilities([f])) for f in imgs])
            timed((name, f"detector ({det.card.get('model', '?')})"),
                  lambda det=det, probs=probs: [det.detect(f, p[k]) for f, p in zip(imgs, probs)])

            def frame(f, seg=seg, det=det):
                p = seg.probabilities([f])[0]
                found = det.detect(f, p[k])
                seg.box_supports(f, p, [d.box for d in found])   # None without a windowed gate

            timed((name, "segmenter + detector + gate"), lambda frame=frame: [frame(f) for f in imgs])
    rows = [(f"{name}: {step}", ms) for (name, step), ms in best.items()]
    per = {name: best[(name, "segmenter + detector + gate")] for name in pairs}
    h, w = imgs[0].shape[:2]
    print(f"perception benchmark: {len(imgs)} frames {w}x{h}, torch {torch.__version__}, {torch.get_num_threads()} "
          f"threads, best of {args.rounds} rounds; spotter, classifiers and gate in "
          f"{'bfloat16' if pairs['default'][1].bf16 else 'float32'}")
    print(f"{'step':<72}{'ms/frame':>10}")
    for step, ms in rows:
        print(f"{step:<72}{ms:>10.1f}")
    ratio = per["default"] / per["baseline"]
    print(f"default pair vs baseline (synthetic) pair: {ratio:.2f}x the time; vs the paper's 60 ms detector: "
          f"{per['default'] / 60:.2f}x")
    print(f"result: pair_ms={per['default']:.1f} baseline_pair_ms={per['baseline']:.1f} pair_vs_baseline={ratio:.3f}")


if __name__ == "__main__":
    main()
