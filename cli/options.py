"""Options shared by several commands, one definition each (as rasterio's ``rio/options.py``)."""

from pathlib import Path

import click

store_arg = click.argument("store", type=click.Path(dir_okay=False, path_type=Path), metavar="MAP.gpkg")

quiet_opt = click.option("-q", "--quiet", is_flag=True, help="No progress bars.")

json_opt = click.option("--json", "as_json", is_flag=True, help="Print as JSON.")

scheduler_opt = click.option("--scheduler", default=None,
                             help="Dask scheduler address (with --engine dask); default: a local cluster. The store "
                                  "must be on a disk the workers share.")


def engine_opt(choices, default, help):
    """``--engine``: which implementation of a stage runs (the results are the same)."""
    return click.option("--engine", type=click.Choice(list(choices)), default=default, show_default=True, help=help)
