"""Options shared by several commands."""

from pathlib import Path

import click

store_arg = click.argument("store", type=click.Path(dir_okay=False, path_type=Path), metavar="MAP.gpkg")
