"""Reconstruction on the sample world: seconds per frame of each step, and matching modes side by side.

    python bench/reconstruct.py [--world sample_data/world] [--frames 120]
        [--modes sequential,spatial,custom,exhaustive]
    python bench/reconstruct.py --lengths 300,1000,3000 [--mappers incremental,single,global] [--fps 5] [--seed 931]

With --lengths: how reconstruction grows with the drive. Each length is a fresh street of
`mapstore synth` (a gentle street, 640x360, one day, the seed given: not the sample world), ingested and
reconstructed in a process of its own with each mapper (incremental: mapstore's default, chunks of
CHUNK_FRAMES key frames merged when the drive is longer than 3 of them; single: COLMAP's incremental
mapper in one run, the baseline; global: COLMAP's global mapper); prints seconds per frame of extract, match and
map, the process's peak memory, frames registered and the camera error against the truth, and the
ratio of each length's time per frame to the shortest's (issue 17's aim: at most 1.5x from 0.3 to 3 km).

Ingests the first --frames frames of day 1 into a scratch store, reconstructs
with each matching mode (the first run estimates the focal length; the others
reuse it as a hint so that only matching differs), and prints per-step
seconds per frame, image pairs verified, frames registered and the camera
position error against the world's true poses.
"""

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mapstore.evaluation import geometric as eval_geometric
from mapstore.geometry.chunks import CHUNK_FRAMES
from mapstore.stages import ingest, reconstruct
from mapstore.store.store import Store


def one_length(length, mapper, fps, seed, work):
    """Synthesize, ingest and reconstruct one street (run in a process of its own: its peak memory)."""
    from mapstore.synth.world import synth

    world = Path(work) / f"w{length}"
    done = world / f".bench-seed{seed}-fps{fps}"   # a whole world of these settings (synth writes as it goes)
    if not done.exists():
        shutil.rmtree(world, ignore_errors=True)
        synth(world, seed=seed, length_m=length, days=1, width=640, height=360, fps=fps, labels_every=0,
              route="gentle")
        done.touch()
    store = Path(work) / f"m{length}-{mapper}.gpkg"
    store.unlink(missing_ok=True)
    shutil.rmtree(store.parent / f"{store.stem}_frames", ignore_errors=True)
    with Store.create(store) as s:
        ingest.run(s, world / "day1" / "video.mp4", "day1", "v1", gps=world / "day1" / "track.gpx")
        t0 = time.perf_counter()
        # "single": the incremental mapper in one run however long the drive (the baseline of chunking)
        single = mapper == "single"
        options = reconstruct.ReconstructOptions(mapper="incremental" if single else mapper,
                                                 chunk_frames=0 if single else CHUNK_FRAMES)
        r = reconstruct.run(s, ["day1"], options)
        wall = time.perf_counter() - t0
        truth = eval_geometric.cameras(s, world)
    t = r["timings"]
    return dict(length=length, mapper=mapper, frames=r["frames_total"], registered=r["frames_registered"],
                extract_s=t["extract_s"], match_s=t["match_s"], map_s=t["map_s"], wall_s=wall,
                peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                error_median_m=truth.get("position_error_median_m"), chunks=len(r.get("chunks") or [1]))


def lengths(args):
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or tmp   # --work keeps the synthesized streets for the next run (a 3 km one takes long)
        for length in [int(x) for x in args.lengths.split(",")]:
            for mapper in args.mappers.split(","):
                r = subprocess.run([sys.executable, __file__, "--one", str(length), mapper, str(args.fps),
                                    str(args.seed), work], capture_output=True, text=True)
                if r.returncode != 0:
                    why = (r.stderr.strip().splitlines() or ["no output"])[-1]
                    print(f"{length} m, {mapper}: failed: {why}", flush=True)
                    rows.append(dict(length=length, mapper=mapper, failed=why))
                    continue
                rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
                x = rows[-1]
                print(f"{length} m, {mapper}: {x['registered']}/{x['frames']} frames, {x['wall_s']:.0f} s", flush=True)
    print(f"\nreconstruction against the drive's length (gentle street, seed {args.seed}, 640x360, {args.fps} "
          "frames/s)")
    print(f"{'length':>7}{'mapper':>13}{'chunks':>7}{'frames':>8}{'regist.':>8}"
          f"{'extract s/f':>12}{'match s/f':>10}{'map s/f':>9}"
          f"{'total s/f':>10}{'vs first':>9}{'peak MB':>9}{'cam err m':>10}")
    first = {}
    for x in rows:
        if "failed" in x:
            print(f"{x['length']:>7}{x['mapper']:>13}{'':>7}  failed: {x['failed'][:90]}")
            continue
        per = x["wall_s"] / x["frames"]
        first.setdefault(x["mapper"], per)
        err = x["error_median_m"]
        print(f"{x['length']:>7}{x['mapper']:>13}{x.get('chunks', 1):>7}{x['frames']:>8}{x['registered']:>8}"
              f"{x['extract_s'] / x['frames']:>12.3f}"
              f"{x['match_s'] / x['frames']:>10.3f}{x['map_s'] / x['frames']:>9.3f}{per:>10.3f}"
              f"{per / first[x['mapper']]:>8.2f}x{x['peak_mb']:>9.0f}{err if err is not None else float('nan'):>10.2f}")
    growth = []   # the longest drive's time per frame over the shortest's, per mapper (failed: none)
    for m in args.mappers.split(","):
        ok = [x for x in rows if x["mapper"] == m]
        if len(ok) >= 2 and all("failed" not in x for x in ok):
            growth.append(f"growth_{m}={(ok[-1]['wall_s'] / ok[-1]['frames']) / first[m]:.2f}")
        else:
            growth.append(f"growth_{m}=failed" if any("failed" in x for x in ok) else f"growth_{m}=none")
    growth = " ".join(growth)
    print(f"result: lengths={args.lengths} {growth}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", type=Path, default=Path("sample_data/world"))
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--modes", default="sequential,spatial,custom,exhaustive")
    ap.add_argument("--lengths", help="metres of street, comma-separated: reconstruction against the drive's length")
    ap.add_argument("--mappers", default="incremental",
                    help="incremental (chunked when long, the default), single (incremental in one run), global")
    ap.add_argument("--fps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=931)
    ap.add_argument("--work", help="a folder to keep the synthesized streets in (reused when there)")
    ap.add_argument("--one", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        length, mapper, fps, seed, work = args.one
        print(json.dumps(one_length(int(length), mapper, int(fps), int(seed), work)))
        return
    if args.lengths:
        return lengths(args)
    rows = []
    focal = None
    with tempfile.TemporaryDirectory() as d:
        for mode in args.modes.split(","):
            s = Store.create(Path(d) / f"{mode}.gpkg")
            ingest.run(s, args.world / "day1" / "video.mp4", "day1", "v1", gps=args.world / "day1" / "track.gpx")
            with s.stage("trim") as w:  # keep the first N frames
                w.remove_where("frames", "frame_index >= ?", (args.frames,))
            r = reconstruct.run(s, ["day1"], reconstruct.ReconstructOptions(matching=mode, focal_px=focal))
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
    ratios = ", ".join(f"{m} {r['timings']['match_s'] / base:.2f}x" for m, r in rows)
    print("matching time ratio to " + rows[0][0] + ": " + ratios)


if __name__ == "__main__":
    main()
