"""mapstore train and eval: the perception models."""

from pathlib import Path

import click

from mapstore.evaluation import perception as eval_perception
from mapstore.perception import training as training_mod

from .options import quiet_opt
from .progress import progress_bar


@click.group()
def train():
    """Train a model (detector, segmenter) here, on synthetic training worlds."""


@click.group("eval")
def eval_():
    """Evaluate a model on held-out worlds."""


def _train_cmd(kind):
    @click.command(kind)
    @click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=Path("out/training"),
                  show_default=True, help="Folder for the generated training worlds.")
    @click.option("--world", "worlds", multiple=True, type=click.Path(file_okay=False, path_type=Path),
                  help="Train on these worlds instead (labelled, from mapstore synth).")
    @click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
                  help="Weights path without suffix (default: the package's default model).")
    @click.option("--epochs", type=int, default=None)
    @click.option("--seed", type=int, default=0, show_default=True)
    @click.option("--coco", multiple=True, type=click.Path(dir_okay=False, path_type=Path),
                  help="Detector only: a COCO detection file of real images with Mapillary class names.")
    @click.option("--mtsd", multiple=True, type=click.Path(file_okay=False, path_type=Path),
                  help="Detector only: a folder in the Mapillary Traffic Sign Dataset layout.")
    @quiet_opt
    def cmd(work, worlds, output, epochs, seed, coco, mtsd, quiet):
        with progress_bar(quiet) as cb:
            card, out = training_mod.train(kind, work, out=output, epochs=epochs, worlds=worlds, progress=cb, seed=seed,
                                         coco=coco, mtsd=mtsd)
        click.echo(f"trained the {kind} on {card['training'].get('frames', card['training'].get('samples'))} "
                   f"samples; weights in {out.with_suffix('.safetensors')}")

    cmd.help = f"Train the {kind} on synthetic training worlds (generated into --work if not given)."
    return cmd


def _eval_cmd(kind):
    @click.command(kind)
    @click.argument("worlds", nargs=-1, required=True, type=click.Path(file_okay=False, path_type=Path))
    @click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None)
    @click.option("--record", is_flag=True, help="Write the figures into the model's card.")
    def cmd(worlds, weights, record):
        res = eval_perception.evaluate(kind, worlds, weights=weights, record=record)
        for w, r in res.items():
            if kind == "segmenter":
                ious = ", ".join(f"{c} {v:.2f}" for c, v in r["iou"].items() if v is not None)
                click.echo(f"{w}: mean IoU {r['mean_iou']:.3f} on {r['frames']} frames ({ious})")
            else:
                click.echo(f"{w}: mAP@0.4 {r['mAP']:.3f} over {r['frames']} frames")
                for c, v in r["per_class"].items():
                    rec = "-" if v["recall"] is None else f"{v['recall']:.2f}"
                    pre = "-" if v["precision"] is None else f"{v['precision']:.2f}"
                    click.echo(f"  {c:<58} recall {rec:>5} precision {pre:>5} ({v['true']} true, {v['detected']} found)")

    cmd.help = f"Evaluate the {kind} on WORLDS (synthetic worlds' labelled truth)."
    return cmd


for _k in ("detector", "segmenter"):
    train.add_command(_train_cmd(_k))
    eval_.add_command(_eval_cmd(_k))


@click.command()
@click.argument("store", type=click.Path(dir_okay=False, path_type=Path), metavar="MAP.gpkg")
@click.option("--drive", required=True)
@click.option("--detector", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Detector: .safetensors weights of mapstore's, or a user's .onnx model (layout in the README).")
@click.option("--segmenter", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Segmenter weights.")
@click.option("--every", type=int, default=1, show_default=True, help="Every N-th frame.")
@click.option("--fast", is_flag=True,
              help="Sign proposals at half resolution: about twice as quick, fewer far signs (see README).")
@quiet_opt
def detect(store, drive, detector, segmenter, every, fast, quiet):
    """Detect traffic signs and segment the frames of a drive (one version)."""
    from mapstore.stages import detect as detect_mod
    from mapstore.store.store import Store

    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        r = detect_mod.run(s, drive, detector=detector, segmenter=segmenter, every=every, progress=cb, fast=fast)
        v = s.head()
    click.echo(f"{r['detections']} detections in {r['frames']} frames of {drive}; version {v}")
