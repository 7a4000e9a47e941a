"""Reconstruction on the sample world: seconds per frame of each step, and matching modes side by side.

    python bench/reconstruct.py [--world sample_data/world] [--frames 120] [--modes sequential,spatial,custom,exhaustive]

Ingests the first --frames frames of day 1 into a scratch store, reconstructs
with each matching mode (the first run estimates the focal length; the others
reuse it as a hint so that only matching differs), and prints per-step
seconds per frame, image pairs verified, frames registered and the camera
position error against the world's true poses.
"""

import argparse
import tempfile
from pathlib import Path

from mapstore.evaluation import geometric as eval_geometric
from mapstore.stages import ingest, reconstruct
from mapstore.store.store import Store


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", type=Path, default=Path("sample_data/world"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--modes", default="sequential,spatial,custom,exhaustive")
    args = ap.parse_args()
    rows = []
    focal = None
    with tempfile.TemporaryDirectory() as d:
        for mode in args.modes.split(","):
            s = Store.create(Path(d) / f"{mode}.gpkg")
            ingest.run(s, args.world / "day1" / "video.mp4", "day1", "v1", gps=args.world / "day1" / "track.gpx")
            with s.stage("trim") as w:  # keep the first N frames
                w.remove_where("frames", "frame_index >= ?", (args.frames,))
            r = reconstruct.run(s, ["day1"], matching=mode, focal_px=focal)
            r["truth"] = eval_geometric.cameras(s, args.world)
            if focal is None:
                focal = r["focal"]["day1"]["refined_focal_px"]
            rows.append((mode, r))
            s.close()
    n = args.frames
    print(f"reconstruction benchmark, sample world day 1, first {n} frames")
    print(f"{'matching':<12}{'extract s/f':>12}{'match s/f':>11}{'focal s/f':>11}{'map s/f':>9}{'pairs':>8}"
          f"{'registered':>12}{'reproj px':>10}{'georeg med m':>13}{'truth med m':>12}")
    for mode, r in rows:
        t = r["timings"]
        print(f"{mode:<12}{t['extract_s'] / n:>12.3f}{t['match_s'] / n:>11.3f}{t['focal_s'] / n:>11.3f}"
              f"{t['map_s'] / n:>9.3f}{r['matched_pairs']:>8}{r['frames_registered']:>7}/{r['frames_total']:<4}"
              f"{r['mean_reprojection_error_px']:>10.2f}{r['georegistration']['residual_median_m']:>13.2f}"
              f"{r['truth'].get('position_error_median_m', float('nan')):>12.2f}")
    base = rows[0][1]["timings"]["match_s"]
    print("matching time ratio to " + rows[0][0] + ": " + ", ".join(f"{m} {r['timings']['match_s'] / base:.2f}x" for m, r in rows))


if __name__ == "__main__":
    main()
