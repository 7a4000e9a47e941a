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
              help="The detect stage's detector: 'real' (trained on real street frames), weights, or an .onnx model "
                   "(default: the colour-proposal detector).")
@click.option("--segmenter", default=None,
              help="The detect stage's segmenter: 'real' (trained on CamVid's real street frames) or weights "
                   "(default: the one trained on synthetic worlds).")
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
