"""The whole job on one world, stage after stage, as ``mapstore demo`` (and ``run``) walks it.

``STAGES`` is the ordered list of the paper's processing stages as the demo
runs them on a synthetic world: each entry calls one stage's ``run`` (one
version each) and says one line of its report. Evaluation against the world's
truth and the pictures come after a stage, outside it (``Stage.then``), so the
stages themselves never see the truth.
"""

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mapstore.errors import BadInput, StoreExists
from mapstore.evaluation import geometric as eval_geometric
from mapstore.evaluation import report as eval_report
from mapstore.evaluation import signs as eval_signs
from mapstore.outputs.diff import diff, dumps, to_geojson, to_text
from mapstore.outputs.export import export
from mapstore.outputs.plots import plot_before_after, plot_geometric, plot_signs, plot_world
from mapstore.outputs.webmap import web_map
from mapstore.stages import (
    build_map,
    detect,
    detect_changes,
    georegister,
    ingest,
    observe,
    promote,
    reconstruct,
    train_localizer,
)
from mapstore.store.store import Store
from mapstore.synth.world import synth


def synth_world(outdir, **kw):
    """``mapstore synth``: write a world (:func:`mapstore.synth.world.synth`) and its top view ``world.png``."""
    world = synth(outdir, **kw)
    plot_world(outdir, Path(outdir) / "world.png")
    return world


@dataclass
class Walk:
    """What a walk through the stages carries from one to the next."""

    store: Store
    world: Path
    outdir: Path
    progress: Callable = None
    say: Callable = print
    evaluate: bool = True
    out: dict = field(default_factory=dict)
    localizer_epochs: int = 20
    detector: str = None                            # the detect stage's --detector (None: the default)
    segmenter: str = None                           # the detect stage's --segmenter (None: the default)
    first_octave: int = None                        # reconstruct's SIFT octave (None: sift_settings' choice)
    products: dict = field(default_factory=dict)   # what observe computed beyond the store, for evaluation
    geometric_version: int = 0                      # the version reconstruct wrote (georegister's "before")
    map_version: int = 0                            # the version build-map wrote (the change picture's "before")

    def has(self, day):
        return (self.world / day / "video.mp4").exists()

    def measure(self, evaluation):
        """``evaluation()`` against the world's truth, or {} when the walk does not evaluate."""
        return evaluation() if self.evaluate else {}


@dataclass(frozen=True)
class Stage:
    """One stage of the walk: ``run`` calls the stage and returns its report, ``says`` makes its line."""

    key: str                                  # where its report goes in run_demo's result
    run: Callable[[Walk], dict]
    says: Callable[[dict], str]
    when: Callable[[Walk], bool] = lambda w: True
    first: Callable[[Walk], None] = None       # pictures of what the stages before it made
    then: Callable[[Walk, dict], None] = None  # evaluation and pictures after the stage


def _ingest(day):
    def run(w):
        d = w.world / day
        track = d / ("track.gpx" if day == "day1" else "track.nmea")
        return ingest.run(w.store, d / "video.mp4", day, f"vehicle-{day[3:]}", gps=track, progress=w.progress)
    return run


def _after_reconstruct(w, r):
    t = w.measure(lambda: eval_geometric.cameras(w.store, w.world))
    if t.get("matched"):
        w.say(f"evaluate: camera position error median {t['position_error_median_m']:.2f} m, "
              f"90th percentile {t['position_error_p90_m']:.2f} m")
    w.geometric_version = w.store.head()


def _after_georegister(w, g):
    before = w.measure(lambda: eval_geometric.cameras(w.store, w.world, at=w.geometric_version))
    after = w.measure(lambda: eval_geometric.cameras(w.store, w.world))
    if after.get("matched"):
        w.say(f"evaluate: camera position error median {before['position_error_median_m']:.2f} m -> "
              f"{after['position_error_median_m']:.2f} m")


def _geometric_picture(w):
    plot_geometric(w.store, w.outdir / "geometric.png", truth_dir=w.world if w.evaluate else None)
    w.say(f"picture: {w.outdir / 'geometric.png'}")


def _after_build_map(w, m):
    t = w.measure(lambda: eval_signs.semantic_layer(w.store, w.world))
    if t.get("true"):
        w.say(f"evaluate: {t['found']}/{t['true']} signs found, {t['false']} false, localization error "
              f"median {t.get('error_median_m', float('nan')):.2f} m")
    plot_signs(w.store, w.outdir / "semantic.png", truth=w.world if w.evaluate else None,
               title=f"semantic layer after day 1: {m['signs']} signs")
    w.say(f"picture: {w.outdir / 'semantic.png'}")
    w.map_version = w.store.head()


def _after_observe(w, o):
    t = w.out["observe_truth"] = w.measure(lambda: eval_signs.observed(w.products, w.world, "day2"))
    for m, e in t.get("pose", {}).items():
        w.say(f"evaluate: day2 pose {m}: position error median {e['position_error_median_m']:.2f} m, "
              f"orientation {e['orientation_error_median_deg']:.2f} deg ({e['frames']} frames)")


def _after_promote(w, p):
    plot_before_after(w.store, w.outdir / "changes.png", w.map_version, truth=w.world if w.evaluate else None)
    w.say(f"picture: {w.outdir / 'changes.png'}")


def _focal(r):
    f = r["focal"]["day1"]
    return f"{f.get('refined_focal_px', 0):.0f} px ({f['method']})"


def _day2(w):
    return w.has("day2")


def _ingested(r):
    return f"ingest {r['drive']}: {r['frames']} frames, start {r['start_time']} ({r['start_time_from']}), " \
           f"GPS {r['gps_source']}"


STAGES = [
    Stage("ingest_day1", _ingest("day1"), _ingested, when=lambda w: w.has("day1")),
    Stage("ingest_day2", _ingest("day2"), _ingested, when=_day2),
    Stage("reconstruct", lambda w: reconstruct.run(
        w.store, ["day1"], reconstruct.ReconstructOptions(first_octave=w.first_octave), progress=w.progress),
          lambda r: f"reconstruct day1: {r['frames_registered']}/{r['frames_total']} reference frames, "
          f"{r['points']} points, {r['mean_reprojection_error_px']:.2f} px, focal {_focal(r)}, "
          f"geo-registration median {r['georegistration']['residual_median_m']:.2f} m", then=_after_reconstruct),
    Stage("georegister", lambda w: georegister.run(w.store, ["day2"], progress=w.progress),
          lambda g: "georegister with day2's GPS: moved the model {:+.2f} E, {:+.2f} N, {:+.2f} U m, turned it {:+.3f} "
          "degrees (fit to {} drives)".format(*g["correction_enu_m"], g["correction_heading_deg"], g["drives_used"]),
          when=_day2, then=_after_georegister),
    Stage("detect", lambda w: detect.run(w.store, "day1", detector=w.detector, segmenter=w.segmenter,
                                           progress=w.progress),
          lambda d: f"detect day1: {d['detections']} sign detections in {d['frames']} frames, "
          f"{len(d['per_class'])} classes", first=_geometric_picture),
    Stage("build_map", lambda w: build_map.run(w.store, progress=w.progress),
          lambda m: f"build-map: {m['signs']} signs from {m['sign_points']} sign points of {m['points']}",
          then=_after_build_map),
    Stage("train_localizer", lambda w: train_localizer.run(w.store, epochs=w.localizer_epochs, progress=w.progress),
          lambda c: "train localizer: " + ", ".join(f"{row['range']} depth {row['depth_rel']:.0%}"
                                                    for row in c["evaluation"] if row["n"])),
    Stage("detect_day2", lambda w: detect.run(w.store, "day2", detector=w.detector, segmenter=w.segmenter,
                                                progress=w.progress),
          lambda d: f"detect day2: {d['detections']} sign detections in {d['frames']} frames", when=_day2),
    Stage("observe", lambda w: observe.run(w.store, "day2", progress=w.progress, products=w.products),
          lambda o: f"observe day2: {o['frames_posed']}/{o['frames']} frames posed "
          f"({o['pose_counts'].get('method1', 0)} registered, {o['pose_counts'].get('tracked', 0)} tracked, "
          f"{o['pose_counts'].get('method2', 0)} propagated), {o['signs']} signs observed",
          when=_day2, then=_after_observe),
    Stage("changes", lambda w: detect_changes.run(w.store, "day2"),
          lambda c: "detect-changes day2: " + (", ".join(f"{n} {k}" for k, n in sorted(c["events"].items()))
                                               or "no changes") + f"; {c['confirmed']} signs confirmed", when=_day2),
    # one vehicle on one day is all the sample world has: the demo promotes on that evidence
    Stage("promote", lambda w: promote.run(w.store, min_vehicles=1, min_days=1),
          lambda p: "promote (1 vehicle, 1 day): " + (", ".join(f"{n} {k}" for k, n in sorted(p["promoted"].items()))
                                                      or "nothing"), when=_day2, then=_after_promote),
]

def run_demo(outdir, world, overwrite=False, progress=None, say=None, evaluate=True, localizer_epochs=20,
             detector=None, segmenter=None, on_stage=None, first_octave=None):
    """Walk ``STAGES`` on ``world`` into ``outdir``; returns a dict of what was made.

    ``evaluate`` compares with the world's truth (synthetic worlds only), after each stage, outside it;
    ``detector``, ``segmenter``: the detect stage's models (a shipped name such as ``real``, or weights);
    ``first_octave``: reconstruct's SIFT octave (None: :func:`mapstore.geometry.sfm.sift_settings`' choice);
    ``on_stage(key, report)`` is called after each stage's version is written and evaluated (the store is
    closed to writes then: a copy of ``outdir/map.gpkg`` is the store as that stage left it).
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
        w = Walk(store, world, outdir, progress=progress, say=say, evaluate=evaluate,
                 localizer_epochs=localizer_epochs, detector=detector, segmenter=segmenter, first_octave=first_octave)
        for stage in STAGES:
            if not stage.when(w):
                continue
            if stage.first:
                stage.first(w)
            r = stage.run(w)
            say(stage.says(r))
            out[stage.key] = r
            if stage.then:
                stage.then(w, r)
            if on_stage:
                on_stage(stage.key, r)
        if "observe_truth" in w.out:
            out["observe_truth"] = w.out["observe_truth"]
        _outputs(w, out)
    if (world / "world.png").exists():
        shutil.copy(world / "world.png", outdir / "world.png")
    return out


def _outputs(w, out):
    """After the stages: the web map, exports for vendors, the evaluation, the diff since the store began."""
    store, outdir, say = w.store, w.outdir, w.say
    if store.count("semantic_signs"):
        web_map(store, outdir / "map.html")
        say(f"web map: {outdir / 'map.html'}")
        for layer in ("semantic_signs", "changes"):
            n = export(store, layer, outdir / f"{layer}.geojson")
            say(f"export: {n} {layer} to {outdir / (layer + '.geojson')}")
        if w.evaluate and w.has("day2"):
            r = eval_report.evaluate(store, w.world)
            if w.out.get("observe_truth"):
                r["realtime_poses"] = {"day2": w.out["observe_truth"].get("pose", {})}
            (outdir / "evaluation.txt").write_text(eval_report.to_text(r) + "\n")
            (outdir / "evaluation.json").write_text(dumps(r))
            say("evaluate:\n" + eval_report.to_text(r))
            out["evaluation"] = r
    since, until, diffs = diff(store, 0)
    (outdir / "diff_since_0.txt").write_text(to_text(since, until, diffs, limit=5) + "\n")
    (outdir / "diff_since_0.geojson").write_text(dumps(to_geojson(since, until, diffs)))
    n = export(store, "frames", outdir / "frames.geojson")
    say(f"export: {n} frames to {outdir / 'frames.geojson'}")
    out["versions"] = [(v["id"], v["command"]) for v in store.versions()]
    out["summary"] = store.summary()
