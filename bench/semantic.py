"""build-map's time and memory as the point cloud grows: 1x, 4x and 16x the points of a real store.

    python bench/build_map.py [STORE]      (default out/demo/map.gpkg, made by `make demo`)

The store's own model is the 1x case. For 4x and 16x every image's
observations are repeated with new point ids (and the 3D points copied with
a few centimetres of jitter), so the labelling pass reads the same
probability maps and does k times the per-point work, and clustering sees
k times the sign points. Prints seconds and peak traced memory a run, and
ratios against 1x. Memory should grow with the points, not with images x
image size: the probability maps are streamed one frame at a time.
"""

import argparse
import time
import tracemalloc

import numpy as np

from mapstore.stages import build_map
from mapstore.store.colmap import load_model
from mapstore.store.store import Store


def scaled(obs, X, pids, k, rng):
    if k == 1:
        return obs, X, pids
    step = int(pids.max()) + 1
    new_obs = {}
    for name, (xy, pid, size) in obs.items():
        new_obs[name] = (np.tile(xy, (k, 1)), np.concatenate([pid + j * step for j in range(k)]), size)
    Xs = np.vstack([X + (rng.normal(0, 0.03, X.shape) if j else 0) for j in range(k)])
    return new_obs, Xs, np.concatenate([pids + j * step for j in range(k)])


def run(store, rec, obs, X, pids, td=3.0):
    tracemalloc.start()
    t0 = time.perf_counter()
    lab = build_map.label_points(store, obs, pids)
    t1 = time.perf_counter()
    is_sign = (lab["mean_probs"].argmax(axis=1) == build_map.SIGN) & (lab["n_obs"] > 0)
    signs = build_map.sign_clusters(X, lab["votes"], is_sign, td, 3, 2)
    t2 = time.perf_counter()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return dict(label_s=t1 - t0, cluster_s=t2 - t1, peak_mb=peak / 2**20, signs=len(signs),
                sign_points=int(is_sign.sum()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", nargs="?", default="out/demo/map.gpkg")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    with Store.open(a.store) as s:
        rec, _, _ = load_model(s)
        pids = np.array(sorted(rec.points3D.keys()), np.int64)
        X = np.array([rec.points3D[int(p)].xyz for p in pids])
        obs = build_map.observations(rec)
        n_img = len(obs)
        n_obs = sum(len(v[1]) for v in obs.values())
        print(f"store {a.store}: {len(pids)} points, {n_img} images, {n_obs} observations")
        print(f"{'scale':>5} {'points':>9} {'label s':>8} {'cluster s':>9} {'total s':>8} {'peak MB':>8} "
              f"{'time x':>7} {'mem x':>6} {'signs':>6}")
        base = None
        for k in (1, 4, 16):
            o, Xk, pk = scaled(obs, X, pids, k, rng)
            r = run(s, rec, o, Xk, pk)
            tot = r["label_s"] + r["cluster_s"]
            base = base or (tot, r["peak_mb"])
            print(f"{k:>4}x {len(pk):>9} {r['label_s']:>8.2f} {r['cluster_s']:>9.2f} {tot:>8.2f} {r['peak_mb']:>8.1f} "
                  f"{tot / base[0]:>7.2f} {r['peak_mb'] / base[1]:>6.2f} {r['signs']:>6}")


if __name__ == "__main__":
    main()
