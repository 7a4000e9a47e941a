"""The ``mapstore`` command group.

Commands parse their arguments, call one library function and print. Library
errors (:mod:`mapstore.errors`) become one line on stderr and their exit code;
Ctrl-C leaves the store at its previous version and exits 130.
"""

import logging
import os
import sys

import click

from mapstore import __version__
from mapstore.errors import EXIT_INTERRUPTED, MapstoreError, damaged, disk_full, is_damaged, is_disk_full

# Each command's module, imported only when that command runs: the perception and mapping modules
# pull in torch, scikit-learn and matplotlib (seconds), which ``mapstore info`` or ``diff`` never need.
# (click has no lazy group of its own; this is its documented pattern of overriding get_command.)
LAZY_COMMANDS = {
    **{name: ("store_cmds", name) for name in ("init", "info", "log", "diff", "export", "edit")},
    "synth": ("synth_cmd", "synth"),
    "ingest": ("ingest_cmd", "ingest"),
    "reconstruct": ("reconstruct_cmd", "reconstruct"),
    "georegister": ("reconstruct_cmd", "georegister"),
    "export-colmap": ("reconstruct_cmd", "export_colmap"),
    "train": ("perception_cmd", "train"),
    "eval": ("perception_cmd", "eval_"),
    "detect": ("perception_cmd", "detect"),
    "build-map": ("map_cmds", "build_map"),
    "observe": ("map_cmds", "observe"),
    "detect-changes": ("map_cmds", "detect_changes"),
    "promote": ("map_cmds", "promote"),
    "evaluate": ("map_cmds", "evaluate"),
    "update": ("update_cmd", "update"),
    "demo": ("demo_cmd", "demo"),
    "run": ("demo_cmd", "run"),
}


ORDER = ["init", "update", "ingest", "reconstruct", "georegister", "detect", "build-map", "train", "observe",
         "detect-changes", "promote", "info", "log", "diff", "export", "edit", "export-colmap", "eval", "evaluate",
         "synth", "demo", "run"]

EXAMPLES = """\b
Examples:
  mapstore init street.gpkg
  mapstore update street.gpkg drive1.mp4 --gps drive1.gpx --drive d1 --vehicle car1   # builds the map
  mapstore update street.gpkg drive2.mp4 --gps drive2.nmea --drive d2 --vehicle car2
  mapstore info street.gpkg --check
  mapstore diff street.gpkg --since 2026-01-01
  mapstore export street.gpkg --layer semantic_signs -o signs.geojson
  mapstore demo out/demo                  # the whole pipeline on the sample world
"""


def _load(name):
    import importlib

    module, attr = LAZY_COMMANDS[name]
    cmd = getattr(importlib.import_module(f"{__package__ or 'cli'}.{module}"), attr)
    if name in ("train", "eval"):  # the localizer is trained and evaluated on a store, beside the other models
        from . import map_cmds

        sub = map_cmds.train_localizer if name == "train" else map_cmds.eval_localizer
        if sub.name not in cmd.commands:
            cmd.add_command(sub)
    return cmd


class MapstoreGroup(click.Group):
    """A group that turns mapstore errors into one clear line instead of a traceback, and imports a
    command's module only when it is asked for."""

    def list_commands(self, ctx):
        # the pipeline's order, then the store's tools, then the rest: how a user meets them
        names = set(super().list_commands(ctx)) | set(LAZY_COMMANDS)
        return [n for n in ORDER if n in names] + sorted(names - set(ORDER))

    def resolve_command(self, ctx, args):
        self.command_args = list(args)   # what the store's path is among, for the messages below
        return super().resolve_command(ctx, args)

    def store_path(self):
        """The store the command was given: its first argument that names a file (``MAP.gpkg``)."""
        return next((a for a in getattr(self, "command_args", [])[1:] if not a.startswith("-")
                     and (a.endswith(".gpkg") or os.path.isfile(a))), None)

    def get_command(self, ctx, name):
        if name in LAZY_COMMANDS and name not in self.commands:
            self.add_command(_load(name), name)
        return super().get_command(ctx, name)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except MapstoreError as e:
            click.echo(f"Error: {e}", err=True)
            sys.exit(e.exit_code)
        except OSError as e:
            if not is_disk_full(e):
                raise
            err = disk_full(e.filename or self.store_path() or ".")
            click.echo(f"Error: {err}", err=True)
            sys.exit(err.exit_code)
        except Exception as e:   # SQLite (or GDAL) meeting a damaged file wherever a command reads it
            if not is_damaged(e):
                raise
            err = damaged(self.store_path() or "the store", e)
            click.echo(f"Error: {err}", err=True)
            sys.exit(err.exit_code)
        except KeyboardInterrupt:
            click.echo("Interrupted: nothing was written; the store is at its previous version.", err=True)
            sys.exit(EXIT_INTERRUPTED)


@click.group(cls=MapstoreGroup, context_settings={"help_option_names": ["-h", "--help"]}, epilog=EXAMPLES)
@click.version_option(__version__, prog_name="mapstore")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors.")
def cli(verbose, quiet):
    """mapstore: a versioned GeoPackage map of traffic signs, from dashcam video and GPS.

    Every command takes the store's path (a .gpkg file) as its first argument.
    """
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


if __name__ == "__main__":  # pragma: no cover
    cli()
