"""mapstore demo: the whole job on the bundled sample world."""

from pathlib import Path

import click

from mapstore.pipeline import run_demo

from .options import quiet_opt
from .progress import progress_bar


@click.command()
@click.argument("outdir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--world", type=click.Path(file_okay=False, path_type=Path), default=Path("sample_data/world"),
              show_default=True, help="A world written by mapstore synth.")
@click.option("--overwrite", is_flag=True, help="Replace OUTDIR's contents.")
@click.option("--detector", default=None,
              help="The detect stage's detector: 'synthetic' (the earlier default, trained on synthetic worlds "
                   "alone), weights, or an .onnx model (default, or 'real': trained on real frames and synthetic "
                   "worlds).")
@click.option("--segmenter", default=None,
              help="The detect stage's segmenter: 'synthetic' (synthetic worlds alone) or weights (default, or "
                   "'real': trained on CamVid, GTSDB's signs and synthetic worlds).")
@quiet_opt
def demo(outdir, world, overwrite, detector, segmenter, quiet):
    """Run every pipeline stage on WORLD into OUTDIR (a store, exports, pictures, evaluation)."""
    with progress_bar(quiet) as cb:
        out = run_demo(outdir, world, overwrite=overwrite, progress=cb, say=click.echo, detector=detector,
                       segmenter=segmenter)
    click.echo(f"store: {out['store']}  versions: " + ", ".join(f"{i} {c}" for i, c in out["versions"]))
    for l in out["summary"]["layers"]:
        if l["count"]:
            click.echo(f"  {l['name']}: {l['count']}")


run = click.Command("run", params=demo.params, callback=demo.callback,
                    help="The whole job on WORLD into OUTDIR (the same as mapstore demo).")
