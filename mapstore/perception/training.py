"""Training the segmenter and the detector on labelled synthetic worlds and real sets
(the data they are made of: :mod:`mapstore.perception.training_data`).
"""

import copy
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from mapstore.errors import BadInput
from mapstore.perception import spotting
from mapstore.perception.datasets import (
    NOT_SIGN,
    crops_from_coco,
    crops_from_mtsd,
    read_camvid,
    read_gtsdb,
    read_gtsrb_photos,
    seg_training_data,
    sign_box_labels,
    video_frame_list,
)
from mapstore.perception.detector import (
    CROP_PAD,
    SCORE_THRESHOLD,
    SPOT_INFER_WIDTH,
    DetectorNet,
)
from mapstore.perception.detector import weights_path as det_weights_path
from mapstore.perception.nets import (
    CROP,
    MODELS_DIR,
    REFINE_PAD,
    REFINE_SIZE,
    SEG_INPUT,
    SPOT_STRIDE,
    SPOT_WIDTH,
    BoxNet,
    SegNet,
    SignNet,
    SpotNet,
    for_inference,
    load_weights,
    read_card,
    save_model,
    to_tensor,
)
from mapstore.perception.segmenter import weights_path as seg_weights_path
from mapstore.perception.training_data import (
    augment_frames,
    background_frames,
    composites,
    cutouts,
    photo_composites,
    rare_pixels,
    real_negatives,
    real_seg_crops,
    real_training_crops,
    refiner_samples,
    spot_batch,
    spot_frames,
    spotter_negatives,
    training_worlds,
)
from mapstore.synth.writers import boxes_in_sight
from mapstore.taxonomy import BACKGROUND, DET_CLASSES, SEG_CLASSES, SEG_SIGN


@dataclass(frozen=True)
class Schedule:
    """How long and how fast :func:`fit_net` trains: passes over the data, minibatch size, peak rate."""

    epochs: int
    batch: int
    lr: float


def fit_net(net, x, y, schedule, rng, batch_fn, loss_fn, progress=None):
    """Train ``net`` on arrays (x, y): AdamW with a one-cycle schedule, shuffled minibatches.

    ``batch_fn(xb, yb)`` turns a minibatch into tensors (augmentation goes there), ``loss_fn(out, target)``.
    """
    epochs, batch, lr = schedule.epochs, schedule.batch, schedule.lr
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps = epochs * math.ceil(len(x) / batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    net.train()
    step = 0
    for _ in range(epochs):
        order = rng.permutation(len(x))
        for i in range(0, len(x), batch):
            b = order[i:i + batch]
            xt, yt = batch_fn(x[b], y[b])
            loss = loss_fn(net(xt), yt)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if progress:
                progress("train", step, steps)
    net.eval()
    return net


SEG_LOSSES = ("ce", "ce+dice")


def _check_loss(kind):
    if kind not in SEG_LOSSES:
        raise BadInput(f"unknown segmenter loss {kind!r}; use one of: {', '.join(SEG_LOSSES)}")
    return kind


def seg_loss(out, t, weight, kind="ce"):
    """The segmenter's loss: class-weighted cross-entropy (``ce``); ``ce+dice``: plus one minus the soft
    Dice score of each class present in the batch, which weighs a class by its own pixels rather than by
    its share of the image (docs/notes/segmenter-pole.md has what each loss gave).

    Pixels labelled NOT_SIGN (box-labelled frames: any class but sign) add -log(1 - p(sign)), counted
    as one pixel each beside the cross-entropy's."""
    _check_loss(kind)
    not_sign = t == NOT_SIGN
    t = torch.where(not_sign, 255, t)
    valid = t != 255
    ce = F.cross_entropy(out, t, weight=weight, ignore_index=255) if valid.any() else out.sum() * 0
    if not_sign.any():
        logp = torch.log_softmax(out, 1)
        others = torch.cat([logp[:, :SEG_SIGN], logp[:, SEG_SIGN + 1:]], 1)
        ns = -torch.logsumexp(others, 1)[not_sign]
        n_ce, n_ns = int(valid.sum()), len(ns)
        ce = (ce * n_ce + ns.sum()) / (n_ce + n_ns)
    if kind == "ce":
        return ce
    valid = valid.unsqueeze(1)
    prob = torch.softmax(out, 1) * valid
    onehot = F.one_hot(torch.where(t == 255, 0, t), out.shape[1]).permute(0, 3, 1, 2) * valid
    inter, total = (prob * onehot).sum((0, 2, 3)), (prob + onehot).sum((0, 2, 3))
    present = onehot.sum((0, 2, 3)) > 0
    dice = 1 - (2 * inter + 1) / (total + 1)
    return ce + dice[present].mean()


@dataclass(frozen=True)
class SegmenterRecipe:
    """How :func:`train_segmenter` trains: ``real_share`` and ``box_share`` of each batch are real crops and
    box-labelled crops (when those sets are given), the synthetic frames fill the rest; classes are weighted
    by (total / count) ** ``weight_power``; ``loss``: see :func:`seg_loss`; ``focus`` and ``paste`` (real
    frames only): see :func:`real_seg_crops`. ``box_zoom``: the smallest box-labelled crop, a share of the
    frame's width: the windowed sign gate shows the segmenter a quarter to a third of a frame around a
    far sign, so crops that small teach it signs at the scale it is asked about (CamVid's crops keep 0.6:
    smaller ones cost its whole frames' IoU)."""

    epochs: int = 12
    batch: int = 16
    seed: int = 0
    real_share: float = 0.6
    box_share: float = 0.25
    width: int = 16
    weight_power: float = 0.5
    loss: str = "ce"
    focus: float = 0.0
    paste: float = 0.0
    lr: float = 3e-3
    box_zoom: float = 0.6


def train_segmenter(worlds, recipe=SegmenterRecipe(), out=None, progress=None, real=None, boxes=None, start=None):
    """Train the segmenter on labelled synthetic worlds and, with ``real`` = (frames, label maps) such as
    CamVid's, on real crops; returns (model, card).

    ``boxes``: real frames with box labels (:func:`sign_box_labels`). An epoch is one pass over the
    synthetic frames' count of samples, whatever the mix. Classes are weighted (``recipe.weight_power``):
    poles and signs are a percent of the pixels and the map needs them.

    ``start``: weights (a path without suffix) to fine-tune instead of a fresh net, such as the CamVid
    net taught the synthetic worlds beside its own frames."""
    r = recipe
    epochs, batch, seed, real_share, box_share = r.epochs, r.batch, r.seed, r.real_share, r.box_share
    width, weight_power, loss, focus, paste = r.width, r.weight_power, r.loss, r.focus, r.paste
    _check_loss(loss)   # before the minutes of reading frames, not at the first batch
    if real is not None and boxes is not None and real_share + box_share > 1:
        raise BadInput(f"a batch cannot be {real_share:g} real crops and {box_share:g} box-labelled crops")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x, y = seg_training_data(worlds)
    counts = np.bincount(y.ravel(), minlength=len(SEG_CLASSES)).astype(np.float64)
    for lab in (real[1] if real is not None else []) + (boxes[1] if boxes is not None else []):
        counts += np.bincount(lab.ravel(), minlength=256)[:len(SEG_CLASSES)]
    weight = torch.tensor(((counts.sum() + 1) / (counts + 1)) ** weight_power, dtype=torch.float32)
    weight = weight / weight.mean()
    # box-labelled frames are labelled only around their signs: every crop of them is centred on one
    sets = [(s, share, f, rare_pixels(s[1]) if f else None, p, cutouts(s[1]) if p else None, z)
            for s, share, f, p, z in ((real, real_share, focus, paste, 0.6), (boxes, box_share, 1.0, 0.0, r.box_zoom))
            if s is not None]

    def batch_fn(xb, yb):
        for (fx, fy), share, f, rare, p, objects, z in sets:
            n = int(round(share * len(xb)))
            if n:
                rx, ry = real_seg_crops(rng, fx, fy, n, f, rare, p, objects, z)
                xb, yb = np.concatenate([xb[:len(xb) - n], rx]), np.concatenate([yb[:len(yb) - n], ry])
        xt, yt = to_tensor(augment_frames(rng, xb)), torch.from_numpy(yb)
        if rng.random() < 0.5:  # a mirrored street is still a street (sign faces are not mirrored classes here)
            xt, yt = torch.flip(xt, [3]), torch.flip(yt, [2])
        return xt, yt

    if start is not None:   # the net's width is the start's, whatever the recipe says
        width = int(read_card(start).get("width", 16))
    net = SegNet(width=width)
    if start is not None:
        load_weights(net, start)
    net = fit_net(net, x, y, Schedule(epochs, batch, r.lr), rng, batch_fn,
                  lambda out, t: seg_loss(out, t, weight, loss), progress)
    card = dict(model="SegNet", classes=SEG_CLASSES, input_size=SEG_INPUT, width=width,
                output_size=(SEG_INPUT[0] // 2, SEG_INPUT[1] // 2),
                training=dict(worlds=[str(w) for w in worlds], frames=len(x),
                              real_frames=0 if real is None else len(real[0]),
                              real_share=real_share if real is not None else 0, focus=focus,
                              paste=paste if real is not None else 0,
                              box_frames=0 if boxes is None else len(boxes[0]),
                              box_share=box_share if boxes is not None else 0,
                              box_zoom=r.box_zoom if boxes is not None else None,
                              # at 0 the worlds only set an epoch's length and add to the class counts
                              synthetic_share=round(1 - (real_share if real is not None else 0)
                                                    - (box_share if boxes is not None else 0), 6),
                              epochs=epochs,
                              batch=batch, seed=seed,
                              loss=f"{loss}: class-weighted cross-entropy (weights (total / count) ** {weight_power})"
                                   + (" + soft Dice" if loss == "ce+dice" else ""),
                              optimizer=f"AdamW + one-cycle {r.lr:g}",
                              start=None if start is None else Path(start).name))
    if out:
        save_model(net, out, card)
    return net, card


@dataclass(frozen=True)
class DetectorRecipe:
    """How :func:`train_detector` trains: the classifier's epochs and batch, the synthetic composites made
    of each class, the spotter's steps."""

    epochs: int = 10
    batch: int = 128
    seed: int = 0
    n_per_class: int = 150
    spot_steps: int = 3000
    spot_real_share: float | None = None   # the share of each spotter batch cut from the real frames (None: by count)
    spot_paste: float = 0.0   # the share of the worlds' spotter frames given drawn signs of any class
    spot_paste_photos: float = 0.0   # the share of those frames also given 1-2 GTSRB photographs (with gtsrb)
    refine_epochs: int = 10   # the box refiner's (0: none)
    refine_copies: int = 40   # jittered copies of each real box the refiner learns from
    photo_copies: int = 0   # composites of each GTSRB photograph the classifier learns (with gtsrb)
    refine_copies_synthetic: int = 6   # ... of each synthetic box (every third frame of the worlds)
    refine_shift: float = 0.3   # how far the refiner's training boxes are moved (a share of their size)
    refine_scale: float = 0.3   # ... and resized (the sigma of a log-normal factor)


def _refiner_frames(gtsdb, worlds, paste=0.0, seed=0):
    """The refiner's frames, one at a time: GTSDB frames at their own size and the worlds' labelled frames
    as the spotter learns them (at its width: the refiner sees a window scaled to its box, whatever the
    frame), ``paste`` of them given drawn signs of any class (a world holds only some: without them the
    refiner never sees a supplementary plate, wider than any GTSDB sign, and snaps it to the sign above)."""
    for path, boxes in gtsdb:
        if boxes:
            yield cv2.imread(str(path)), [b for b, _ in boxes]
    if worlds:
        yield from (f for f in spot_frames((), worlds, paste=paste, seed=seed) if f[1])


def train_refiner(gtsdb, worlds, recipe=DetectorRecipe(), progress=None):
    """Train the detector's box refiner (:class:`nets.BoxNet`) on jittered true boxes of the GTSDB frames
    ``gtsdb`` ([(path, [(box, class)])]) and the synthetic ``worlds``; returns (net, card entry)."""
    torch.manual_seed(recipe.seed)
    rng = np.random.default_rng(recipe.seed)
    jitter = dict(shift=recipe.refine_shift, scale=recipe.refine_scale)
    real = refiner_samples(rng, _refiner_frames(gtsdb, ()), recipe.refine_copies, **jitter)
    synthetic = refiner_samples(rng, _refiner_frames((), worlds, recipe.spot_paste, recipe.seed),
                                recipe.refine_copies_synthetic, **jitter)
    x, y = np.concatenate([real[0], synthetic[0]]), np.concatenate([real[1], synthetic[1]])
    if not len(x):
        raise BadInput("no sign boxes to train the box refiner on: give --gtsdb frames or worlds with signs in view")
    net = fit_net(BoxNet(), x, y, Schedule(recipe.refine_epochs, recipe.batch, 2e-3), rng,
                  lambda xb, yb: (to_tensor(augment_frames(rng, xb)), torch.from_numpy(yb)),
                  lambda out, t: F.smooth_l1_loss(out, t, beta=0.05), progress)
    entry = dict(size=REFINE_SIZE, pad=REFINE_PAD, epochs=recipe.refine_epochs, samples=len(x),
                 real_samples=len(real[0]), copies=recipe.refine_copies,
                 copies_synthetic=recipe.refine_copies_synthetic, paste=recipe.spot_paste, jitter=jitter,
                 gtsdb_frames=len(gtsdb), worlds=[str(w) for w in worlds], seed=recipe.seed)
    return net, entry


def _two_stage_start(start, why):
    """(DetectorNet with the weights ``start``, its card) of a two-stage detector that a stage starts from;
    ``why``: what the stage needs the spotter for, said when ``start`` has none."""
    path = det_weights_path(start)
    card = read_card(path)
    if "spotter" not in card:
        raise BadInput(f"{path.name} is not a two-stage detector (no spotter): {why}")
    net = DetectorNet(len(card["classes"]), refiner="refiner" in card)
    load_weights(net, path)
    return net, card


def add_refiner(start, worlds, gtsdb=(), recipe=DetectorRecipe(), progress=None):
    """A detector's spotter and classifier (weights ``start``) with a box refiner trained for them;
    returns (DetectorNet, card): the start's card with a ``refiner`` entry."""
    old, card = _two_stage_start(start, "a box refiner needs one")
    box, entry = train_refiner(gtsdb, worlds, recipe, progress)
    net = DetectorNet(len(card["classes"]), refiner=True)
    net.spot.load_state_dict(old.spot.state_dict())
    net.cls.load_state_dict(old.cls.state_dict())
    net.box.load_state_dict(box.state_dict())
    net.eval()
    card = {k: v for k, v in card.items() if k != "evaluation"}   # the evaluation was of the start's boxes
    card["model"] = "SpotNet spotter + SignNet classifier + BoxNet refiner"
    card["refiner"] = dict(entry, start=str(start))
    return net, card


def retrain_classifier(start, worlds, gtsdb=(), gtsrb=None, extra=None, recipe=DetectorRecipe(), progress=None):
    """A detector's spotter and box refiner (weights ``start``) with a new classifier trained for that spotter
    as :func:`train_detector` trains one (its step 2, the same sets); returns (DetectorNet, card): the start's
    card whose ``training`` entry is the new classifier's, the start's own kept in it as ``start_training``."""
    old, card = _two_stage_start(start, "there is no spotter to keep")
    refined = "refiner" in card
    new, new_card = train_detector(worlds, replace(recipe, refine_epochs=0), progress=progress, extra=extra,
                                   gtsdb=gtsdb, gtsrb=gtsrb, spotter=old.spot)
    net = DetectorNet(len(new_card["classes"]), refiner=refined)
    net.spot.load_state_dict(old.spot.state_dict())
    net.cls.load_state_dict(new.cls.state_dict())
    if refined:   # the refiner learnt the spotter's boxes, not the classifier's answers: it still fits
        net.box.load_state_dict(old.box.state_dict())
    net.eval()
    card = {k: v for k, v in card.items() if k != "evaluation"}   # the evaluation was of the old classifier
    card["classes"] = new_card["classes"]
    card["training"] = dict(new_card["training"], start=str(start), start_training=card.get("training"))
    return net, card


# a spotter trained further needs no long warm-up: its weights are good already
FINE_TUNE_WARMUP = 0.1


def fine_tune_spotter(start, worlds, gtsdb=(), gtsrb=None, recipe=DetectorRecipe(), lr=1e-3, progress=None):
    """A detector's classifier and box refiner (weights ``start``) behind its spotter trained further for
    ``recipe.spot_steps`` steps, as :func:`train_detector` trains one: the ``worlds``' frames, ``spot_paste`` of
    them given drawn signs and ``spot_paste_photos`` of those also GTSRB photographs of ``gtsrb``, and the GTSDB
    frames ``gtsdb``, ``spot_real_share`` of every batch. Returns (DetectorNet, card): the start's card, its
    ``spotter`` entry with a ``fine_tune`` entry (an earlier one kept in it as ``start_fine_tune``)."""
    net, card = _two_stage_start(start, "there is no spotter to train further")
    gtsdb = list(gtsdb)
    share = recipe.spot_real_share if gtsdb else None
    photo_share = recipe.spot_paste_photos if gtsrb is not None else 0.0
    paste = dict(paste=recipe.spot_paste, photo_share=photo_share,
                 photos=read_gtsrb_photos(gtsrb) if photo_share else None)
    if share is None:
        frames, real = spot_frames(gtsdb, worlds, seed=recipe.seed, **paste), None
    else:
        frames, real = spot_frames((), worlds, seed=recipe.seed, **paste), spot_frames(gtsdb, ())
    spot = train_spotter(frames, steps=recipe.spot_steps, lr=lr, seed=recipe.seed, progress=progress, real=real,
                         real_share=share or 0.5, start=net.spot, warmup=FINE_TUNE_WARMUP)
    net.spot.load_state_dict(spot.state_dict())
    net.eval()
    card = {k: v for k, v in card.items() if k != "evaluation"}   # the evaluation was of the start's spotter
    spotter = dict(card["spotter"])
    earlier = spotter.pop("fine_tune", None)
    spotter["fine_tune"] = dict(start=str(start), steps=recipe.spot_steps, lr=lr, warmup=FINE_TUNE_WARMUP,
                                real_share=share, paste=recipe.spot_paste, paste_photos=photo_share,
                                frames=len(frames), real_frames=len(real or ()), gtsdb_frames=len(gtsdb),
                                worlds=[str(w) for w in worlds], gtsrb=str(gtsrb) if gtsrb else None,
                                seed=recipe.seed, **(dict(start_fine_tune=earlier) if earlier else {}))
    card["spotter"] = spotter
    return net, card


def train_detector(worlds, recipe=DetectorRecipe(), out=None, progress=None, extra=None, gtsdb=(), gtsrb=None,
                   spotter=None):
    """Train the two-stage detector; returns (DetectorNet, card).

    1. The spotter (a heat map of sign centres) on GTSDB frames ``gtsdb`` ([(path, [(box, class)])]) and
       the synthetic ``worlds``' labelled frames.
    2. The box classifier on synthetic composites, real crops (GTSDB boxes jittered as the spotter gives
       them, the GTSRB folder ``gtsrb``, ``extra`` = (crops, class names) from COCO or MTSD files) and
       negatives: random real background boxes and what the trained spotter wrongly finds.
    ``spotter``: a trained SpotNet to keep (step 1 is skipped).
    """
    epochs, batch, seed, n_per_class, spot_steps = (recipe.epochs, recipe.batch, recipe.seed, recipe.n_per_class,
                                                    recipe.spot_steps)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gtsdb = list(gtsdb)
    share = recipe.spot_real_share if gtsdb else None
    photo_share = recipe.spot_paste_photos if gtsrb is not None else 0.0
    paste = dict(paste=recipe.spot_paste, photo_share=photo_share,
                 photos=read_gtsrb_photos(gtsrb) if photo_share and spotter is None else None)
    if spotter is not None:
        spot = spotter
    elif share is None:
        spot = train_spotter(spot_frames(gtsdb, worlds, seed=seed, **paste), steps=spot_steps,
                             seed=seed, progress=progress)
    else:   # more synthetic worlds must not thin out the real frames the spotter learns from
        spot = train_spotter(spot_frames((), worlds, seed=seed, **paste), steps=spot_steps,
                             seed=seed, progress=progress,
                             real=spot_frames(gtsdb, ()), real_share=share)
    net = DetectorNet(refiner=bool(recipe.refine_epochs))
    net.spot.load_state_dict(spot.state_dict())
    miner = for_inference(spot)   # the spotter alone, to mine its false alarms

    backgrounds = background_frames(worlds)
    x, y = composites(rng, backgrounds, n_per_class=n_per_class)
    hard = []
    for w in worlds:
        for bp in sorted(Path(w).glob("truth/boxes_day*.json")):
            boxes = boxes_in_sight(bp)   # a hidden sign's box is the facade in front of it: a fair negative
            # every third frame: red cars, facades and shop signs are what the spotter wrongly finds
            day_frames = video_frame_list(Path(w) / bp.stem.split("_")[-1] / "video.mp4", every=3)
            hard += spotter_negatives(miner, day_frames, {j: boxes.get(j * 3, []) for j in range(len(day_frames))})
    real_frames = (cv2.imread(str(p)) for p, _ in gtsdb)
    hard += spotter_negatives(miner, real_frames, {i: [b for b, _ in bx] for i, (_, bx) in enumerate(gtsdb)})
    hard += real_negatives(rng, gtsdb)
    bg = DET_CLASSES.index(BACKGROUND)
    rx, rn = real_training_crops(rng, gtsdb, gtsrb)
    if extra is not None and len(extra[0]):
        rx, rn = np.concatenate([rx, extra[0]]), list(rn) + list(extra[1])
    n_photo = 0
    if gtsrb is not None and recipe.photo_copies:
        px, pn = photo_composites(rng, backgrounds, *read_gtsrb_photos(gtsrb, with_classes=True), recipe.photo_copies)
        rx, rn, n_photo = np.concatenate([rx, px]), list(rn) + pn, len(px)
    parts_x = [x] + ([np.stack(hard)] if hard else []) + ([rx] if len(rx) else [])
    parts_y = [y] + ([np.full(len(hard), bg, np.int64)] if hard else []) + \
        ([np.array([DET_CLASSES.index(n) for n in rn], np.int64)] if len(rx) else [])
    x, y = np.concatenate(parts_x), np.concatenate(parts_y)
    cls = fit_net(SignNet(), x, y, Schedule(epochs, batch, 2e-3), rng,
                  lambda xb, yb: (to_tensor(augment_frames(rng, xb)), torch.from_numpy(yb)),
                  lambda out, t: F.cross_entropy(out, t, label_smoothing=0.05), progress)
    net.cls.load_state_dict(cls.state_dict())
    refiner = None
    if recipe.refine_epochs:
        box, refiner = train_refiner(gtsdb, worlds, recipe, progress)
        net.box.load_state_dict(box.state_dict())
    net.eval()
    model = "SpotNet spotter + SignNet classifier" + (" + BoxNet refiner" if refiner else "")
    card = dict(model=model, classes=DET_CLASSES, crop=CROP, crop_pad=CROP_PAD,
                threshold=SCORE_THRESHOLD, spotter=dict(width=SPOT_WIDTH, infer_width=SPOT_INFER_WIDTH,
                                                        stride=SPOT_STRIDE, steps=spot_steps,
                                                        real_share=share, paste=recipe.spot_paste,
                                                        paste_photos=photo_share),
                **(dict(refiner=refiner) if refiner else {}),
                training=dict(worlds=[str(w) for w in worlds], gtsdb_frames=len(gtsdb),
                              gtsdb_boxes=sum(len(b) for _, b in gtsdb), gtsrb=str(gtsrb) if gtsrb else None,
                              samples=len(x), hard_negatives=len(hard), real_samples=len(rx),
                              photo_composites=n_photo, epochs=epochs,
                              batch=batch, seed=seed, n_per_class=n_per_class))
    if out:
        save_model(net, out, card)
    return net, card


@dataclass(frozen=True)
class TrainOptions:
    """What ``mapstore train detector|segmenter`` trains on and how (:func:`train`).

    ``out``: the weights' path without suffix (default: the shipped model's); ``worlds``: synthetic training
    worlds (default: generated into the work folder). Detector: ``gtsdb`` (a GTSDB-layout folder, frames
    numbered within ``gtsdb_range``), ``gtsrb`` (a GTSRB folder), ``coco`` (COCO files) and ``mtsd`` (MTSD
    folders) add real frames and crops. Segmenter: ``camvid`` (its ``train`` split) adds real frames,
    ``real_share`` of each batch; ``gtsdb`` adds box-labelled frames (:func:`sign_box_labels`), ``box_share``;
    ``loss``, ``focus``, ``paste``, ``box_zoom``: see :class:`SegmenterRecipe`; ``start``: a segmenter to fine-tune (a
    shipped name or a path), ``lr``: the peak rate (default 3e-3, 1e-3 when fine-tuning). A detector ``start`` keeps
    that detector's spotter and trains its ``stage``: the box refiner (:func:`add_refiner`) or the classifier
    (:func:`retrain_classifier`); or ``stage`` spotter trains that spotter further (:func:`fine_tune_spotter`,
    ``lr`` its peak rate, default 1e-3)."""

    out: Path | None = None
    epochs: int | None = None
    worlds: tuple = ()
    seed: int = 0
    coco: tuple = ()
    mtsd: tuple = ()
    gtsdb: Path | None = None
    gtsdb_range: tuple = (100, 699)
    gtsrb: Path | None = None
    camvid: Path | None = None
    spot_steps: int | None = None    # None: DetectorRecipe's (a stage that keeps the spotter refuses a number)
    spot_real_share: float | None = None
    spot_paste: float = 0.0
    spot_paste_photos: float = 0.0
    photo_copies: int = 0
    loss: str = "ce"
    real_share: float = 0.6
    focus: float = 0.0
    box_share: float = 0.25
    box_zoom: float = 0.6
    paste: float = 0.0
    start: str | None = None
    stage: str = "refiner"
    lr: float | None = None
    command: str | None = None   # the command line, written into the card so that it can be run again


def train(kind, workdir, options=TrainOptions(), progress=None):
    """``mapstore train detector|segmenter``: train on training worlds and the real labelled sets of
    ``options``, save safetensors + card; returns (card, weights path)."""
    o = options
    if kind == "detector" and o.photo_copies and not o.gtsrb:
        raise BadInput("--photo-copies pastes the GTSRB photographs of --gtsrb on synthetic streets for the "
                       "classifier: give --gtsrb DIR too")
    if kind == "detector" and o.spot_paste_photos and not (o.gtsrb and o.spot_paste):
        raise BadInput("--spot-paste-photos pastes GTSRB photographs into the frames that --spot-paste gives drawn "
                       "signs: give --gtsrb DIR and --spot-paste P too")
    if o.stage != "refiner" and not (kind == "detector" and o.start):
        raise BadInput(f"--stage {o.stage} is the part of a detector to train again: give --start MODEL, the detector "
                       f"whose spotter is kept")
    worlds, out, epochs, seed, coco, mtsd = o.worlds, o.out, o.epochs, o.seed, o.coco, o.mtsd
    gtsdb, gtsdb_range, gtsrb, camvid = o.gtsdb, o.gtsdb_range, o.gtsrb, o.camvid
    worlds = [Path(w) for w in worlds] if worlds else training_worlds(workdir, progress=progress)
    out = Path(out) if out else MODELS_DIR / kind
    t0 = time.perf_counter()
    if kind == "segmenter":
        real = read_camvid(camvid, "train") if camvid else None
        boxes = sign_box_labels([f for f in read_gtsdb(gtsdb, *gtsdb_range) if f[1]]) if gtsdb else None
        start = seg_weights_path(o.start) if o.start else None
        lr = o.lr or (1e-3 if start else 3e-3)
        recipe = SegmenterRecipe(epochs=epochs or 12, seed=seed, real_share=o.real_share, box_share=o.box_share,
                                 loss=o.loss, focus=o.focus, paste=o.paste, lr=lr, box_zoom=o.box_zoom)
        net, card = train_segmenter(worlds, recipe, progress=progress, real=real, boxes=boxes, start=start)
        card["training"]["camvid"] = str(camvid) if camvid else None
        entry = card["training"]
    elif kind == "detector" and o.start and o.stage == "spotter":
        # the start's classifier and refiner are kept: what only they learn from would be ignored
        ignored = [flag for flag, given in (("--coco", coco), ("--mtsd", mtsd), ("--photo-copies", o.photo_copies),
                                            ("--epochs", epochs)) if given]
        if ignored:
            raise BadInput(f"--start {o.start} --stage spotter keeps that detector's classifier and refiner and "
                           f"trains its spotter further (for --spot-steps): leave out {', '.join(ignored)}")
        frames = read_gtsdb(gtsdb, *gtsdb_range) if gtsdb else []
        recipe = DetectorRecipe(seed=seed, spot_steps=o.spot_steps or DetectorRecipe.spot_steps,
                                spot_real_share=o.spot_real_share, spot_paste=o.spot_paste,
                                spot_paste_photos=o.spot_paste_photos)
        net, card = fine_tune_spotter(o.start, worlds, frames, gtsrb, recipe, lr=o.lr or 1e-3, progress=progress)
        entry = card["spotter"]["fine_tune"]
    elif kind == "detector" and o.start and o.stage == "classifier":
        # the start's spotter (and refiner) are kept: the settings only the spotter learns by would be ignored
        ignored = [flag for flag, given in (("--spot-steps", o.spot_steps), ("--spot-real-share", o.spot_real_share),
                                            ("--spot-paste", o.spot_paste),
                                            ("--spot-paste-photos", o.spot_paste_photos)) if given]
        if ignored:
            raise BadInput(f"--start {o.start} --stage classifier keeps that detector's spotter and trains only its "
                           f"classifier: leave out {', '.join(ignored)}, or train a whole detector without --start")
        extra, skipped = _extra_crops(coco, mtsd)
        frames = read_gtsdb(gtsdb, *gtsdb_range) if gtsdb else []
        recipe = DetectorRecipe(epochs=epochs or 14, seed=seed, photo_copies=o.photo_copies)
        net, card = retrain_classifier(o.start, worlds, frames, gtsrb, extra, recipe, progress=progress)
        card["training"]["real_skipped_labels"] = skipped
        entry = card["training"]
    elif kind == "detector" and o.start:
        # the start's spotter and classifier are kept: the sets only they learn from would be ignored
        ignored = [flag for flag, given in (("--coco", coco), ("--mtsd", mtsd), ("--gtsrb", gtsrb),
                                            ("--photo-copies", o.photo_copies), ("--spot-steps", o.spot_steps),
                                            ("--spot-real-share", o.spot_real_share),
                                            ("--spot-paste-photos", o.spot_paste_photos)) if given]
        if ignored:
            raise BadInput(f"--start {o.start} keeps that detector's classifier and trains only its box refiner, "
                           f"which learns from --gtsdb and the worlds: leave out {', '.join(ignored)}, or train a "
                           f"whole detector without --start")
        frames = read_gtsdb(gtsdb, *gtsdb_range) if gtsdb else []
        recipe = DetectorRecipe(seed=seed, refine_epochs=epochs or 10, spot_paste=o.spot_paste)
        net, card = add_refiner(o.start, worlds, frames, recipe, progress=progress)
        entry = card["refiner"]   # --epochs are the refiner's
    elif kind == "detector":
        extra, skipped = _extra_crops(coco, mtsd)
        frames = read_gtsdb(gtsdb, *gtsdb_range) if gtsdb else []
        recipe = DetectorRecipe(epochs=epochs or 14, seed=seed, spot_steps=o.spot_steps or DetectorRecipe.spot_steps,
                                spot_real_share=o.spot_real_share, spot_paste=o.spot_paste,
                                spot_paste_photos=o.spot_paste_photos, photo_copies=o.photo_copies)
        net, card = train_detector(worlds, recipe, progress=progress, extra=extra, gtsdb=frames, gtsrb=gtsrb)
        card["training"]["real_skipped_labels"] = skipped
        entry = card["training"]
    else:
        raise BadInput(f"unknown model {kind!r}; train detector or segmenter")
    entry["gtsdb"] = dict(folder=str(gtsdb), frames=list(gtsdb_range)) if gtsdb else None
    entry["seconds"] = round(time.perf_counter() - t0, 1)
    entry["threads"] = torch.get_num_threads()
    if o.command:
        entry["command"] = o.command
    card["licences"] = DATA_LICENCES
    save_model(net, out, card)
    return card, out


def _extra_crops(coco, mtsd):
    """The classifier's crops of COCO files and MTSD folders: ((crops, class names) or None, labels skipped)."""
    xs, names, skipped = [], [], 0
    for read, sources in ((crops_from_coco, coco), (crops_from_mtsd, mtsd)):
        for source in sources:
            x, n, k = read(source)
            xs.append(x), names.extend(n)
            skipped += k
    return ((np.concatenate(xs), names) if xs else None), skipped


# what each real set allows (their READMEs), written into the cards of models trained on them
DATA_LICENCES = {
    "gtsdb": "GTSDB (Houben et al., IJCNN 2013): free to use for any purpose (its ReadMe.txt)",
    "gtsrb": "GTSRB (Stallkamp et al., IJCNN 2011): the benchmark's training set, as GTSDB",
    "camvid": "CamVid (Brostow et al. 2009), SegNet's split: research use",
    "synthetic": "mapstore synth worlds: the project's own",
}


def train_spotter(frames, steps=3000, batch=16, lr=3e-3, seed=0, progress=None, real=None, real_share=0.5,
                  start=None, warmup=0.3):
    """Train the sign spotter on :func:`spot_frames` crops (AdamW, one-cycle, ``warmup`` of the steps rising);
    returns the net. ``real``: more spotter frames, ``real_share`` of every batch drawn from them; ``start``: a
    trained SpotNet to go on from (a copy is trained)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = SpotNet() if start is None else copy.deepcopy(start)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=warmup)
    net.train()
    n_real = int(round(real_share * batch)) if real else 0
    for step in range(steps):
        x, h, b, m = spot_batch(rng, frames, batch - n_real)
        if n_real:
            parts = spot_batch(rng, real, n_real)
            x = np.concatenate([parts[0], x])
            h, b, m = (torch.cat([p, q]) for p, q in zip(parts[1:], (h, b, m)))
        loss = spotting.loss(net(to_tensor(augment_frames(rng, x))), h, b, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if progress:
            progress("train spotter", step + 1, steps)
    net.eval()
    return net
