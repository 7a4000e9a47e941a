"""The ``mapstore`` command group.

Commands parse their arguments, call one library function and print. Library
errors (:mod:`mapstore.errors`) become one line on stderr and their exit code;
Ctrl-C leaves the store at its previous version and exits 130.
"""

import logging
import sys

import click

from mapstore import __version__
from mapstore.errors import EXIT_INTERRUPTED, MapstoreError, disk_full, is_disk_full


class MapstoreGroup(click.Group):
    """A group that turns mapstore errors into one clear line instead of a traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except MapstoreError as e:
            click.echo(f"Error: {e}", err=True)
            sys.exit(e.exit_code)
        except OSError as e:
            if not is_disk_full(e):
                raise
            err = disk_full(e.filename or ctx.params.get("store") or ".")
            click.echo(f"Error: {err}", err=True)
            sys.exit(err.exit_code)
        except KeyboardInterrupt:
            click.echo("Interrupted: nothing was written; the store is at its previous version.", err=True)
            sys.exit(EXIT_INTERRUPTED)


@click.group(cls=MapstoreGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="mapstore")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors.")
def cli(verbose, quiet):
    """mapstore: a versioned GeoPackage map of traffic signs, from dashcam video and GPS.

    Every command takes the store's path (a .gpkg file) as its first argument.
    """
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


def _register():
    from . import demo_cmd, ingest_cmd, map_cmds, perception_cmd, reconstruct_cmd, store_cmds, synth_cmd, update_cmd

    top = (*store_cmds.COMMANDS, synth_cmd.synth, ingest_cmd.ingest, reconstruct_cmd.reconstruct,
           reconstruct_cmd.georegister, reconstruct_cmd.export_colmap, perception_cmd.train, perception_cmd.eval_,
           perception_cmd.detect,
           map_cmds.build_map, map_cmds.observe, map_cmds.detect_changes, map_cmds.promote, map_cmds.evaluate,
           update_cmd.update,
           demo_cmd.demo, demo_cmd.run)
    for cmd in top:
        cli.add_command(cmd)
    # the localizer is trained and evaluated on a store, beside the detector and segmenter
    perception_cmd.train.add_command(map_cmds.train_localizer)
    perception_cmd.eval_.add_command(map_cmds.eval_localizer)

_register()

if __name__ == "__main__":  # pragma: no cover
    cli()
