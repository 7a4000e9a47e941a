"""The whole real-time layer's speed on this machine: frames/s at the drive's resolution, and each step's time.

    python bench/realtime.py [STORE] [--drive day2] [--frames 120] [--every 10] [--chain both|baseline|new]

STORE (default out/demo/map.gpkg, made by `make demo`) must hold a geometric
model, a trained localizer and the ingested drive. Per frame: read the frame,
camera pose (registration every N frames, KLT tracking between), segmenter +
detector, and the localizer where there are detections. Two chains on the
same frames, side by side in one run (``--repeat`` times each, taking turns;
the fastest run of each counts):

- baseline: the chain of before issue 17, one step after another, SIFT on
  the full frame, torch's two threads inside each network;
- new: registration's SIFT on the frame scaled to 640 px wide
  (registration.REGISTER_WIDTH, as `observe` runs it); the detector's box
  classifier in bfloat16 where the CPU runs it natively (as `detect` runs it);
  the pose chain on the main thread while two workers take whole frames
  through perception and the localizer, one torch thread each (a frame's
  perception needs nothing of another frame's, and the small networks use one
  core better than two).

Prints frames/s, each part's busy time a frame, the camera position error
against the world's true poses where it has them (--world), and a last line
for scripts. The paper ran at 5 frames/s on an RTX 3070.
"""

import argparse
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import torch

from mapstore.evaluation import truth as eval_truth
from mapstore.geo import lon_lat_h
from mapstore.geometry.registration import PoseEstimator, Reference, quiet_colmap
from mapstore.perception import localizer as loc
from mapstore.perception.detector import Detector
from mapstore.perception.nets import for_inference
from mapstore.perception.segmenter import Segmenter
from mapstore.store.store import Store
from mapstore.taxonomy import SEG_SIGN

IN_FLIGHT = 4   # frames handed to the perception workers ahead of the pose chain


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", nargs="?", default="out/demo/map.gpkg")
    ap.add_argument("--drive", default="day2")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--fast", action="store_true", help="the detector's fast proposals (mapstore detect --fast)")
    ap.add_argument("--chain", choices=["both", "baseline", "new"], default="both")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each chain; the fastest counts (a noisy machine)")
    ap.add_argument("--world", default="sample_data/world", help="a synthetic world whose true poses to compare with")
    a = ap.parse_args()
    quiet_colmap()
    with Store.open(a.store) as s:
        ref = Reference(s)
        net = for_inference(loc.load(s)[0])  # as observe runs it
        frames = s.read("frames", where="drive = ?", args=(a.drive,)).sort_values("frame_index").head(a.frames)
        gps = np.column_stack(ref.frame.to_local(*lon_lat_h(frames.geometry)))
        paths = [str(s.root / p) for p in frames["image"]]
    truth = None
    rows = {r["time"]: r for r in eval_truth.poses(a.world, a.drive)}   # evaluation only: the chains never see it
    if rows and all(t in rows for t in frames["time"]):
        ll = np.array([[float(rows[t][k]) for k in ("lon", "lat", "height")] for t in frames["time"]])
        truth = np.column_stack(ref.frame.to_local(ll[:, 0], ll[:, 1], ll[:, 2]))
    seg = Segmenter()
    dets = {"baseline": Detector(fast=a.fast, bf16=False), "new": Detector(fast=a.fast)}
    first = cv2.imread(paths[0])
    h, w = first.shape[:2]
    threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    seg.probabilities([first])  # warm up

    def headings(k):
        return gps[min(k + 3, len(gps) - 1)] - gps[max(k - 3, 0)]

    tally = threading.Lock()

    def perceive(img, t, det):
        t0 = time.perf_counter()
        p = seg.probabilities([img])[0]
        d = det.detect(img, p[SEG_SIGN])
        t1 = time.perf_counter()
        if d:
            loc.predict(net, [img])
        with tally:   # two workers add to the same totals
            t["perceive"] += t1 - t0
            t["localize"] += time.perf_counter() - t1
        return d

    def baseline():
        torch.set_num_threads(threads)
        poser = PoseEstimator(ref, w, h, every=a.every, register_width=None)
        t = dict(read=0.0, pose=0.0, perceive=0.0, localize=0.0)
        centres, n_det = [], 0
        start = time.perf_counter()
        for k, p in enumerate(paths):
            t0 = time.perf_counter()
            img = cv2.imread(p)
            t1 = time.perf_counter()
            got = poser.pose(k, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), gps[k], headings(k))
            t["read"] += t1 - t0
            t["pose"] += time.perf_counter() - t1
            centres.append(got[1] if got else np.full(3, np.nan))
            n_det += len(perceive(img, t, dets["baseline"]))
        return time.perf_counter() - start, t, dict(poser.counts), n_det, np.array(centres)

    def new():
        torch.set_num_threads(1)
        cv2.setNumThreads(1)   # OpenCV's own parallel loops would fight the workers for the same two cores
        poser = PoseEstimator(ref, w, h, every=a.every)
        t = dict(read=0.0, pose=0.0, perceive=0.0, localize=0.0)
        centres, n_det = [], 0
        pending = deque()
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=2) as pool:
            for k, p in enumerate(paths):
                t0 = time.perf_counter()
                img = cv2.imread(p)
                t["read"] += time.perf_counter() - t0
                pending.append(pool.submit(perceive, img, t, dets["new"]))
                t0 = time.perf_counter()
                got = poser.pose(k, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), gps[k], headings(k))
                t["pose"] += time.perf_counter() - t0
                centres.append(got[1] if got else np.full(3, np.nan))
                while len(pending) > IN_FLIGHT or (pending and pending[0].done()):
                    n_det += len(pending.popleft().result())
            n_det += sum(len(f.result()) for f in pending)
        torch.set_num_threads(threads)
        cv2.setNumThreads(cv_threads)
        return time.perf_counter() - start, t, dict(poser.counts), n_det, np.array(centres)

    chains = {"baseline": baseline, "new": new}
    names = list(chains) if a.chain == "both" else [a.chain]
    best = {}
    for _ in range(a.repeat):
        for name in names:   # taking turns
            r = chains[name]()
            if name not in best or r[0] < best[name][0]:
                best[name] = r

    n = len(paths)
    print(f"real-time layer benchmark: {n} frames {w}x{h} of {a.drive}, registration every {a.every} frames, "
          f"detector {'fast' if a.fast else 'default'} (new chain's classifier: "
          f"{'bfloat16' if dets['new'].bf16 else 'float32'}), torch {torch.__version__}, {threads} threads, "
          f"best of {a.repeat}")
    print(f"\n{'':<26}" + "".join(f"{k:>12}" for k in names))
    print(f"{'frames/s':<26}" + "".join(f"{n / best[k][0]:>12.2f}" for k in names))
    print(f"{'ms a frame (wall)':<26}" + "".join(f"{1000 * best[k][0] / n:>12.1f}" for k in names))
    for part in ("read", "pose", "perceive", "localize"):
        cells = "".join(f"{1000 * best[k][1][part] / n:>12.1f}" for k in names)
        print(f"{'  ' + part + ' (busy ms a frame)':<26}" + cells)
    print(f"{'detections':<26}" + "".join(f"{best[k][3]:>12}" for k in names))
    if truth is not None:
        for label, q in (("camera error median (m)", 50), ("camera error p90 (m)", 90)):
            print(f"{label:<26}" + "".join(
                f"{np.nanpercentile(np.linalg.norm(best[k][4] - truth, axis=1), q):>12.3f}" for k in names))
    for k in names:
        print(f"poses, {k}: {best[k][2]}")
    fps = {k: n / best[k][0] for k in names}
    line = " ".join(f"{'fps' if k == 'new' else 'baseline_fps'}={v:.2f}" for k, v in fps.items())
    if len(fps) == 2:
        line += f" speedup={fps['new'] / fps['baseline']:.2f}"
    print(f"the paper: 5 frames/s on an RTX 3070\nresult: {line}")


if __name__ == "__main__":
    main()
