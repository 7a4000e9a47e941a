"""mapstore synth: write a synthetic street world with known truth."""

from pathlib import Path

import click

from mapstore.pipeline import synth_world

from .options import quiet_opt
from .progress import progress_bar


@click.command()
@click.argument("outdir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed of the world.")
@click.option("--length-m", default=300.0, show_default=True, type=float, help="Approximate route length (metres).")
@click.option("--days", default=2, show_default=True, type=int, help="Number of days (drives) to render.")
@click.option("--width", default=1280, show_default=True, type=int)
@click.option("--height", default=720, show_default=True, type=int)
@click.option("--fps", default=10, show_default=True, type=int, help="Video frame rate.")
@click.option("--labels-every", default=5, show_default=True, type=int,
              help="Write every N-th frame's semantic class map to truth/labels_dayN/ (0: none).")
@click.option("--route", type=click.Choice(["loop", "gentle"]), default="loop", show_default=True,
              help="loop: a block with four corners; gentle: bends of at most 30 degrees over 20 m, no corner.")
@click.option("--fov-deg", type=float, default=None,
              help="Every day's horizontal field of view as a pinhole, degrees (default: each day its own, 66-78).")
@click.option("--k1", type=float, default=0.0, show_default=True,
              help="Radial distortion (COLMAP's RADIAL model; negative: a barrel, wide-angle lens).")
@click.option("--k2", type=float, default=0.0, show_default=True, help="Second radial distortion term.")
@click.option("--vehicles", type=click.IntRange(min=1), default=None,
              help="A fleet world: this many vehicles (each its own camera) drive over --days days; day 1's "
                   "drive builds the map, the later drives are in drives/ and fleet.csv (mapstore update --manifest).")
@click.option("--drives-per-day", type=click.IntRange(min=1), default=2, show_default=True,
              help="A fleet's drives a day after day 1 (vehicles take turns).")
@click.option("--change-days", default="3,6", show_default=True,
              help="A fleet's days on which the street changes (comma-separated).")
@click.option("--occlusions", type=click.IntRange(min=0), default=1, show_default=True,
              help="A fleet's drives with a parked truck in front of an unchanged sign.")
@click.option("--no-knockdown", is_flag=True, help="A fleet without the sign that is missing for one day.")
@click.option("--real-faces", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="A GTSRB-layout folder: its photographs become the faces of the classes it has (the others "
                   "stay drawn).")
@click.option("--gps-noise-m", type=click.FloatRange(min=0), default=1.5, show_default=True,
              help="Each GPS fix's white noise, horizontal sigma in metres.")
@click.option("--gps-bias-m", type=click.FloatRange(min=0), default=1.5, show_default=True,
              help="The amplitude in metres of a GPS bias that drifts under the noise over one to three minutes.")
@click.option("--clutter", is_flag=True,
              help="Posters, logos and red brick on the facades and advertising boards by the kerb, none of them a "
                   "sign: a test of false signs. The street and its signs are those of the plain world of the seed.")
@click.option("--overwrite", is_flag=True, help="Write into a non-empty folder.")
@quiet_opt
def synth(outdir, seed, length_m, days, width, height, fps, labels_every, route, fov_deg, k1, k2, vehicles,
          drives_per_day, change_days, occlusions, no_knockdown, real_faces, gps_noise_m, gps_bias_m, clutter,
          overwrite, quiet):
    """Write a synthetic world to OUTDIR: day videos, GPX/NMEA tracks and the truth."""
    if vehicles:
        from mapstore.synth.fleet import FleetPlan, Video, fleet

        if real_faces or clutter or (gps_noise_m, gps_bias_m) != (1.5, 1.5):
            raise click.UsageError("--real-faces, --clutter and the GPS options make a two-day world; leave out "
                                   "--vehicles")
        try:
            days_list = [int(x) for x in change_days.split(",") if x.strip()]
        except ValueError:
            raise click.BadParameter(f"{change_days!r}: give days as numbers, e.g. 3,6",
                                     param_hint="--change-days") from None
        with progress_bar(quiet) as cb:
            plan = FleetPlan(days=days, vehicles=vehicles, drives_per_day=drives_per_day,
                             change_days=tuple(days_list), occlusions=occlusions, knockdown=not no_knockdown)
            world = fleet(outdir, seed=seed, length_m=length_m, plan=plan,
                          video=Video(width=width, height=height, fps=fps, labels_every=labels_every), route=route,
                          progress=cb, overwrite=overwrite)
        click.echo(f"wrote {outdir}: route {world['route_length_m']:.0f} m, {len(world['drives'])} drives of "
                   f"{vehicles} vehicles over {days} days, {world['changes']} changes on days "
                   f"{', '.join(map(str, world['change_days']))}; later drives in {outdir / 'fleet.csv'}")
        return
    with progress_bar(quiet) as cb:
        world = synth_world(outdir, seed=seed, length_m=length_m, days=days, width=width, height=height,
                            fps=fps, progress=cb, overwrite=overwrite, labels_every=labels_every,
                            route=route, fov_deg=fov_deg, k1=k1, k2=k2, real_faces=real_faces,
                            gps_noise_m=gps_noise_m, gps_bias_m=gps_bias_m, clutter=clutter)
    frames = ", ".join(f"{k}: {v['frames']} frames" for k, v in world["cameras"].items())
    faces = f"; photographed faces: {', '.join(world['real_faces']['classes'])}" if world.get("real_faces") else ""
    boards = f"; clutter: {world['clutter']['boards']} boards and decorated facades" if world.get("clutter") else ""
    click.echo(f"wrote {outdir}: route {world['route_length_m']:.0f} m, {frames}{faces}{boards}")
