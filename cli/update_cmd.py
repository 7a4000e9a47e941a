"""mapstore update: a later drive (or a night's manifest of them) through the whole map update."""

from pathlib import Path

import click

from mapstore.store.store import Store

from .options import quiet_opt, scheduler_opt, store_arg
from .progress import progress_bar


def _say(drive, reports, version):
    parts = []
    first = "reconstruct" in reports
    for step, r in reports.items():
        if r.get("skipped"):
            parts.append(f"{step} done before")
        elif step == "ingest":
            parts.append(f"{r['frames']} frames")
        elif step == "reconstruct":
            parts.append(f"{r['frames_registered']}/{r['frames_total']} frames reconstructed")
        elif step == "build-map":
            parts.append(f"{r['signs']} signs in the map")
        elif step == "train-localizer":
            parts.append("localizer trained")
        elif step == "observe":
            parts.append(f"{r['signs']} signs observed")
        elif step == "detect-changes":
            ev = ", ".join(f"{n} {k}" for k, n in sorted(r["events"].items())) or "no changes"
            parts.append(f"{r['confirmed']} confirmed, {ev}")
        elif step == "promote":
            p = ", ".join(f"{n} {k}" for k, n in sorted(r["promoted"].items())) or "nothing"
            parts.append(f"promoted {p}, {r['waiting']} waiting")
    path = "first drive, the map built from it" if first else "later drive"
    click.echo(f"update {drive} ({path}): " + "; ".join(parts) + f"; version {version}")
    for r in reports.values():
        for w in r.get("warnings", []):
            click.echo(f"warning: {w}", err=True)


@click.command()
@store_arg
@click.argument("source", type=click.Path(path_type=Path), required=False)
@click.option("--gps", type=click.Path(path_type=Path), default=None, help="The drive's GPS track (as ingest).")
@click.option("--drive", default=None, help="Name of the new drive.")
@click.option("--vehicle", default=None, help="Vehicle id.")
@click.option("--date", default=None,
              help="The day (YYYY-MM-DD) the drive counts for in --min-days; default the date of its frames.")
@click.option("--start-time", default=None, help="UTC start of the video (ISO 8601) when the file has none.")
@click.option("--fps", default=10.0, show_default=True, type=float, help="Frame rate to keep from the video.")
@click.option("--gps-offset", default=0.0, show_default=True, type=float, help="Seconds added to the track's clock.")
@click.option("--manifest", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A CSV of drives (source,gps,drive,vehicle[,start_time,date,fps,gps_offset]) run in its order "
                   "instead of SOURCE; run it again to finish a batch that stopped.")
@click.option("--engine", type=click.Choice(["local", "dask"]), default="local", show_default=True,
              help="With --manifest, dask: each drive's ingest, detect and observe computed as a task on a Dask "
                   "worker, in parallel; this process writes every version, in the manifest's order. A drive "
                   "that fails is left out and the rest are done (exit code 11).")
@scheduler_opt
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="With --engine dask and no --scheduler: the local cluster's worker processes, one thread each "
                   "[default: one a core].")
@click.option("--georegister", "georeg", is_flag=True,
              help="With --manifest: once the batch is in, fit the geo-registration to its drives' GPS too "
                   "(georegister --with-map with them, one more version): the map's place, heading and scale "
                   "become the fit to every drive's GPS so far.")
@click.option("--detector", default=None, help="The detect step's detector (as mapstore detect --detector).")
@click.option("--segmenter", default=None, help="The detect step's segmenter (as mapstore detect --segmenter).")
@click.option("--radius", type=click.FloatRange(min=0, min_open=True), default=20.0, show_default=True,
              help="R of detect-changes (m).")
@click.option("--min-vehicles", type=click.IntRange(min=1), default=2, show_default=True,
              help="Distinct vehicles that must support a change before promote makes it permanent.")
@click.option("--min-days", type=click.IntRange(min=1), default=2, show_default=True,
              help="Distinct days that must support a change before promote makes it permanent.")
@click.option("--focal-px", type=click.FloatRange(min=0, min_open=True), default=None,
              help="A first drive only: the camera's focal length in pixels (as reconstruct --focal-px).")
@click.option("--min-baseline-m", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="A first drive only: metres between key frames (as reconstruct --min-baseline-m).")
@click.option("--localizer-epochs", type=click.IntRange(min=1), default=20, show_default=True,
              help="A first drive only: the localizer's training epochs (as train localizer --epochs).")
@quiet_opt
def update(store, source, gps, drive, vehicle, date, start_time, fps, gps_offset, manifest, engine, scheduler,
           workers, georeg, detector, segmenter, radius, min_vehicles, min_days, focal_px, min_baseline_m,
           localizer_epochs, quiet):
    """A drive through the map update, a version each step.

    On a store with no map the drive builds it: ingest, reconstruct, detect, build-map, train localizer.
    Every later drive: ingest, detect, observe, detect-changes, promote. Run the same command again to
    finish a drive or a --manifest that stopped.
    """
    from mapstore.stages import update as update_mod

    options = update_mod.UpdateOptions(detector=detector, segmenter=segmenter, radius=radius,
                                       min_vehicles=min_vehicles, min_days=min_days, focal_px=focal_px,
                                       min_baseline_m=min_baseline_m, localizer_epochs=localizer_epochs)
    if manifest is not None:
        if source or drive or vehicle or gps:
            raise click.UsageError("give either --manifest or SOURCE with --drive and --vehicle, not both")
        with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
            done = update_mod.run_manifest(s, manifest, options, engine=engine, scheduler=scheduler, workers=workers,
                                           progress=cb,
                                           on_drive=lambda r, rep: _say(r["drive"], rep, s.head()),
                                           then_georegister=georeg, on_georegister=_said_georegister)
            v = s.head()
        click.echo(f"{len(done)} drives of {manifest.name} updated; version {v}")
        return
    if georeg:
        raise click.UsageError("--georegister averages a --manifest's drives; for one drive run mapstore "
                               "georegister MAP --drive NAME --with-map")
    if source is None or not drive or not vehicle:
        raise click.UsageError("give SOURCE (a video or image folder) with --drive and --vehicle, or --manifest")
    if engine != "local":
        raise click.UsageError("--engine dask runs a --manifest's drives in parallel; one drive runs here")
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        d = update_mod.Drive(source, drive, vehicle, gps=gps, fps=fps, gps_offset=gps_offset, start_time=start_time,
                             day=date)
        r = update_mod.run(s, d, options, progress=cb)
        _say(drive, r, s.head())


def _said_georegister(report):
    if report is None:
        click.echo("georegister: every drive of the batch is averaged in already; nothing moved")
        return
    t = report["correction_enu_m"]
    click.echo(f"georegister: the map moved {t[0]:+.2f} m east, {t[1]:+.2f} m north, {t[2]:+.2f} m up and turned "
               f"{report['correction_heading_deg']:+.3f} degrees (fit to {report['drives_used']} drives' GPS)")
