"""What the focal search costs the sample world's first drive, side by side in one run.

    python bench/focal_search.py [--world sample_data/world] [--rounds 2] [--baseline REV] [--work out/bench-focal]

Reconstructs day 1 of the world with ``mapstore reconstruct``, each run in a process of its own, in turns:
``search`` (no ``--focal-px``: the focal search runs) and ``given`` (``--focal-px`` the world's true focal:
no search). With ``--baseline REV`` the same two runs are made with the code of that git commit too (a
worktree of it, first on ``PYTHONPATH``), so a change to the search is measured against the search before
it on the same machine in the same minutes. Each run has its own store, ingested by the code it measures.

Prints the wall time of each run and of each step (extract, match, focal search, mapping), frames
registered, the focal found and the camera error against the truth, then the median of each kind and the
ratios. Run it alone: on shared cores every number is larger. The last line is for scripts:
``result: search_s=A given_s=B search_over_given=C [baseline_search_s=D search_over_baseline=E]``.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

REPO = Path(__file__).resolve().parents[1]


def mapstore(src, *args):
    """``mapstore ARGS`` with the code of the source tree ``src`` (this checkout when None)."""
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    r = subprocess.run([sys.executable, "-c", "from mapstore.cli.main import cli; cli()", *map(str, args)],
                       capture_output=True, text=True, env=env, cwd=src or REPO)
    if r.returncode:
        sys.exit(f"mapstore {' '.join(map(str, args[:1]))} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    return r.stdout


def one_run(src, world, work, focal=None):
    gpkg = work / "map.gpkg"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    mapstore(src, "init", gpkg)
    mapstore(src, "ingest", gpkg, world / "day1" / "video.mp4", "--gps", world / "day1" / "track.gpx",
             "--drive", "day1", "--vehicle", "v1", "-q")
    extra = ("--focal-px", focal) if focal else ()
    t = time.perf_counter()
    r = json.loads(mapstore(src, "reconstruct", gpkg, "--drive", "day1", "--json", "-q", "--truth", world, *extra))
    wall = time.perf_counter() - t
    f = r["focal"]["day1"]
    return dict(wall_s=wall, steps=r.get("timings", {}), frames=f"{r['frames_registered']}/{r['frames_total']}",
                focal_px=f.get("refined_focal_px", f["focal_px"]),
                camera_m=r.get("truth", {}).get("position_error_median_m"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", type=Path, default=REPO / "sample_data" / "world")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--baseline", default=None, help="a git commit whose code is measured beside this checkout's")
    ap.add_argument("--work", type=Path, default=REPO / "out" / "bench-focal")
    args = ap.parse_args()
    world = args.world.resolve()
    true_f = json.loads((world / "world.json").read_text())["cameras"]["day1"]["fx"]
    with tempfile.TemporaryDirectory(prefix="mapstore-baseline-") as tmp:
        trees = {"": None}
        if args.baseline:
            tree = Path(tmp) / "tree"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), args.baseline],
                           check=True, capture_output=True)
            # the package maps mapstore.cli and mapstore.schema to the top-level cli/ and schema/ (pyproject's
            # package-dir); links give the worktree's package the same shape on PYTHONPATH
            for name in ("cli", "schema"):
                (tree / "mapstore" / name).symlink_to(Path("..") / name)
            trees["baseline "] = tree
        runs = {}
        try:
            for k in range(args.rounds):
                for tag, src in trees.items():
                    for kind, focal in (("search", None), ("given", true_f)):
                        name = f"{tag}{kind}"
                        r = one_run(src, world, args.work / name.replace(" ", "_"), focal)
                        runs.setdefault(name, []).append(r)
                        steps = " ".join(f"{s}={v:.1f}" for s, v in r["steps"].items())
                        print(f"round {k + 1} {name}: {r['wall_s']:.1f} s ({steps}); {r['frames']} frames, "
                              f"focal {r['focal_px']:.1f} px (true {true_f:.1f}), camera {r['camera_m']:.2f} m",
                              flush=True)
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                               capture_output=True)
    med = {name: median(r["wall_s"] for r in rs) for name, rs in runs.items()}
    print()
    print("| code | focal | reconstruct s (median) | focal search s | camera error m |")
    print("|---|---|---|---|---|")
    for name, rs in runs.items():
        code, kind = (name.split(" ") if " " in name else ("this checkout", name))
        focal_s = median(r["steps"].get("focal_s", 0.0) for r in rs)
        print(f"| {code} | {kind} | {med[name]:.1f} | {focal_s:.1f} | {median(r['camera_m'] for r in rs):.2f} |")
    line = (f"result: search_s={med['search']:.1f} given_s={med['given']:.1f} "
            f"search_over_given={med['search'] / med['given']:.2f}")
    if args.baseline:
        line += (f" baseline_search_s={med['baseline search']:.1f} "
                 f"search_over_baseline={med['search'] / med['baseline search']:.2f}")
    print(line)


if __name__ == "__main__":
    main()
