"""mapstore build-map: the semantic layer."""

from pathlib import Path

import click

from mapstore import semantic
from mapstore.plots import plot_signs
from mapstore.store import Store

from .options import store_arg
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
@click.option("--min-points", type=click.IntRange(min=1), default=3, show_default=True, help="Fewest sign points for a sign.")
@click.option("--min-images", type=click.IntRange(min=1), default=2, show_default=True, help="Fewest images that saw a sign.")
@click.option("--truth", type=click.Path(exists=True, path_type=Path), default=None,
              help="A synthetic world's folder or a GeoJSON of true signs: report found/true and the error.")
@click.option("--png", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write a map of the signs (against the truth, if given) to this PNG.")
@click.option("--force", is_flag=True, help="Rebuild even if the map already has change events.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars.")
def build_map(store, td, min_points, min_images, truth, png, force, quiet):
    """Label the point cloud, cluster sign points (T_D rule) and write the semantic layer."""
    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        r = semantic.run(s, td=td, min_points=min_points, min_images=min_images, truth=truth, force=force,
                         progress=cb)
        v = s.head()
        if png:
            plot_signs(s, png, truth=truth)
    click.echo(f"labelled {r['points_observed']}/{r['points']} points from {r['images_segmented']} images; "
               f"{r['sign_points']} sign points, {r['signs']} signs")
    for c, n in r["per_class"].items():
        click.echo(f"  {n} x {c}")
    echo_truth(r.get("truth", {}), "signs")
    if png:
        click.echo(f"picture: {png}")
    click.echo(f"version {v}")
