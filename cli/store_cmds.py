"""Commands that look after the store itself: init, info, log, diff, export."""

import json
import sys

import click

from mapstore.errors import EXIT_BAD_INPUT, StoreDamaged, damaged, is_damaged
from mapstore.io import frames as frames_mod
from mapstore.outputs import diff as diff_mod
from mapstore.outputs.export import DRIVERS, export_diff, format_of, write_text
from mapstore.outputs.export import FORMATS as EXPORT_FORMATS
from mapstore.outputs.export import export as export_layer
from mapstore.outputs.osm import export_osc
from mapstore.store import edits, integrity
from mapstore.store.store import Store

from .options import json_opt, store_arg

# the short names, and GDAL's driver names that differ from them by more than case
EXPORT_CHOICES = list(EXPORT_FORMATS) + [d for d in DRIVERS.values() if d.lower() not in EXPORT_FORMATS]


@click.command()
@store_arg
def init(store):
    """Create a new, empty store (an OGC GeoPackage) at MAP.gpkg."""
    with Store.create(store) as s:
        click.echo(f"created {s.path} (version {s.head()}, {len(s.layers())} layers)")


@click.command()
@store_arg
@json_opt
@click.option("--check", is_flag=True,
              help="Also check the file (SQLite's quick check, the R-trees, the versions' invariants) and that "
                   "every frame row names the image that holds its frame.")
@click.option("--full", is_flag=True, help="With --check: SQLite's full integrity check instead of the quick one.")
@click.option("--repair", is_flag=True,
              help="With --check: point misnamed frame rows at their own images (one version).")
def info(store, as_json, check, full, repair):
    """Show the store's layers, feature counts and current version.

    With --check, exits 10 when the file is damaged, 8 when a frame problem is found that was not repaired.
    """
    if (repair or full) and not check:
        raise click.UsageError("--repair and --full go with --check")
    try:
        s = Store.open(store, write=repair)
    except Exception as e:
        if check and (isinstance(e, StoreDamaged) or is_damaged(e)):
            _say_damage(integrity.check(store, full=full))
        raise
    with s:
        found = integrity.check(store, full=full) if check else None
        if found and _say_damage(found):
            first = (found["sqlite"] + found["rtree"] + found["versions"])[0]
            raise damaged(store, first.split(": ", 1)[-1])
        checked = frames_mod.check(s, repair=repair) if check else None
        summary = s.summary()
    if checked is not None:
        summary["check"] = checked
    if as_json:
        click.echo(json.dumps(summary, indent=1))
    else:
        _print_summary(summary)
    if checked is not None:
        for line in checked["problems"]:
            click.echo(f"check: {line}", err=True)
        click.echo(f"check: the file is sound ({', '.join(found['checked'])})")
        if not checked["problems"]:
            click.echo(f"check: {checked['frames']} frames of {checked['drives']} drives, each names the image "
                       f"that holds it; every image is there")
        if checked["version"] is not None:
            click.echo(f"version {checked['version']}")
        if checked["unresolved"]:
            sys.exit(EXIT_BAD_INPUT)


def _say_damage(found):
    """Print each finding of :func:`mapstore.store.integrity.check` (stderr); whether there was any."""
    lines = found["sqlite"] + found["rtree"] + found["versions"]
    for line in lines:
        click.echo(f"check: {line}", err=True)
    return bool(lines)


def _print_summary(summary):
    click.echo(f"{summary['path']}: version {summary['version']} ({summary['last_command']}, {summary['last_time']})")
    click.echo(f"schema: {', '.join(summary['schema'])}")
    for l in summary["layers"]:
        geom = l["geometry"] or "table"
        click.echo(f"  {l['name']:<24} {geom:<8} {l['count']:>9}  {l['description']}")


@click.command()
@store_arg
@json_opt
def log(store, as_json):
    """List the store's versions, newest first."""
    with Store.open(store) as s:
        versions = s.versions()
        pending = s.pending_edits()
    if as_json:
        click.echo(json.dumps(versions, indent=1))
        return
    if pending:
        click.echo(f"   *  {pending} row(s) edited by another program, not a version yet (the store is read-only "
                   f"or was being written; the next command that can write it makes them one)")
    for v in reversed(versions):
        params = " ".join(f"{k}={val}" for k, val in v["params"].items())
        if v["command"] == "edit" and "layers" in v["report"]:
            params += "  " + "; ".join(f"{lay}: " + ", ".join(f"{len(ids)} {k}" for k, ids in d.items())
                                       for lay, d in v["report"]["layers"].items())
        click.echo(f"{v['id']:>4}  {v['created_utc']}  {v['command']}  {params}".rstrip())


@click.command()
@store_arg
@click.option("--since", required=True, help="A version number (0: since the store was created) or an ISO date.")
@click.option("--until", default=None, help="Compare against this version instead of the current one.")
@click.option("--layer", default=None, help="Only this layer.")
@click.option("--format", "fmt", type=click.Choice(["text", "json", "geojson", "gpkg"]), default="text",
              show_default=True, help="gpkg: a GeoPackage with <layer>_inserted, _updated and _deleted layers (needs "
                                      "-o).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write to a file instead of stdout.")
@click.option("--overwrite", is_flag=True, help="Replace the output file if it exists.")
def diff(store, since, until, layer, fmt, output, overwrite):
    """List what was added, removed and modified since a version or date."""
    if fmt == "gpkg" and not output:
        raise click.UsageError("--format gpkg writes a file: give it with -o FILE.gpkg")
    with Store.open(store) as s:
        since_id, until_id, diffs = diff_mod.diff(s, since, layer=layer, until=until)
    if fmt == "gpkg":
        written = export_diff(diffs, output, overwrite=overwrite)
        click.echo(f"wrote {len(written)} layers of the diff {since_id}..{until_id} to {output}: "
                   f"{', '.join(written)}", err=True)
        return
    if fmt == "text":
        text = diff_mod.to_text(since_id, until_id, diffs)
    elif fmt == "json":
        text = diff_mod.dumps(diff_mod.to_json(since_id, until_id, diffs))
    else:
        text = diff_mod.dumps(diff_mod.to_geojson(since_id, until_id, diffs))
    if output:
        write_text(output, text + "\n", overwrite=overwrite)
    else:
        sys.stdout.write(text + "\n")


@click.command()
@store_arg
@click.option("--layer", default=None,
              help="The layer to export, e.g. semantic_signs (mapillary-json: the map's signs).")
@click.option("--format", "fmt", type=click.Choice(EXPORT_CHOICES, case_sensitive=False), default=None,
              help="Default: the output file's suffix (.geojson, .gpkg, .fgb, .shp, .csv, .kml, .osc, .html). "
                   "geojson (RFC 7946, mapstore's own writer), or through GDAL: gpkg, fgb (FlatGeobuf), "
                   "shp (ESRI Shapefile), csv (WKT geometry), kml; GDAL's driver names work too. mapillary-json: "
                   "the map's signs as Mapillary-style map features with their supporting detections; osc: the "
                   "map's changes since --since as an OpenStreetMap osmChange file; html: the map as an offline "
                   "Leaflet page (map.html).")
@click.option("--at", default=None, help="Export the layer as it was at this version or date.")
@click.option("--since", default=None, help="With --format osc: the changes of the map since this version or date.")
@click.option("--country", default=None, help="With --format osc: traffic_sign values of this country (DE); "
                                              "default: the generic values.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output file.")
@click.option("--overwrite", is_flag=True, help="Replace the output file if it exists.")
def export(store, layer, fmt, at, since, country, output, overwrite):
    """Write a layer as RFC 7946 GeoJSON (lon, lat, stable feature ids) or any of GDAL's formats listed."""
    fmt = fmt or format_of(output)
    if fmt.lower() == "osc":
        if since is None:
            raise click.UsageError("--format osc writes the map's changes: give --since VERSION|DATE")
        with Store.open(store) as s:
            c = export_osc(s, output, since, country=country, overwrite=overwrite)
        left = f"; left out {c['unknown_class']} signs of classes with no OSM traffic_sign value" \
            if c["unknown_class"] else ""
        click.echo(f"wrote the map's changes {c['since']}..{c['until']} to {output}: {c['create']} create, "
                   f"{c['modify']} modify, {c['delete']} delete{left}", err=True)
        return
    with Store.open(store) as s:
        n = export_layer(s, layer, output, fmt=fmt, at=at, overwrite=overwrite)
    click.echo(f"wrote {n} features of {layer or 'semantic_signs'} to {output}", err=True)


@click.command()
@store_arg
@click.option("--layer", required=True, help="The layer, e.g. semantic_signs.")
@click.option("--feature", "feature_id", required=True, type=int, help="The feature's feature_id.")
@click.option("--set", "values", multiple=True, metavar="KEY=VALUE",
              help="Set an attribute (repeatable); VALUE null clears it.")
@click.option("--move", nargs=2, type=float, default=None, metavar="LON LAT",
              help="Move the feature to this WGS84 longitude and latitude (its height is kept).")
@click.option("--delete", is_flag=True, help="Remove the feature from the current map (history keeps it).")
def edit(store, layer, feature_id, values, move, delete):
    """Correct one feature of the map as a version of its own (command 'edit').

    Edits made in QGIS, with ogrinfo -sql or any SQLite client become versions
    too; this is the same for scripts.
    """
    pairs = {}
    for item in values:
        if "=" not in item:
            raise click.BadParameter(f"{item!r} is not KEY=VALUE", param_hint="--set")
        k, v = item.split("=", 1)
        pairs[k.strip()] = v
    with Store.open(store, write=True) as s:
        r = edits.edit(s, layer, feature_id, values=pairs, delete=delete, move=move)
        head = s.head()
    what = "; ".join(f"{lay}: " + ", ".join(f"{k} {ids}" for k, ids in d.items()) for lay, d in r["layers"].items())
    click.echo(f"version {head}: edit {what}" + (f" (the temporary layer followed: {r['belief_followed']} row(s))"
                                                 if r["belief_followed"] else ""))
