"""The whole real-time layer's speed on this machine: frames/s at the drive's resolution, and each step's time.

    python bench/realtime.py [STORE] [--drive day2] [--frames 120] [--every 10]

STORE (default out/demo/map.gpkg, made by `make demo`) must hold a geometric
model, a trained localizer and the ingested drive. Per frame: read the frame,
camera pose (registration every N frames, KLT tracking between), segmenter +
detector, and the localizer where there are detections. Runs the chain
twice on the same frames: one step after another, then with the pose on one
thread and perception on another (they are independent until the 3D
position, and both release Python's lock in their native code). The paper
ran at 5 frames/s on an RTX 3070.
"""

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

from mapstore.geometry.registration import PoseEstimator, Reference, quiet_colmap
from mapstore.perception import localizer as loc
from mapstore.perception.detector import Detector
from mapstore.perception.nets import for_inference
from mapstore.perception.segmenter import Segmenter
from mapstore.store.store import Store
from mapstore.taxonomy import SEG_SIGN


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", nargs="?", default="out/demo/map.gpkg")
    ap.add_argument("--drive", default="day2")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--fast", action="store_true", help="the detector's fast proposals (mapstore detect --fast)")
    a = ap.parse_args()
    quiet_colmap()
    with Store.open(a.store) as s:
        ref = Reference(s)
        net, card = loc.load(s)
        net = for_inference(net)  # as observe runs it
        frames = s.read("frames", where="drive = ?", args=(a.drive,)).sort_values("frame_index").head(a.frames)
        gps = np.column_stack(ref.frame.to_local(frames.geometry.x.to_numpy(), frames.geometry.y.to_numpy(),
                                                 frames.geometry.apply(lambda g: g.z).to_numpy()))
        paths = [str(s.root / p) for p in frames["image"]]
    seg, det = Segmenter(), Detector(fast=a.fast)
    first = cv2.imread(paths[0])
    h, w = first.shape[:2]
    seg.probabilities([first])  # warm up

    def run(overlap):
        poser = PoseEstimator(ref, w, h, every=a.every)
        t = dict(read=0.0, pose=0.0, perceive=0.0, localize=0.0)

        def pose_step(k, img):
            t0 = time.perf_counter()
            heading = gps[min(k + 3, len(gps) - 1)] - gps[max(k - 3, 0)]
            p = poser.pose(k, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), gps[k], heading)
            t["pose"] += time.perf_counter() - t0
            return p

        def perceive_step(img):
            t0 = time.perf_counter()
            p = seg.probabilities([img])[0]
            d = det.detect(img, p[SEG_SIGN])
            t["perceive"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if d:
                loc.predict(net, [img])
            t["localize"] += time.perf_counter() - t0
            return d

        start = time.perf_counter()
        n_det = 0
        with ThreadPoolExecutor(max_workers=2) as pool:
            for k, p in enumerate(paths):
                t0 = time.perf_counter()
                img = cv2.imread(p)
                t["read"] += time.perf_counter() - t0
                if overlap:
                    fp = pool.submit(pose_step, k, img)
                    d = perceive_step(img)
                    fp.result()
                else:
                    pose_step(k, img)
                    d = perceive_step(img)
                n_det += len(d)
        wall = time.perf_counter() - start
        return wall, t, dict(poser.counts), n_det

    print(f"real-time layer benchmark: {len(paths)} frames {w}x{h} of {a.drive}, registration every {a.every} frames, "
          f"detector {'fast' if a.fast else 'default'}, "
          f"torch {torch.__version__} with {torch.get_num_threads()} threads")
    rows = []
    for name, overlap in (("one step after another", False), ("pose beside perception", True)):
        wall, t, counts, n_det = run(overlap)
        rows.append((name, wall))
        print(f"\n{name}: {len(paths) / wall:.2f} frames/s ({1000 * wall / len(paths):.0f} ms a frame), "
              f"{n_det} detections, poses {counts}")
        for k, v in t.items():
            print(f"  {k:<10} {1000 * v / len(paths):7.1f} ms/frame")
    print(f"\noverlap speed-up: {rows[0][1] / rows[1][1]:.2f}x; the paper: 5 frames/s on an RTX 3070 "
          f"-> {len(paths) / rows[1][1] / 5:.2f}x of it")


if __name__ == "__main__":
    main()
