"""mapstore train and eval: the perception models."""

import json
import shlex
import sys
from pathlib import Path

import click

from mapstore.evaluation import perception as eval_perception
from mapstore.perception import training as training_mod
from mapstore.perception.nets import weights_file

from .options import json_opt, quiet_opt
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
    @click.option("--gtsdb", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                  help="Real frames in the GTSDB layout (gt.txt beside the images); the segmenter learns the sign "
                       "class from their boxes.")
    @click.option("--gtsdb-frames", default="100-699", show_default=True,
                  help="The GTSDB frame numbers to train on (hold the rest out).")
    @click.option("--gtsrb", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                  help="Detector only: real sign crops in the GTSRB training layout.")
    @click.option("--spot-steps", type=click.IntRange(min=1), default=None,
                  help="Detector only: training steps of the sign spotter (not with --stage classifier or "
                       "refiner, which keep it).  [default: 3000]")
    @click.option("--spot-real-share", type=click.FloatRange(0, 1, min_open=True), default=None,
                  help="Detector only, with --gtsdb: the share of each spotter batch cut from the GTSDB frames "
                       "(default: as many as their count among all frames).")
    @click.option("--spot-paste", type=click.FloatRange(0, 1), default=0.0, show_default=True,
                  help="Detector only: the share of the synthetic worlds' spotter frames given 1-3 drawn signs "
                       "of any of the map's classes (a world holds only some of them).")
    @click.option("--spot-paste-photos", type=click.FloatRange(0, 1), default=0.0, show_default=True,
                  help="Detector only, with --gtsrb and --spot-paste: the share of the frames given drawn signs "
                       "that also get 1-2 GTSRB photographs of signs (masked by their plate's outline).")
    @click.option("--photo-copies", type=click.IntRange(0, 20), default=0, show_default=True,
                  help="Detector only, with --gtsrb: the classifier also learns each GTSRB photograph (masked by "
                       "its plate's outline) pasted this many times on synthetic streets at dashcam sizes.")
    @click.option("--camvid", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                  help="Segmenter only: CamVid as SegNet splits it (its train split is used).")
    @click.option("--loss", type=click.Choice(training_mod.SEG_LOSSES), default="ce", show_default=True,
                  help="Segmenter only: cross-entropy, or cross-entropy plus soft Dice.")
    @click.option("--real-share", type=click.FloatRange(0, 1), default=0.6, show_default=True,
                  help="Segmenter only, with --camvid: the share of each batch that is real crops (1: real only).")
    @click.option("--box-share", type=click.FloatRange(0, 1), default=0.25, show_default=True,
                  help="Segmenter only, with --gtsdb: the share of each batch that is box-labelled GTSDB crops.")
    @click.option("--box-zoom", type=click.FloatRange(0.05, 1), default=0.6, show_default=True,
                  help="Segmenter only, with --gtsdb: the smallest box-labelled crop, a share of the frame's "
                       "width (the windowed sign gate looks at a quarter to a third of a frame around a far sign).")
    @click.option("--focus", type=click.FloatRange(0, 1), default=0.0, show_default=True,
                  help="Segmenter only: the share of real crops centred on a pole or sign pixel.")
    @click.option("--paste", type=click.FloatRange(0, 1), default=0.0, show_default=True,
                  help="Segmenter only: the share of real frames given 1-3 poles and signs of other frames "
                       "(copy-paste augmentation).")
    @click.option("--start", default=None, metavar="MODEL",
                  help="Segmenter: fine-tune these weights (a shipped name such as 'real', or a path without "
                       "suffix) instead of a fresh net. Detector: keep this detector's spotter and classifier and "
                       "train only its box refiner (--epochs are the refiner's, default 10); with --stage "
                       "classifier only its classifier, keeping its refiner; with --stage spotter its spotter "
                       "further, keeping the rest.")
    @click.option("--stage", type=click.Choice(["refiner", "classifier", "spotter"]), default="refiner",
                  show_default=True,
                  help="Detector only, with --start: the part trained again. The classifier learns from the same "
                       "sets as in a whole detector's training (--gtsdb, --gtsrb, --photo-copies, --coco, --mtsd); "
                       "the spotter goes on from its weights for --spot-steps, with the --spot-* settings, "
                       "--gtsdb and --gtsrb.")
    @click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
                  help="The peak learning rate of a segmenter, or of a spotter trained further (--stage "
                       "spotter).  [default: segmenter 3e-3, 1e-3 with --start; spotter 1e-3]")
    @quiet_opt
    def cmd(work, worlds, output, epochs, seed, coco, mtsd, gtsdb, gtsdb_frames, gtsrb, spot_steps, spot_real_share,
            spot_paste, spot_paste_photos, photo_copies, camvid, loss, real_share, box_share, box_zoom, focus, paste,
            start, stage, lr, quiet):
        rng = _frame_range(gtsdb_frames)
        with progress_bar(quiet) as cb:
            options = training_mod.TrainOptions(
                out=output, epochs=epochs, worlds=tuple(worlds), seed=seed, coco=tuple(coco), mtsd=tuple(mtsd),
                gtsdb=gtsdb, gtsdb_range=rng, gtsrb=gtsrb, camvid=camvid, spot_steps=spot_steps,
                spot_real_share=spot_real_share, spot_paste=spot_paste,
                spot_paste_photos=spot_paste_photos, photo_copies=photo_copies, loss=loss,
                real_share=real_share, focus=focus, box_share=box_share, box_zoom=box_zoom, paste=paste, start=start,
                stage=stage, lr=lr,
                command=shlex.join(["mapstore", *sys.argv[1:]]))
            card, out = training_mod.train(kind, work, options, progress=cb)
        held = eval_perception.held_out(kind, out, gtsdb=gtsdb, gtsdb_range=rng, camvid=camvid)
        # with --start a detector keeps all but one part: say what that part learned
        t = card["training"]
        if kind == "detector" and start:
            t = dict(refiner=card.get("refiner"), spotter=card["spotter"].get("fine_tune"), classifier=t)[stage]
        click.echo(f"trained the {kind} on {t.get('frames', t.get('samples'))} samples in {t['seconds']:.0f} s "
                   f"({t['threads']} threads); weights in {weights_file(out, '.safetensors')}, card beside them")
        for label, r in held.items():
            _echo_frames_result(label, r)

    cmd.help = (f"Train the {kind} on synthetic training worlds (generated into --work if not given) and the "
                f"real labelled sets given.")
    return cmd


def _frame_range(text):
    try:
        a, b = (int(v) for v in text.split("-"))
    except ValueError:
        raise click.BadParameter(f"{text!r}: give a range of frame numbers such as 100-699") from None
    return a, b


def _share(v):
    return "-" if v is None else f"{v:.3f}"


def _echo_frames_result(label, r):
    if "grid" in r:
        click.echo(f"{label}: window {r['window_factor']:g} x the box, at least {r['window_min_share']:g} of the "
                   f"frame's width, chosen ({r['chosen_by']}) of {len(r['grid'])}: accepts {r['accepted']:.3f} of "
                   f"{r['boxes']} signs, {r['false_accepted']:.3f} of the boxes without a sign; in the card")
    elif "gate" in r:
        click.echo(f"{label}: {r['frames']} frames, {r['boxes']} signs: the sign gate (support >= {r['gate']}) "
                   f"accepts {r['accepted']:.3f} (observe's rule {r['accepted_observe']:.3f}); "
                   f"{_share(r['false_accepted'])} of {r['false_boxes']} boxes without a sign "
                   f"({_share(r['false_accepted_observe'])})")
        if r.get("windowed_gate"):
            g = r["windowed_gate"]
            click.echo(f"  the card's windowed gate (window {g['window_factor']:g} x the box, at least "
                       f"{g['window_min_share']:g} of the frame), both stages: accepts {r['accepted_windowed']:.3f}; "
                       f"{_share(r['false_accepted_windowed'])} of the boxes without a sign")
        if "accepted_with_classifier" in r:
            click.echo(f"  as the pipeline applies it (the default detector's classifier gives a box at least "
                       f"{r['classifier_least_sign_probability']:.2f} sign, as a detection needs, and the segmenter "
                       f"accepts it): accepts {r['accepted_with_classifier']:.3f}; "
                       f"{_share(r['false_accepted_with_classifier'])} of the boxes without a sign")
        for w, v in r["by_width"].items():
            if v["boxes"]:
                win = f", windowed {v['accepted_windowed']:.2f}" if "accepted_windowed" in v else ""
                if "accepted_with_classifier" in v:
                    win += f", with classifier {v['accepted_with_classifier']:.2f}"
                click.echo(f"  {w:<12} {v['boxes']:>5} signs: accepted {v['accepted']:.2f} "
                           f"(observe {v['accepted_observe']:.2f}{win})")
    elif "ap_any" in r:
        prop = "" if r["proposal_recall"] is None else f", proposal recall {r['proposal_recall']:.3f}"
        mp = "-" if r["mAP"] is None else f"{r['mAP']:.3f}"
        click.echo(f"{label}: {r['frames']} frames, {r['boxes']} signs: AP@{r['iou']} (any class) {r['ap_any']:.3f}, "
                   f"recall {r['recall_any']:.3f}{prop}; mAP@{r['iou']} {mp} over the {r['mAP_classes']} classes "
                   f"with at least {r['min_class_boxes']} signs")
        for c, v in r["per_class"].items():
            ap = "-" if v["ap"] is None else f"{v['ap']:.2f}"
            click.echo(f"  {c:<62} AP {ap:>5} recall {v['recall']:.2f} ({v['true']} true, {v['detected']} found)")
    else:
        ious = ", ".join(f"{c} {v:.2f}" for c, v in r["iou"].items() if v is not None)
        click.echo(f"{label}: mean IoU {r['mean_iou']:.3f} on {r['frames']} frames ({ious})")


def _eval_cmd(kind):
    @click.command(kind)
    @click.argument("worlds", nargs=-1, type=click.Path(file_okay=False, path_type=Path))
    @click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None)
    @click.option("--record", is_flag=True, help="Write the figures into the model's card.")
    @json_opt
    def cmd(worlds, weights, record, as_json, **real):
        if not worlds and not any(real.get(k) for k in ("gtsdb", "coco", "camvid", "calibrate_gate")):
            raise click.UsageError("give synthetic WORLDS or a real labelled set (see --help)")
        real["gtsdb_frames"] = _frame_range(real["gtsdb_frames"])
        cal = real.get("calibrate_gate")
        if cal:   # a frame range of GTSDB, or a synthetic world's folder
            if Path(cal).is_dir():
                real["calibrate_gate"] = Path(cal)
            elif "-" in cal and not Path(cal).exists():
                real["calibrate_gate"] = _frame_range(cal)
            else:
                raise click.BadParameter(f"{cal!r}: give GTSDB frame numbers such as 100-699 or a synthetic "
                                         f"world's folder", param_hint="--calibrate-gate")
        res = eval_perception.evaluate(kind, worlds, weights=weights, record=record, **real)
        if as_json:
            click.echo(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "curve"} for k, v in res.items()},
                                  indent=1, default=float))
            return
        for w, r in res.items():
            if "ap_any" in r or "gate" in r or kind == "segmenter":
                _echo_frames_result(w, r)
            else:
                click.echo(f"{w}: mAP@0.4 {r['mAP']:.3f} over {r['frames']} frames")
                for c, v in r["per_class"].items():
                    rec = "-" if v["recall"] is None else f"{v['recall']:.2f}"
                    pre = "-" if v["precision"] is None else f"{v['precision']:.2f}"
                    click.echo(f"  {c:<58} recall {rec:>5} precision {pre:>5} ({v['true']} true, {v['detected']} "
                               "found)")
        if real.get("plot"):
            click.echo(f"precision-recall plot: {real['plot']}")

    cmd = click.option("--gtsdb", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                       help="Real frames in the GTSDB layout (gt.txt beside the images); for the segmenter, how "
                            "the sign gate treats their boxes.")(cmd)
    cmd = click.option("--gtsdb-frames", default="700-799", show_default=True,
                       help="The GTSDB frame numbers to evaluate on.")(cmd)
    if kind == "detector":
        cmd = click.option("--coco", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                           help="Real frames of a COCO detection file (Mapillary class names).")(cmd)
        cmd = click.option("--images", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                           help="The COCO file's images (default: beside it).")(cmd)
        cmd = click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), default=None,
                           help="Write a precision-recall PNG of the real-frame evaluation here.")(cmd)
    else:
        cmd = click.option("--calibrate-gate", "calibrate_gate", default=None, metavar="A-B|WORLD",
                           help="Choose the windowed sign gate and write it into the segmenter's card: on GTSDB "
                                "frames A-B (with --gtsdb; not those of --gtsdb-frames), or on day 1 of a "
                                "synthetic WORLD's true boxes (not one of the WORLDS evaluated).")(cmd)
        cmd = click.option("--camvid", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
                           help="Real frames of CamVid as SegNet splits it.")(cmd)
        cmd = click.option("--split", default="val", show_default=True, help="The CamVid split to evaluate on.")(cmd)
    cmd.help = (f"Evaluate the {kind} on WORLDS (synthetic worlds' labelled truth) and on real labelled frames: "
                + ("--gtsdb DIR or --coco FILE; per-class AP, a precision-recall PNG with --plot."
                   if kind == "detector" else "--camvid DIR [--split val]; per-class IoU; --gtsdb DIR: the sign "
                   "gate on real signs."))
    return cmd


for _k in ("detector", "segmenter"):
    train.add_command(_train_cmd(_k))
    eval_.add_command(_eval_cmd(_k))


@click.command()
@click.argument("store", type=click.Path(dir_okay=False, path_type=Path), metavar="MAP.gpkg")
@click.option("--drive", required=True)
@click.option("--detector", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Detector: .safetensors weights of mapstore's, a user's .onnx model (layout in docs/models.md), "
                   "or 'synthetic' (the earlier default, trained on synthetic worlds alone). Default, or 'real': "
                   "the shipped detector trained on real street frames and synthetic worlds.")
@click.option("--segmenter", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Segmenter: weights of mapstore's, or 'synthetic' (synthetic worlds alone). Default, or 'real': "
                   "the shipped segmenter trained on CamVid, GTSDB's signs and synthetic worlds.")
@click.option("--every", type=int, default=1, show_default=True, help="Every N-th frame.")
@click.option("--fast", is_flag=True,
              help="The sign spotter on a frame 3/4 as wide (the colour baseline: proposals at half size): "
                   "quicker, fewer far signs (docs/measurements.md).")
@quiet_opt
def detect(store, drive, detector, segmenter, every, fast, quiet):
    """Detect traffic signs and segment the frames of a drive (one version)."""
    from mapstore.stages import detect as detect_mod
    from mapstore.store.store import Store

    with Store.open(store, write=True) as s, progress_bar(quiet) as cb:
        r = detect_mod.run(s, drive, detector=detector, segmenter=segmenter, every=every, progress=cb, fast=fast)
        v = s.head()
    click.echo(f"{r['detections']} detections in {r['frames']} frames of {drive}; version {v}")
