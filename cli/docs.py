"""``docs/cli.md``, written from the click commands themselves.

``python scripts/cli_docs.py`` rewrites the page; ``tests/test_docs.py`` fails when the page and the
commands disagree, so a new option cannot ship undocumented.
"""

import click

from .main import cli

HEADER = """\
# Commands

Generated from the commands' own help by `python scripts/cli_docs.py`; do not edit by hand
(`tests/test_docs.py` checks that this page matches the commands).

Every command that works on a store takes its path (`MAP.gpkg`) first. `mapstore --version`
prints the version; `-v`/`-q` before the command set the log level.

## Exit codes

Errors are one line on stderr with an exit code (2 usage, 3 not found, 4 not a mapstore
GeoPackage, 5 store too new, 6 locked, 7 read-only, 8 bad input, 9 stage failed,
10 store damaged, 11 some drives failed, 130 interrupted). A damaged store (SQLite finds it malformed, truncated or
unreadable) is never written to: restore it from a copy; `mapstore info MAP --check` says
what is wrong. Scripts may rely on them: `tests/test_exit_codes.py` reads this list and
checks it for every command that takes a store.
"""


def _cell(text):
    return " ".join(str(text).split()).replace("|", "\\|")


def _option_row(ctx, param):
    names = ", ".join(f"`{n}`" for n in param.opts + param.secondary_opts)
    if isinstance(param, click.Argument):
        return None
    record = param.get_help_record(ctx)
    help_text = record[1] if record else ""
    metavar = param.make_metavar(ctx) if not param.is_flag else ""
    if metavar:
        names += f" {_cell(metavar)}"
    return f"| {names} | {_cell(help_text)} |"


def _command(lines, ctx, cmd, path):
    sub = click.Context(cmd, info_name=path[-1], parent=ctx)
    lines += ["", f"## mapstore {' '.join(path)}", ""]
    if cmd.help:
        lines += [click.unstyle(cmd.help).strip(), ""]
    lines += ["```", f"mapstore {' '.join(path)} {' '.join(cmd.collect_usage_pieces(sub))}".rstrip(), "```"]
    rows = [r for r in (_option_row(sub, p) for p in cmd.get_params(sub)) if r]
    if rows:
        lines += ["", "| option | what |", "|---|---|", *rows]
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(sub):
            _command(lines, sub, cmd.get_command(sub, name), [*path, name])


def render():
    """The page's text: the header, then every command (and subcommand) with its usage and options."""
    ctx = click.Context(cli, info_name="mapstore", **cli.context_settings)
    lines = [HEADER.rstrip()]
    for name in cli.list_commands(ctx):
        _command(lines, ctx, cli.get_command(ctx, name), [name])
    return "\n".join(lines) + "\n"
