"""mapstore build-map: the semantic layer."""

from pathlib import Path

import click

from mapstore.evaluation import signs as eval_signs
from mapstore.outputs.plots import plot_signs
from mapstore.stages import build_map as build_map_stage
from mapstore.stages import observe as observe_stage
from mapstore.store.store import Store

from .options import engine_opt, json_opt, quiet_opt, scheduler_opt, store_arg
from .progress import progress_bar


def echo_truth(t, what):
    if not t.get("true"):
        return
    msg = f"against truth: {t['found']}/{t['true']} {what} found, {t['false']} false"
    if "error_median_m" in t:
        msg += f", localization error median {t['error_median_m']:.2f} m (std {t['error_std_m']:.2f} m)"
    click.echo(msg)
    if t.get("missed"):
        click.echo("  missed: " + ", ".join(t["missed"]))
    if t.get("false_signs"):
        click.echo("  false: " + ", ".join(t["false_signs"]))


@click.command("build-map")
@store_arg
@click.option("--td", type=click.FloatRange(min=0, min_open=True), default=3.0, show_default=True,
              help="T_D: the largest cluster radius (m) of the points of one sign.")
@click.option("--min-points", type=click.IntRange(min=1), default=3, show_default=True,
              help="Fewest sign points for a sign.")
@click.option("--min-images", type=click.IntRange(min=1), default=2, show_default=True,
              help="Fewest images that saw a sign.")
@click.option("--truth", type=click.Path(exists=True, path_type=Path), default=None,
              help="A synthetic world's folder or a GeoJSON of true signs: report found/true and the error.")
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write a map of the signs (against the truth, if given) to this PNG.")
@click.option("--force", is_flag=True, help="Rebuild even if the map already has change events.")
@quiet_opt
def build_map(store, td, min_points, min_images, truth, png, force, quiet):
    """Label the point cloud, cluster sign points (T_D rule) and write the semantic layer."""
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        r = build_map_stage.run(s, td=td, min_points=min_points, min_images=min_images, force=force, progress=cb)
        v = s.head()
        t = eval_signs.semantic_layer(s, truth) if truth else {}
        if png:
            plot_signs(s, png, truth=truth)
    click.echo(f"labelled {r['points_observed']}/{r['points']} points from {r['images_segmented']} images; "
               f"{r['sign_points']} sign points, {r['signs']} signs")
    for c, n in r["per_class"].items():
        click.echo(f"  {n} x {c}")
    echo_truth(t, "signs")
    for w in r.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    if png:
        click.echo(f"picture: {png}")
    click.echo(f"version {v}")


@click.command("localizer")
@store_arg
@click.option("--epochs", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@quiet_opt
def train_localizer(store, epochs, seed, quiet):
    """Train the 3D localization network on the store's geometric layer (weights stored in the store)."""
    from mapstore.stages import train_localizer as train_localizer_mod

    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        card = train_localizer_mod.run(s, epochs=epochs, seed=seed, progress=cb)
        v = s.head()
    t = card["training"]
    click.echo(f"trained the localizer on {t['images']} reference images ({t['held_out']} held out), {epochs} epochs")
    echo_localizer_table(card["evaluation"])
    click.echo(f"version {v}")


def echo_localizer_table(rows):
    click.echo(f"{'range':>10} {'points':>7} {'depth abs':>10} {'rel':>6} {'height abs':>11} {'rel':>6} "
               f"{'lateral abs':>12} {'rel':>6}")
    for r in rows:
        if not r["n"]:
            click.echo(f"{r['range']:>10} {0:>7}")
            continue
        click.echo(f"{r['range']:>10} {r['n']:>7} {r['depth_abs_m']:>9.2f}m {r['depth_rel']:>6.1%} "
                   f"{r['height_abs_m']:>10.2f}m {r['height_rel']:>6.1%} {r['lateral_abs_m']:>11.2f}m "
                   f"{r['lateral_rel']:>6.1%}")


@click.command("localizer")
@store_arg
def eval_localizer(store):
    """Print the localizer's error table (held-out reference images of the store)."""
    from mapstore.perception import localizer

    with Store.open(store) as s:
        net, card = localizer.load(s)
        x, y, m, names = localizer.training_set(s)
        _, te = localizer.split(names)
        rows = localizer.evaluate(net, x[te], y[te], m[te])
    click.echo(f"held-out reference images: {len(te)} (every 5th, not used in training)")
    echo_localizer_table(rows)


@click.command()
@store_arg
@click.option("--drive", required=True, help="The drive to observe (ingested and detected).")
@click.option("--register-every", type=click.IntRange(min=1), default=10, show_default=True,
              help="Register a frame into the SfM model every N frames (method 1); propagate in between (method 2).")
@click.option("--min-distance", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="Near end of the distance range U (m).")
@click.option("--max-distance", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Far end of U (m); default: from the localizer's error table.")
@click.option("--group-radius", type=click.FloatRange(min=0, min_open=True), default=10.0, show_default=True,
              help="Largest distance (m) at which two estimates of one sign are averaged (they must also agree within "
                   "their expected errors).")
@click.option("--min-frames", type=click.IntRange(min=1), default=5, show_default=True,
              help="Fewest frames a sign must be detected in to be observed (an other-sign: twice as many).")
@click.option("--no-tracking", is_flag=True,
              help="Between registrations use only the paper's method 2 (GPS + propagated orientation), not KLT "
                   "tracking.")
@click.option("--focal-px", type=float, default=None, help="The drive's focal length, if known (else refined).")
@engine_opt(["local", "dask"], "local", "dask: observe runs of frames as Dask tasks (a local cluster, or --scheduler).")
@scheduler_opt
@click.option("--run-frames", type=click.IntRange(min=2), default=100, show_default=True,
              help="Frames per Dask task (with --engine dask); each run starts with a registration.")
@click.option("--truth", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="A synthetic world's folder: report pose errors and signs found against its truth.")
@quiet_opt
def observe(store, drive, register_every, min_distance, max_distance, group_radius, min_frames, no_tracking, focal_px,
            engine, scheduler, run_frames, truth, quiet):
    """Camera poses, 3D sign positions and tracked sign observations of a drive: the real-time layer."""
    products = {}
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        options = observe_stage.ObserveOptions(
            every=register_every, u_min=min_distance, u_max=max_distance, group_radius=group_radius,
            focal_px=focal_px, tracking=not no_tracking, min_frames=min_frames, engine=engine, scheduler=scheduler,
            run_frames=run_frames)
        r = observe_stage.run(s, drive, options, progress=cb, products=products)
        v = s.head()
    c = r["pose_counts"]
    click.echo(f"{r['frames_posed']}/{r['frames']} frames posed: {c.get('method1', 0)} registered "
               f"({c.get('method1_failed', 0)} registrations failed), {c.get('tracked', 0)} tracked, "
               f"{c.get('method2', 0)} propagated; "
               f"focal {r['focal_px']:.1f} px")
    click.echo(f"{r['detections']} detections ({r['detections_in_range']} within {r['distance_range_m'][0]:g}-"
               f"{r['distance_range_m'][1]:g} m), {r['signs']} signs observed ({r['methods']})")
    t = eval_signs.observed(products, truth, drive) if truth else {}
    for m, e in t.get("pose", {}).items():
        click.echo(f"pose {m}: position error median {e['position_error_median_m']:.2f} m, orientation "
                   f"{e['orientation_error_median_deg']:.2f} deg ({e['frames']} frames)")
    if "signs" in t:
        echo_truth(t["signs"], "signs in view")
    click.echo(f"version {v}")


@click.command("detect-changes")
@store_arg
@click.option("--drive", required=True, help="The observed drive to compare with the map.")
@click.option("--radius", type=click.FloatRange(min=0, min_open=True), default=20.0, show_default=True,
              help="R: an observation matches a map sign of its type within this distance (m).")
@click.option("--move-radius", type=click.FloatRange(min=0, min_open=True), default=None,
              help="A removal and an addition of one type within this distance (m) are one moved sign; default 5 R.")
@engine_opt(["grid", "gpkg", "geopandas", "dask"], "grid", "Spatial join: a sorted grid of cells (the fastest), the "
                                                           "GeoPackage's R-tree, geopandas sjoin, or dask-geopandas.")
@scheduler_opt
def detect_changes(store, drive, radius, move_radius, engine, scheduler):
    """Compare a drive's observations with the temporary layer: added, removed, replaced, moved, confirmed."""
    from mapstore.stages import detect_changes as detect_changes_mod

    with Store.open(store, write=True) as s:
        r = detect_changes_mod.run(s, drive, radius=radius, engine=engine, scheduler=scheduler,
                                   move_radius=move_radius)
        v = s.head()
    ev = ", ".join(f"{n} {k}" for k, n in sorted(r["events"].items())) or "no changes"
    click.echo(f"{r['observations']} observations against {r['map_signs']} map signs ({r['in_corridor']} in the "
               f"drive's view): {r['confirmed']} confirmed; {ev}")
    if r["evidence"]:
        click.echo("evidence on pending changes: " + ", ".join(f"{n} {k}" for k, n in sorted(r["evidence"].items())))
    click.echo(f"version {v}")


@click.command()
@store_arg
@click.option("--min-vehicles", type=click.IntRange(min=1), default=2, show_default=True,
              help="Distinct vehicles that must support a change before it becomes permanent.")
@click.option("--min-days", type=click.IntRange(min=1), default=2, show_default=True,
              help="Distinct days that must support a change before it becomes permanent.")
def promote(store, min_vehicles, min_days):
    """Make confirmed changes permanent in the semantic layer; reject contradicted ones."""
    from mapstore.stages import promote as promote_mod

    with Store.open(store, write=True) as s:
        r = promote_mod.run(s, min_vehicles=min_vehicles, min_days=min_days)
        v = s.head()
    p = ", ".join(f"{n} {k}" for k, n in sorted(r["promoted"].items())) or "none"
    click.echo(f"{r['pending']} pending changes: promoted {p}; rejected {r['rejected']}; waiting for more "
               f"evidence {r['waiting']}")
    for w in r.get("warnings", []):
        click.echo(f"warning: {w}", err=True)
    click.echo(f"version {v}")


@click.command()
@store_arg
@click.option("--truth", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True,
              help="A synthetic world's folder (its truth/ is read here only).")
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A fleet world: write its sign error and permanent-change F1 against days to this PNG.")
@json_opt
def evaluate(store, truth, png, as_json):
    """The paper's measures: change detection confusion matrix, accuracy, P/R/F1; localization errors.

    On a fleet world (mapstore synth --vehicles), also the map after each day: permanent-change F1, sign
    error, wrong permanent removals, and each change's latency from its first day to its promotion."""
    import json

    from mapstore.evaluation import fleet as fleet_eval
    from mapstore.evaluation import report as evaluation

    with Store.open(store) as s:
        r = evaluation.evaluate(s, truth)
        if fleet_eval.fleet_truth(truth):
            r["fleet"] = fleet_eval.history(s, truth)
    if png and "fleet" in r:
        fleet_eval.plot(r["fleet"], png)
    if as_json:
        click.echo(json.dumps(r, indent=1, default=float))
        return
    click.echo(evaluation.to_text(r))
    if "fleet" in r:
        click.echo("the map after each day of the fleet:")
        click.echo(fleet_eval.to_text(r["fleet"]))
    if png and "fleet" in r:
        click.echo(f"picture: {png}")
