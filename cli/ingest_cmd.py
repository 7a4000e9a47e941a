"""mapstore ingest: a dashcam video or image folder, with its GPS, into the store."""

from pathlib import Path

import click

from mapstore.stages import ingest as ingest_mod
from mapstore.store.store import Store

from .options import quiet_opt, store_arg
from .progress import progress_bar


@click.command()
@store_arg
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--gps", type=click.Path(path_type=Path), default=None,
              help="GPS track: GPX, NMEA 0183 or CSV. Optional for GoPro video (GPMF) and images with EXIF GPS.")
@click.option("--drive", required=True, help="Name of the drive (letters, digits, - _ .).")
@click.option("--vehicle", required=True, help="Vehicle id.")
@click.option("--fps", default=10.0, show_default=True, type=float, help="Frame rate to keep from the video.")
@click.option("--gps-offset", default=0.0, show_default=True, type=float, help="Seconds added to the track's clock.")
@click.option("--start-time", default=None, help="UTC start of the video (ISO 8601) when the file has none.")
@click.option("--camera", default=None, help="Camera id (several cameras of one vehicle).")
@click.option("--replace", is_flag=True, help="Replace a drive of the same name.")
@click.option("--side", type=click.Choice(["front", "rear"]), default="front", show_default=True,
              help="A folder of clips: the camera whose clips make the drive (by their names: BlackVue's _NF/_NR, "
                   "_F/_R).")
@quiet_opt
def ingest(store, source, gps, drive, vehicle, fps, gps_offset, start_time, camera, replace, side, quiet):
    """Ingest SOURCE (a video, a folder of a dashcam's consecutive clips, or a folder of images) as drive NAME."""
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        r = ingest_mod.run(s, source, drive, vehicle, gps=gps, fps=fps, gps_offset=gps_offset, start_time=start_time,
                           replace=replace, camera=camera, progress=cb, side=side)
        v = s.head()
    if r.get("clips"):
        gaps = ", ".join(f"{g:.0f} s" for g in r["gaps_s"]) or "none"
        click.echo(f"{len(r['clips'])} clips of the {r['side']} camera in time order ({r['other_camera_clips']} of "
                   f"other cameras left out); gaps between clips: {gaps}")
    for w in r["warnings"]:
        click.echo(f"Warning: {w}", err=True)
    when = (f"start {r['start_time']} from the {r['start_time_from']}" if r["start_time"] else
            "no capture times (each image placed by its own EXIF position)")
    click.echo(f"ingested drive {r['drive']}: {r['frames']} frames ({r['dropped']} dropped), {when}, "
               f"GPS {r['gps_source']}; version {v}")
