"""The whole job on one world, stage after stage, as ``mapstore demo`` runs it.

The stages are listed in order in ``STAGES``; each calls one library
function. Stages that later issues add (reconstruct, detect, build-map,
observe, detect-changes, promote, evaluate) plug in here.
"""

import shutil
from pathlib import Path

from . import changes, detect, evaluation, georegister, ingest, localizer, realtime, reconstruct, semantic
from .diff import diff, dumps, to_geojson, to_text
from .errors import BadInput, StoreExists
from .export import export
from .plots import plot_before_after, plot_geometric, plot_signs
from .webmap import web_map
from .store import Store


def _ingest(store, world, day, progress):
    d = world / f"day{day}"
    track = d / ("track.gpx" if day == 1 else "track.nmea")
    return ingest.run(store, d / "video.mp4", f"day{day}", f"vehicle-{day}", gps=track, progress=progress)


def run_demo(outdir, world, overwrite=False, progress=None, say=None, reconstructing=True, evaluate=True):
    """Run every stage that exists on ``world`` into ``outdir``; returns a dict of what was made.

    ``evaluate`` compares with the world's truth (synthetic worlds only), after the stages ran.
    """
    outdir, world = Path(outdir), Path(world)
    say = say or (lambda msg: None)
    if not (world / "world.json").exists():
        raise BadInput(f"{world} is not a mapstore world (no world.json); generate one with: mapstore synth {world}")
    if outdir.exists() and any(outdir.iterdir()):
        if not overwrite:
            raise StoreExists(f"{outdir} is not empty; pass --overwrite to replace it")
        shutil.rmtree(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / "map.gpkg"
    out = {"store": str(path)}
    with Store.create(path) as store:
        say(f"init: created {path}")
        for day in (1, 2):
            if not (world / f"day{day}" / "video.mp4").exists():
                continue
            r = _ingest(store, world, day, progress)
            say(f"ingest day{day}: {r['frames']} frames, start {r['start_time']} ({r['start_time_from']}), "
                f"GPS {r['gps_source']}")
        if reconstructing:
            r = reconstruct.run(store, ["day1"], truth=world if evaluate else None, progress=progress)
            g = r["georegistration"]
            say(f"reconstruct day1: {r['frames_registered']}/{r['frames_total']} reference frames, "
                f"{r['points']} points, {r['mean_reprojection_error_px']:.2f} px, focal "
                f"{r['focal']['day1'].get('refined_focal_px', 0):.0f} px ({r['focal']['day1']['method']}), "
                f"geo-registration median {g['residual_median_m']:.2f} m")
            if evaluate and r.get("truth", {}).get("matched"):
                say(f"evaluate: camera position error median {r['truth']['position_error_median_m']:.2f} m, "
                    f"90th percentile {r['truth']['position_error_p90_m']:.2f} m")
            out["reconstruct"] = r
            later = [d for d in ("day2",) if (world / d / "video.mp4").exists()]
            if later:
                g = georegister.run(store, later, truth=world if evaluate else None, progress=progress)
                c = g["correction_enu_m"]
                say(f"georegister with {', '.join(later)}'s GPS: moved the model {c[0]:+.2f} E, {c[1]:+.2f} N, "
                    f"{c[2]:+.2f} U m (mean of {g['drives_used']} drives)")
                t = g.get("truth")
                if t and t["after"].get("matched"):
                    say(f"evaluate: camera position error median {t['before']['position_error_median_m']:.2f} m -> "
                        f"{t['after']['position_error_median_m']:.2f} m")
                out["georegister"] = g
            plot_geometric(store, outdir / "geometric.png", truth_dir=world if evaluate else None)
            say(f"picture: {outdir / 'geometric.png'}")
            d = detect.run(store, "day1", progress=progress)
            say(f"detect day1: {d['detections']} sign detections in {d['frames']} frames, "
                f"{len(d['per_class'])} classes")
            out["detect"] = d
            m = semantic.run(store, truth=world if evaluate else None, progress=progress)
            say(f"build-map: {m['signs']} signs from {m['sign_points']} sign points of {m['points']}")
            t = m.get("truth")
            if t and t.get("true"):
                say(f"evaluate: {t['found']}/{t['true']} signs found, {t['false']} false, localization error "
                    f"median {t.get('error_median_m', float('nan')):.2f} m")
            out["build_map"] = m
            plot_signs(store, outdir / "semantic.png", truth=world if evaluate else None,
                       title=f"semantic layer after day 1: {m['signs']} signs")
            say(f"picture: {outdir / 'semantic.png'}")
            before = store.head()
            card = localizer.run_train(store, progress=progress)
            e = {row["range"]: row for row in card["evaluation"]}
            say("train localizer: " + ", ".join(f"{k} depth {v['depth_rel']:.0%}" for k, v in e.items() if v["n"]))
            if (world / "day2" / "video.mp4").exists():
                d2 = detect.run(store, "day2", progress=progress)
                say(f"detect day2: {d2['detections']} sign detections in {d2['frames']} frames")
                o = realtime.run(store, "day2", truth=world if evaluate else None, progress=progress)
                c = o["pose_counts"]
                say(f"observe day2: {o['frames_posed']}/{o['frames']} frames posed ({c.get('method1', 0)} registered, "
                    f"{c.get('tracked', 0)} tracked, {c.get('method2', 0)} propagated), {o['signs']} signs observed")
                out["observe"] = o
                ch = changes.detect_changes(store, "day2")
                say("detect-changes day2: " + (", ".join(f"{n} {k}" for k, n in sorted(ch["events"].items()))
                                               or "no changes") + f"; {ch['confirmed']} signs confirmed")
                out["changes"] = ch
                # one vehicle on one day is all the sample world has: the demo promotes on that evidence
                pr = changes.promote(store, min_vehicles=1, min_days=1)
                say("promote (1 vehicle, 1 day): " + (", ".join(f"{n} {k}" for k, n in sorted(pr["promoted"].items()))
                                                        or "nothing"))
                out["promote"] = pr
                plot_before_after(store, outdir / "changes.png", before, truth=world if evaluate else None)
                say(f"picture: {outdir / 'changes.png'}")
                web_map(store, outdir / "map.html")
                say(f"web map: {outdir / 'map.html'}")
                for layer in ("semantic_signs", "changes"):
                    n = export(store, layer, outdir / f"{layer}.geojson")
                    say(f"export: {n} {layer} to {outdir / (layer + '.geojson')}")
                if evaluate:
                    r = evaluation.evaluate(store, world)
                    (outdir / "evaluation.txt").write_text(evaluation.to_text(r) + "\n")
                    (outdir / "evaluation.json").write_text(dumps(r))
                    say("evaluate:\n" + evaluation.to_text(r))
                    out["evaluation"] = r
        since, until, diffs = diff(store, 0)
        (outdir / "diff_since_0.txt").write_text(to_text(since, until, diffs, limit=5) + "\n")
        (outdir / "diff_since_0.geojson").write_text(dumps(to_geojson(since, until, diffs)))
        n = export(store, "frames", outdir / "frames.geojson")
        say(f"export: {n} frames to {outdir / 'frames.geojson'}")
        out["versions"] = [(v["id"], v["command"]) for v in store.versions()]
        out["summary"] = store.summary()
    if (world / "world.png").exists():
        shutil.copy(world / "world.png", outdir / "world.png")
    return out
