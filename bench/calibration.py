"""Self-calibration on cameras and streets it was not tuned to (issue 15): a battery of synthetic worlds
(gentle bends, no corner sharper than 30 degrees over 20 m; fields of view 50 to 120 degrees, the wide
ones with barrel distortion; 5 and 10 frames/s), each reconstructed by the CLI without ``--focal-px``,
then once with the true focal given.

    python bench/calibration.py [--work out/calibration] [--width 640] [--length-m 200] [--only NAME]
    python bench/calibration.py --battery sizes [--only NAME]

``--battery sizes`` (issue 44): ten worlds at the sizes dashcams record, 1280x720 and 1920x1080, 45 to 120
degrees, and GPS of 3 m noise with a 3 m bias drifting under it (seeds 401-410, chosen before any run).
Its aim: the focal within 3 % on every world, and a camera error at most 1.25x that of the same drive
with the true focal given (the ``ratio`` column).

Per world: frames registered, the focal found against the truth (%), whether the model was mapped with
the focal fixed, the GPS residual and the camera position error against truth (before ``georegister``),
and, with ``--focal-px`` set to the truth, the stored focal's distance from it. The worlds are generated
into --work (kept between runs; seeds 301-305, none of them used to choose a setting). The last line is for
scripts: ``result: worlds=... focal_within_3pct=... camera_median_m_max=... given_focal_kept=...``.
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

# name, seed, horizontal fov (pinhole), k1, frames/s
BATTERY = [
    ("fov50", 301, 50, 0.0, 10),
    ("fov65", 302, 65, 0.0, 5),
    ("fov80", 303, 80, 0.0, 10),
    ("fov100_k1", 304, 100, -0.05, 10),
    ("fov120_k1", 305, 120, -0.03, 5),
]


# name, seed, horizontal fov (pinhole), k1, frames/s, width (16:9)
SIZES = [
    ("hd45", 401, 45, 0.0, 10, 1280),
    ("hd62", 402, 62, 0.0, 10, 1280),
    ("hd75", 403, 75, 0.0, 5, 1280),
    ("hd90", 404, 90, 0.0, 10, 1280),
    ("hd105_k1", 405, 105, -0.04, 10, 1280),
    ("hd120_k1", 406, 120, -0.03, 5, 1280),
    ("fhd50", 407, 50, 0.0, 10, 1920),
    ("fhd70", 408, 70, 0.0, 5, 1920),
    ("fhd95_k1", 409, 95, -0.03, 10, 1920),
    ("fhd115_k1", 410, 115, -0.04, 10, 1920),
]
SIZES_GPS = ("--gps-noise-m", 3, "--gps-bias-m", 3)


def mapstore(*args):
    exe = Path(sys.executable).parent / "mapstore"
    return subprocess.run([str(exe) if exe.exists() else shutil.which("mapstore"), *map(str, args)],
                          capture_output=True, text=True)


def reconstruct(gpkg, world, *extra):
    r = mapstore("reconstruct", gpkg, "--drive", "day1", "--json", "-q", "--truth", world, *extra)
    if r.returncode:
        return dict(failed=r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}")
    return json.loads(r.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="out/calibration")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--length-m", type=float, default=200.0)
    ap.add_argument("--only", default=None)
    ap.add_argument("--battery", choices=("fov", "sizes"), default="fov",
                    help="fov: seeds 301-305 at --width; sizes: seeds 401-410 at 1280 and 1920 px wide")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    battery = ([(*b, args.width) for b in BATTERY] if args.battery == "fov" else SIZES)
    gps = SIZES_GPS if args.battery == "sizes" else ()
    for name, seed, fov, k1, fps, width in battery:
        if args.only and name != args.only:
            continue
        world = work / name
        if not (world / "world.json").exists():
            r = mapstore("synth", world, "--seed", seed, "--days", 1, "--route", "gentle", "--fov-deg", fov,
                         "--k1", k1, "--fps", fps, "--width", width, "--height", width * 9 // 16,
                         "--length-m", args.length_m, "--labels-every", 0, *gps, "--overwrite", "-q")
            if r.returncode:
                sys.exit(r.stderr)
        true_f = json.loads((world / "world.json").read_text())["cameras"]["day1"]["fx"]
        gpkg = work / f"{name}.gpkg"
        gpkg.unlink(missing_ok=True)
        mapstore("init", gpkg)
        mapstore("ingest", gpkg, world / "day1" / "video.mp4", "--gps", world / "day1" / "track.gpx",
                 "--drive", "day1", "--vehicle", "v1", "-q")
        est = reconstruct(gpkg, world)
        given = reconstruct(gpkg, world, "--focal-px", true_f)
        row = dict(world=name, width=width, fov=fov, k1=k1, fps=fps, true_f=true_f)
        if "failed" in est:
            row.update(failed=est["failed"])
        else:
            f = est["focal"]["day1"]
            found = f.get("refined_focal_px", f["focal_px"])
            row.update(registered=f"{est['frames_registered']}/{est['frames_total']}",
                       focal_err=(found - true_f) / true_f, fixed=est["focal_fixed"],
                       residual=est["georegistration"]["residual_median_m"],
                       camera=est["truth"].get("position_error_median_m"), warnings=len(est["warnings"]))
        if "failed" not in given:
            g = given["focal"]["day1"]
            row["given_err"] = (g.get("refined_focal_px", g["focal_px"]) - true_f) / true_f
            row["given_camera"] = given["truth"].get("position_error_median_m")
            if row.get("camera") is not None and row["given_camera"]:
                row["ratio"] = row["camera"] / row["given_camera"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    print()
    print("| world | width | fov | k1 | fps | registered | focal error | fixed | GPS residual m | camera error m | "
          "given focal: stored error | camera error m | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        head = f"| {r['world']} | {r['width']} | {r['fov']} | {r['k1']} | {r['fps']} |"
        if "failed" in r:
            print(f"{head} failed: {r['failed']} | | | | | | | |")
            continue
        print(f"{head} {r['registered']} | {r['focal_err']:+.1%} | {r['fixed']} | {r['residual']:.2f} | "
              f"{r['camera']:.2f} | {r.get('given_err', float('nan')):+.2%} | "
              f"{r.get('given_camera', float('nan')):.2f} | {r.get('ratio', float('nan')):.2f} |")
    ok = [r for r in rows if "failed" not in r]
    print(f"result: worlds={len(rows)} reconstructed={len(ok)} "
          f"focal_within_3pct={sum(abs(r['focal_err']) < 0.03 for r in ok)} "
          f"camera_median_m_max={max((r['camera'] for r in ok), default=float('nan')):.2f} "
          f"given_focal_kept={sum(abs(r.get('given_err', 1)) < 0.01 for r in rows)} "
          f"camera_ratio_max={max((r['ratio'] for r in ok if 'ratio' in r), default=float('nan')):.2f}")


if __name__ == "__main__":
    main()
