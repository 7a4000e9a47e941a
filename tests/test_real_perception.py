"""Issue 14: perception on real labelled frames (GTSDB, GTSRB, CamVid, a real photo), the taxonomy
that names their classes, and the readers and evaluation commands a user runs on their own data."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
from conftest import REALDATA, need_realdata

from mapstore.errors import BadInput
from mapstore.evaluation import perception as eval_perception
from mapstore.perception import datasets, training, training_data
from mapstore.perception import detector as detector_mod
from mapstore.perception.nets import save_model
from mapstore.store.store import Store
from mapstore.synth.world import synth
from mapstore.taxonomy import (
    DET_CLASSES,
    GTSRB_CLASSES,
    MAP_CLASSES,
    OTHER_SIGN,
    SEG_CLASSES,
    SIGN_CLASSES,
    SIGN_COLORS,
    map_class,
)

GTSDB = REALDATA / "gtsdb_train"
CAMVID = REALDATA / "camvid"
GTSRB_CROPS = REALDATA / "gtsrb_subset"


def test_one_taxonomy_names_the_german_classes_in_mapillary_terms():
    assert map_class(1) == "regulatory--maximum-speed-limit-30--g1"
    assert map_class("14") == "regulatory--stop--g1" and map_class(13) == "regulatory--yield--g1"
    # the paper's classes and the German ones are one vocabulary: a real 30 limit is the synthetic one
    assert GTSRB_CLASSES[1] in SIGN_CLASSES and GTSRB_CLASSES[38] == "regulatory--keep-right--g1"
    assert len(GTSRB_CLASSES) == 43 and set(GTSRB_CLASSES.values()) <= set(MAP_CLASSES)
    # a class the map does not know is other-sign, never a wrong name
    assert map_class(43) == OTHER_SIGN and map_class("warning--kangaroos--g1") == OTHER_SIGN
    assert map_class("regulatory--no-entry--g1") == "regulatory--no-entry--g1"
    assert MAP_CLASSES[:len(SIGN_CLASSES)] == SIGN_CLASSES and len(set(MAP_CLASSES)) == len(MAP_CLASSES)
    assert DET_CLASSES[-1] == "background" and all(c in SIGN_COLORS for c in MAP_CLASSES)
    assert SIGN_COLORS["regulatory--priority-road--g4"] == "yellow"
    assert SIGN_COLORS["regulatory--go-straight--g1"] == "blue"


def test_gtsdb_reader_keeps_the_split_and_every_frame(tmp_path):
    need_realdata()
    train = datasets.read_gtsdb(GTSDB, 100, 699)
    held = datasets.read_gtsdb(GTSDB, 700, 799)
    assert (len(train), sum(len(b) for _, b in train)) == (600, 811)
    assert (len(held), sum(len(b) for _, b in held)) == (100, 120)
    # frames without a sign are kept: they are the negatives
    assert any(not b for _, b in held)
    path, boxes = held[0]
    assert path.name == "00700.jpg" and boxes == [((848.0, 348.0, 913.0, 406.0), "regulatory--yield--g1")]
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(GTSDB / "00700.jpg", bad / "00700.jpg")
    (bad / "gt.txt").write_text("00700.ppm;848;348;913\n")
    with pytest.raises(BadInput, match=r"gt.txt:1: expected name;x0;y0;x1;y1;class"):
        datasets.read_gtsdb(bad)
    with pytest.raises(BadInput, match="no gt.txt"):
        datasets.read_gtsdb(tmp_path)


def test_every_real_sign_of_gtsdb_has_its_class_shape():
    """The shape rule that drops a banner read as a stop sign keeps every one of GTSDB's 931 real signs (boxes
    of 1.0-1.26 width over height, the triangles the widest)."""
    from mapstore.perception.tracking import DetectionTrack, shape_fits
    need_realdata()
    boxes = [b for _, bs in datasets.read_gtsdb(GTSDB) for b in bs]
    assert len(boxes) == 931
    assert all(shape_fits(DetectionTrack(c, [dict(box=b)]), 1360, 800) for b, c in boxes)


def test_gtsrb_and_camvid_readers():
    need_realdata()
    x, names = datasets.read_gtsrb(REALDATA / "gtsrb_subset")
    assert x.shape == (1290, 32, 32, 3) and len(set(names)) == 43 and OTHER_SIGN not in names
    frames, labels = datasets.read_camvid(CAMVID, "val")
    assert len(frames) == 101 and frames[0].shape == (360, 480, 3) and labels[0].shape == (360, 480)
    raw = cv2.imread(str(CAMVID / "valannot" / "0016E5_07959.png"), cv2.IMREAD_GRAYSCALE)
    mapped = labels[[i for i, p in enumerate(sorted((CAMVID / "val").iterdir())) if p.stem == "0016E5_07959"][0]]
    # sign-symbol (6) is the segmenter's traffic-sign, tree (5) its vegetation, unlabelled (11) ignored
    assert np.all(mapped[raw == 6] == SEG_CLASSES.index("traffic-sign"))
    assert np.all(mapped[raw == 5] == SEG_CLASSES.index("vegetation"))
    assert np.all(mapped[raw == 11] == 255) and set(np.unique(mapped)) <= set(range(8)) | {255}


def test_a_gtsrb_table_with_a_damaged_row_is_named(tmp_path):
    """The training's reader of the GTSRB layout, and ``synth --real-faces``'s: a row it cannot read is
    named with its table, and a folder without tables is refused, before any crop is read."""
    from mapstore.io import gtsrb
    from mapstore.synth import faces

    stop = tmp_path / "stop"
    stop.mkdir()
    (stop / "GT-00014.csv").write_text("Filename;Width;Height;Roi.X1;Roi.Y1;Roi.X2;Roi.Y2;ClassId\n"
                                       "a.ppm;30;30;5;5;25;25;14\nb.ppm;30;30;5;5;25;;14\n")
    rows = gtsrb.rows(tmp_path)
    assert next(rows) == (stop / "a.ppm", (5.0, 5.0, 25.0, 25.0), 14)
    with pytest.raises(BadInput, match="GT-00014.csv: a row without"):
        next(rows)
    with pytest.raises(BadInput, match="holds no GTSRB-layout folders"):
        faces.read_faces(stop)


def test_gtsrb_photographs_are_pasted_on_other_streets_for_the_classifier():
    """``train detector --photo-copies``: each photograph, with its class, pasted on background crops at a
    dashcam's sizes, boxed as the spotter boxes: a classifier crop that shows the photographed face and
    the street it was pasted on, not the crop it came in."""
    need_realdata()
    photos, names = datasets.read_gtsrb_photos(GTSRB_CROPS, min_px=24, with_classes=True)
    assert len(names) == len(photos) and set(names) <= set(DET_CLASSES)
    street = np.zeros((360, 640, 3), np.uint8)
    street[:, :, 1] = 200                                          # a green street: what is not green is sign
    pick = [names.index("regulatory--yield--g1"), names.index("regulatory--stop--g1")]
    x, n = training_data.photo_composites(np.random.default_rng(0), [street], photos[pick], [names[i] for i in pick], 3)
    assert x.shape == (6, 32, 32, 3) and n == ["regulatory--yield--g1"] * 3 + ["regulatory--stop--g1"] * 3
    for crop in x:
        green = (crop[..., 1] > 150) & (crop[..., 0] < 60) & (crop[..., 2] < 60)
        assert 0.02 < green.mean() < 0.9   # the face with some street around it
    assert len({c.tobytes() for c in x}) == 6


def test_gtsrb_photographs_are_cut_to_their_plate_and_pasted_as_signs_for_the_spotter(tmp_path):
    """``train detector --spot-paste-photos``: GTSRB crops, cut to their region of interest and masked by
    their plate's outline (a yield is a point-down triangle, a limit a disc), pasted into spotter frames
    with the box of the plate and not of the square crop."""
    need_realdata()
    photos = datasets.read_gtsrb_photos(GTSRB_CROPS, min_px=24)
    assert photos.shape[1:] == (64, 64, 4) and 900 < len(photos) < 1290   # the crops under 24 px left out
    yield_ = datasets.plate_mask("yield", 64) > 127
    assert yield_[2, 32] and yield_[2, 2] and not yield_[60, 4] and yield_[58, 32]   # wide at the top
    disc = datasets.plate_mask("round", 64) > 127
    assert disc[32, 32] and not disc[1, 1] and abs(disc.mean() - np.pi / 4) < 0.03
    # every photo carries one of the outlines: two of its corners or more are street, not sign
    corners = photos[:, [0, 0, -1, -1], [0, -1, 0, -1], 3] < 128
    assert (corners.sum(1) >= 2).all() and (photos[:, 32, 32, 3] > 127).all()
    rng = np.random.default_rng(0)
    img = np.full((360, 640, 3), 90, np.uint8)
    boxes = training_data.paste_signs(rng, img, [], 0, size=(40, 41), photos=photos[:1], n_photos=3)
    assert len(boxes) == 3
    for x0, y0, x1, y1 in boxes:
        patch = img[int(y0):int(y1), int(x0):int(x1)]
        assert 30 <= x1 - x0 <= 41 and (patch != 90).any()
        assert (img[int(y0), int(x0)] == 90).all()   # a corner of the disc's box is the frame's own
    # photographs without the folder or the frames to paste them in are refused before anything trains
    for opts in (dict(spot_paste=0.5), dict(gtsrb=GTSRB_CROPS)):
        with pytest.raises(BadInput, match="--spot-paste-photos .* --gtsrb DIR and --spot-paste P"):
            training.train("detector", tmp_path, training.TrainOptions(spot_paste_photos=0.5, **opts))
    assert not any(tmp_path.iterdir())


def test_shipped_detector_finds_real_signs_on_held_out_gtsdb_frames(tmp_path, run_cli):
    """The default detector on 40 of the held-out frames (docs/measurements.md has all 100); ``real``, the
    name users' scripts give, is the same weights."""
    need_realdata()
    assert detector_mod.weights_path("real") == detector_mod.weights_path(None)
    frames = datasets.read_gtsdb(GTSDB, 700, 739)
    det = detector_mod.load_detector()
    r = eval_perception.eval_detector_frames(det, frames)
    assert r["boxes"] >= 30 and r["proposal_recall"] >= 0.85 and r["ap_any"] >= 0.7, r
    # one frame's signs, each found with its class and no other: 00701's 50 limit under a priority-road sign
    (path, boxes), = datasets.read_gtsdb(GTSDB, 701, 701)
    found = det.detect(cv2.imread(str(path)))
    for box, cls in boxes:
        assert any(d.sign_class == cls and detector_mod.box_iou(d.box, box) >= 0.5 for d in found), (box, cls, found)
    assert len(found) == len(boxes), found
    # the same frames through the user's COCO file
    images = [{"id": i, "file_name": p.name, "width": 1360, "height": 800} for i, (p, _) in enumerate(frames)]
    cats = sorted({c for _, b in frames for _, c in b})
    anns = [{"id": k, "image_id": i, "category_id": cats.index(c), "bbox": [x0, y0, x1 - x0, y1 - y0]}
            for k, (i, (x0, y0, x1, y1), c) in enumerate((i, b, c) for i, (_, bs) in enumerate(frames) for b, c in bs)]
    coco = tmp_path / "gt.json"
    coco.write_text(json.dumps(dict(images=images, annotations=anns,
                                    categories=[{"id": k, "name": c} for k, c in enumerate(cats)])))
    png = tmp_path / "pr.png"
    res = run_cli("eval", "detector", "--weights", "real", "--coco", coco, "--images", GTSDB, "--plot", png, "--json")
    assert res.exit_code == 0, res.output
    got = json.loads(res.stdout)["coco gt.json"]
    assert got["ap_any"] == pytest.approx(r["ap_any"]) and got["boxes"] == r["boxes"]
    assert png.stat().st_size > 10_000 and cv2.imread(str(png)) is not None
    res = run_cli("eval", "detector")
    assert res.exit_code == 2 and "give synthetic WORLDS or a real labelled set" in res.output
    res = run_cli("eval", "detector", "--weights", "real", "--gtsdb", GTSDB, "--gtsdb-frames", "700-704", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["gtsdb 700-704"]["frames"] == 5, res.output
    res = run_cli("eval", "detector", "--gtsdb", GTSDB, "--gtsdb-frames", "700")
    assert res.exit_code == 2 and "give a range of frame numbers such as 100-699" in res.output


def test_the_shipped_real_segmenter_sees_real_street_frames(run_cli):
    """The default segmenter (``--segmenter real`` names it too) on CamVid val and on GTSDB frames no
    segmenter trained on: the mean IoU, vehicles the occlusion rule can use, and a sign gate that accepts
    real signs while it rejects the empty places the synthetic-only segmenter takes for signs
    (docs/measurements.md has all 100 frames)."""
    need_realdata()
    res = run_cli("eval", "segmenter", "--weights", "real", "--camvid", CAMVID, "--gtsdb", GTSDB,
                  "--gtsdb-frames", "750-799", "--json")
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    cv, gate = r["camvid val"], r["sign gate, gtsdb 750-799"]
    assert cv["frames"] == 101 and cv["mean_iou"] >= 0.55 and cv["iou"]["vehicle"] > 0.4, cv
    assert cv["iou"]["traffic-sign"] > 0.25, cv
    assert gate["boxes"] >= 50 and gate["accepted"] > 0.25 and gate["false_accepted"] < 0.1, gate
    # the card's windowed gate, chosen on frames 500-699 (the segmenter learned the boxes of 100-499): far
    # more of the real signs, few more empty places
    assert gate["windowed_gate"]["chosen_on"] == "gtsdb 500-699", gate
    assert gate["accepted_windowed"] > gate["accepted"] + 0.2 and gate["false_accepted_windowed"] < 0.1, gate
    # as the pipeline applies it, with the default detector's classifier: the same real signs, few empty places
    assert gate["accepted_with_classifier"] > gate["accepted_windowed"] - 0.05, gate
    assert gate["false_accepted_with_classifier"] < 0.05, gate
    from mapstore.perception.segmenter import Segmenter

    synthetic = eval_perception.eval_sign_gate(Segmenter("synthetic"), datasets.read_gtsdb(GTSDB, 750, 799))
    assert synthetic["false_accepted"] > gate["false_accepted"] + 0.05, synthetic
    res = run_cli("eval", "segmenter", "--weights", "real", "--gtsdb", GTSDB, "--gtsdb-frames", "750-751")
    assert res.exit_code == 0 and "the sign gate (support >= 0.15) accepts" in res.output, res.output


def test_a_real_photo_end_to_end_finds_its_stop_sign(tmp_path, run_cli):
    """The default pair, no option given, on a real 3840x2160 photo: the STOP sign is detected, named, and
    held by the sign gate that build-map and observe read; ``--detector real --segmenter real`` (users'
    scripts) name the same weights and give the same rows."""
    need_realdata()
    photos = tmp_path / "sony"
    photos.mkdir()
    for n in ("DSC00001.JPG", "DSC00497.JPG"):
        shutil.copy(REALDATA / "mapillary_tools_samples" / n, photos / n)
    s = tmp_path / "m.gpkg"
    assert run_cli("init", s).exit_code == 0
    r = run_cli("ingest", s, photos, "--drive", "sony", "--vehicle", "cam", "-q")
    assert r.exit_code == 0, r.output
    r = run_cli("detect", s, "--drive", "sony", "-q")
    assert r.exit_code == 0, r.output
    from mapstore.perception.segmenter import box_support
    from mapstore.perception.tracking import MIN_BOX_SUPPORT
    from mapstore.store.blobs import unpack_probs
    from mapstore.taxonomy import SEG_SIGN

    with Store.open(s) as store:
        d = store.read("frame_detections")
        seg = store.read("frame_segmentations")
    stop = d[(d["frame_index"] == 0) & (d["sign_class"] == "regulatory--stop--g1")]   # DSC00001.JPG
    # the octagon stands at about x 2980-3110, y 1125-1255 of the 3840x2160 photo
    assert len(stop) >= 1, d[["frame_index", "sign_class", "score"]]
    b = stop.iloc[0]
    assert 2900 < (b["box_x0"] + b["box_x1"]) / 2 < 3200 and 1050 < (b["box_y0"] + b["box_y1"]) / 2 < 1330
    p = unpack_probs(seg[seg["frame_index"] == 0].iloc[0]["probs"])
    box = (b["box_x0"], b["box_y0"], b["box_x1"], b["box_y1"])
    # the whole photo's map already calls the octagon sign, and the windowed gate's support is stored
    assert box_support(p.argmax(0) == SEG_SIGN, box, 3840, 2160) >= MIN_BOX_SUPPORT
    assert d["sign_support"].notna().all() and b["sign_support"] >= MIN_BOX_SUPPORT
    r = run_cli("detect", s, "--drive", "sony", "--detector", "real", "--segmenter", "real", "-q")
    assert r.exit_code == 0, r.output
    with Store.open(s) as store:
        again = store.read("frame_detections")
        assert store.versions()[-1]["params"]["segmenter"] == "real"
    cols = ["frame_index", "sign_class", "box_x0", "box_y0", "box_x1", "box_y1"]
    assert again[cols].reset_index(drop=True).equals(d[cols].reset_index(drop=True))


def test_a_spotter_is_trained_further_behind_a_kept_classifier_and_refiner(tmp_path):
    """`train detector --start real --stage spotter`, CI-sized: the spotter goes on from the shipped one on
    GTSDB frames and a tiny world's frames given drawn signs and GTSRB photographs; the classifier and refiner
    are the shipped ones, and the card says how the spotter was trained further, twice over."""
    need_realdata()
    world = tmp_path / "w"
    synth(world, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=5)
    frames = datasets.read_gtsdb(GTSDB, 100, 103)
    recipe = training.DetectorRecipe(spot_steps=2, spot_real_share=0.5, spot_paste=1.0, spot_paste_photos=1.0)
    net, card = training.fine_tune_spotter("real", [world], frames, GTSRB_CROPS, recipe, lr=1e-4)
    shipped = detector_mod.Detector("real")
    t = card["spotter"]["fine_tune"]
    assert t["start"] == "real" and t["steps"] == 2 and t["real_frames"] == 4 and t["frames"] > 5
    assert t["paste_photos"] == 1.0 and "evaluation" not in card and card["refiner"] == shipped.card["refiner"]
    for part, kept in (("spot", False), ("box", True), ("cls", True)):
        same = zip(getattr(net, part).state_dict().values(), getattr(shipped.net, part).state_dict().values())
        assert all(torch.equal(a, b) for a, b in same) == kept, part
    save_model(net, tmp_path / "det", card)
    _, again = training.fine_tune_spotter(tmp_path / "det", [world], frames, None, recipe, lr=1e-4)
    assert again["spotter"]["fine_tune"]["start_fine_tune"] == t and again["spotter"]["fine_tune"]["gtsrb"] is None


def test_detector_training_on_real_and_synthetic_data_tiny(tmp_path):
    """`train detector --start real --stage classifier`, CI-sized: a box classifier trained on a few real
    frames, the GTSRB crops and photographs and a tiny world, behind the shipped spotter and refiner, both
    kept: its weights load, its card keeps the start's training, and its best detection of a real frame is
    a labelled sign."""
    need_realdata()
    world = tmp_path / "w"
    synth(world, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=5)
    frames = datasets.read_gtsdb(GTSDB, 100, 107)
    shipped = detector_mod.Detector("real")
    recipe = training.DetectorRecipe(epochs=1, n_per_class=4, photo_copies=1)
    net, card = training.retrain_classifier("real", [world], frames, GTSRB_CROPS, recipe=recipe)
    t = card["training"]
    assert t["gtsdb_frames"] == 8 and t["real_samples"] > t["photo_composites"] > 900
    assert t["start"] == "real" and t["start_training"] == shipped.card["training"] and "evaluation" not in card
    save_model(net, tmp_path / "det", card)
    det = detector_mod.Detector(tmp_path / "det")
    assert det.two_stage and det.classes == DET_CLASSES and det.card["refiner"] == shipped.card["refiner"]
    for part, kept in (("spot", True), ("box", True), ("cls", False)):
        same = zip(getattr(det.net, part).state_dict().values(), getattr(shipped.net, part).state_dict().values())
        assert all(torch.equal(a, b) for a, b in same) == kept, part
    hits = 0
    for path, boxes in frames:
        out = det.detect(cv2.imread(str(path)))
        assert all(d.sign_class in MAP_CLASSES for d in out)
        if out and boxes:
            top = max(out, key=lambda d: d.score)
            hits += max(detector_mod.box_iou(top.box, b) for b, _ in boxes) >= 0.5
    assert hits >= len(frames) // 2, hits


def _untrained_segmenter(path, card):
    from mapstore.perception import nets
    from mapstore.perception.segmenter import Segmenter

    torch.manual_seed(0)
    nets.save_model(nets.SegNet(width=card["width"]), path, card)
    return Segmenter(path)


def test_segmenter_trains_on_camvid_crops_and_is_scored_at_label_resolution(tmp_path):
    """The real-data training path (CamVid crops in every batch) and the CamVid evaluation, CI-sized: ten
    steps already learn some of CamVid's road or sky, which an untrained net gets none of."""
    need_realdata()
    frames, labels = datasets.read_camvid(CAMVID, "train")
    world = tmp_path / "w"
    synth(world, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=5)
    boxes = datasets.sign_box_labels([f for f in datasets.read_gtsdb(GTSDB, 100, 110) if f[1]][:4])
    recipe = training.SegmenterRecipe(epochs=10, batch=8, loss="ce+dice", real_share=0.5, box_share=0.25, focus=0.5)
    net, card = training.train_segmenter([world], recipe, real=(frames[:16], labels[:16]), boxes=boxes)
    assert card["training"]["real_frames"] == 16 and card["training"]["real_share"] == 0.5
    assert card["training"]["box_frames"] == 4 and card["training"]["focus"] == 0.5
    assert card["training"]["synthetic_share"] == 0.25
    assert card["training"]["loss"].endswith("+ soft Dice")
    with pytest.raises(BadInput, match="cannot be 0.9 real crops and 0.25 box-labelled"):
        training.train_segmenter([world], training.SegmenterRecipe(real_share=0.9), real=(frames[:2], labels[:2]),
                                 boxes=boxes)
    from mapstore.perception import nets
    from mapstore.perception.segmenter import Segmenter

    nets.save_model(net, tmp_path / "seg", card)
    vx, vy = datasets.read_camvid(CAMVID, "val")
    r = eval_perception.eval_segmenter_frames(Segmenter(tmp_path / "seg"), vx[:3], vy[:3])
    assert r["frames"] == 3 and set(r["iou"]) == set(SEG_CLASSES)
    assert all(v is None or 0 <= v <= 1 for v in r["iou"].values())
    # ten steps on 3 validation frames move by points with torch's thread count (the order of its sums):
    # asked of the mean, and of road or sky, not of each
    assert max(r["iou"]["road"], r["iou"]["sky"]) > 0.1, r["iou"]
    untrained = eval_perception.eval_segmenter_frames(_untrained_segmenter(tmp_path / "seg0", card), vx[:3], vy[:3])
    assert r["mean_iou"] > untrained["mean_iou"] + 0.05, (r["mean_iou"], untrained["mean_iou"])
    # a 4:3 CamVid frame is not squeezed into 16:9: the output keeps its aspect
    prob = Segmenter(tmp_path / "seg").probabilities([vx[0]], keep_aspect=True)
    assert prob.shape[2:] == (120, 160)


def test_the_dice_term_scores_each_class_by_its_own_pixels_and_skips_unlabelled_ones():
    import torch

    t = torch.zeros(1, 4, 8, dtype=torch.long)
    t[0, :, 7] = 2          # a thin pole: one column
    t[0, 0, :] = 255        # an unlabelled row
    w = torch.ones(3)
    right = torch.nn.functional.one_hot(torch.where(t == 255, 0, t), 3).permute(0, 3, 1, 2).float() * 20
    missed = right.clone()
    missed[0, :, :, 7] = right[0, :, :, 0]   # the pole called background
    dice = [training.seg_loss(o, t, w, "ce+dice") - training.seg_loss(o, t, w, "ce") for o in (right, missed)]
    assert float(dice[0]) < 0.01
    # 3 labelled pole pixels of 24 missed: the pole's Dice loss is 0.75, the background's 0.07, their mean 0.41
    assert float(dice[1]) > 0.35
    flipped = right.clone()
    flipped[0, :, 0, :] = -right[0, :, 0, :]  # the unlabelled row predicted anything at all
    same = [float(training.seg_loss(o, t, w, "ce+dice")) for o in (flipped, right)]
    assert same[0] == pytest.approx(same[1], abs=1e-6)
    with pytest.raises(BadInput, match="unknown segmenter loss"):
        training.seg_loss(right, t, w, "ohem")


def test_gtsdb_boxes_label_the_sign_class_and_the_ring_around_it():
    """Box labels (issue 14): an ellipse inside each sign box is sign, a ring around it is not-sign, the
    rest of the frame unknown; crops of them are centred on a sign."""
    need_realdata()
    frames = [f for f in datasets.read_gtsdb(GTSDB, 100, 130) if f[1]][:4]
    x, y = datasets.sign_box_labels(frames)
    sign = SEG_CLASSES.index("traffic-sign")
    for (_, boxes), img, lab in zip(frames, x, y):
        assert img.shape[:2] == lab.shape == (800, 1360)
        assert set(np.unique(lab)) <= {sign, datasets.NOT_SIGN, 255}
        for (x0, y0, x1, y1), _ in boxes:
            cx, cy = int((x0 + x1) / 2), int((y0 + y1) / 2)
            assert lab[cy, cx] == sign and lab[int(y0), int(x0)] == 255      # centre sign, corner unknown
            assert lab[cy, min(1359, int(x1 + 0.8 * (x1 - x0)))] in (datasets.NOT_SIGN, sign, 255)
        assert (lab == sign).sum() < 0.01 * lab.size and (lab == datasets.NOT_SIGN).any()
        assert lab[0, 0] == 255 or any(b[1] < 2 * (b[3] - b[1]) for b, _ in boxes)
    rare = training_data.rare_pixels(y)
    crops_x, crops_y = training_data.real_seg_crops(np.random.default_rng(0), x, y, 12, 1.0, rare)
    assert crops_x.shape == (12, 180, 320, 3) and all((c == sign).any() for c in crops_y)
    # --box-zoom: crops down to a quarter of the frame show the same signs at about twice the size
    zoomed = training_data.real_seg_crops(np.random.default_rng(0), x, y, 12, 1.0, rare, zoom=0.25)[1]
    assert all((c == sign).any() for c in zoomed)
    assert np.mean([(c == sign).sum() for c in zoomed]) > 1.8 * np.mean([(c == sign).sum() for c in crops_y])


def test_poles_and_signs_pasted_into_other_frames_keep_their_row_and_pixels():
    """Copy-paste augmentation (``--paste``): a pole with its sign, cut by its label, lands in another frame
    at its own rows, image and label together."""
    pole, sign, road = (SEG_CLASSES.index(c) for c in ("pole", "traffic-sign", "road"))
    src_i, src_l = np.zeros((60, 80, 3), np.uint8), np.full((60, 80), road, np.int64)
    src_l[10:50, 40:42], src_i[10:50, 40:42] = pole, 200          # a pole with a sign on top
    src_l[5:12, 37:45], src_i[5:12, 37:45] = sign, 90
    src_l[52:55, 5:7] = pole                                       # 3 px tall: too small to paste
    objects = training_data.cutouts([src_l])
    assert len(objects) == 1 and objects[0][1:3] == (37, 5) and objects[0][3].shape == (45, 8)
    dst_i, dst_l = np.full((60, 80, 3), 30, np.uint8), np.full((60, 80), road, np.int64)
    img, lab = training_data.paste_objects(np.random.default_rng(3), dst_i, dst_l, [src_i], [src_l], objects, 2)
    assert (dst_l == road).all() and (dst_i == 30).all()           # the frame itself is not changed
    rows = np.where((lab == pole).any(1))[0]
    assert rows.min() == 12 and rows.max() == 49 and (lab == sign).any()
    assert (img[lab == pole] == 200).all() and (img[lab == sign] == 90).all()
    assert (img[lab == road] == 30).all()


def test_the_not_sign_term_is_the_log_of_every_class_but_sign():
    import torch

    t = torch.full((1, 2, 3), datasets.NOT_SIGN, dtype=torch.long)
    logits = torch.zeros(1, len(SEG_CLASSES), 2, 3)
    # uniform over 8 classes: -log(1 - 1/8)
    assert float(training.seg_loss(logits, t, torch.ones(len(SEG_CLASSES)))) == pytest.approx(-np.log(7 / 8), abs=1e-6)
    logits[:, SEG_CLASSES.index("traffic-sign")] = 5.0   # sure of a sign where there is none: a large loss
    assert float(training.seg_loss(logits, t, torch.ones(len(SEG_CLASSES)))) > 3
    # one pixel labelled sign, five not-sign: each pixel counts once, the sign pixel's cross-entropy is small
    t[0, 0, 0] = SEG_CLASSES.index("traffic-sign")
    z = np.exp(5.0) + 7
    expected = (-np.log(np.exp(5.0) / z) + 5 * -np.log(7 / z)) / 6
    assert float(training.seg_loss(logits, t, torch.ones(len(SEG_CLASSES)))) == pytest.approx(expected, abs=1e-5)


def test_the_sign_gate_accepts_a_box_the_segmenter_calls_sign_and_not_one_beside_it(tmp_path):
    """eval_sign_gate's arithmetic on a frame whose segmentation is known: sign exactly inside the true box."""
    frame = tmp_path / "f.png"
    cv2.imwrite(str(frame), np.zeros((720, 1280, 3), np.uint8))
    box = (640.0, 200.0, 720.0, 280.0)

    class KnownSegmentation:
        def probabilities(self, frames_bgr):
            p = np.zeros((1, len(SEG_CLASSES), 90, 160), np.float32)
            p[0, 0] = 1
            p[0, :, 25:35, 80:90] = 0
            p[0, SEG_CLASSES.index("traffic-sign"), 25:35, 80:90] = 1
            return p

    r = eval_perception.eval_sign_gate(KnownSegmentation(), [(frame, [(box, "regulatory--stop--g1")])])
    assert r["boxes"] == 1 and r["accepted"] == 1.0 and r["accepted_observe"] == 1.0
    assert r["false_boxes"] == 1 and r["false_accepted"] == 0.0
    assert r["by_width"]["80+ px"] == dict(boxes=1, accepted=1.0, accepted_observe=1.0)

    class KnownClassifier:   # the pipeline's gate: a box the classifier calls background is no detection
        least_sign_probability = 0.16

        def __init__(self, p):
            self.p = p

        def sign_probability(self, frame, boxes):
            return np.full(len(boxes), self.p)

    for p, accepted in ((0.9, 1.0), (0.1, 0.0)):
        r = eval_perception.eval_sign_gate(KnownSegmentation(), [(frame, [(box, "regulatory--stop--g1")])],
                                           detector=KnownClassifier(p))
        assert r["accepted"] == 1.0 and r["accepted_with_classifier"] == accepted, (p, r)
        assert r["false_accepted_with_classifier"] == 0.0 and r["classifier_least_sign_probability"] == 0.16


class _RedIsSign(torch.nn.Module):
    """A segmentation net that calls sign the cells whose input is red, at half the input's size as
    SegNet's output: what the windowed gate sees is then known from the frame alone."""

    def forward(self, x):
        red = torch.nn.functional.avg_pool2d(x[:, 0:1] - x[:, 1:2], 2) > 0.3   # RGB in
        logits = torch.zeros(x.shape[0], len(SEG_CLASSES), x.shape[2] // 2, x.shape[3] // 2)
        logits[:, SEG_CLASSES.index("other")] = 1.0
        logits[:, SEG_CLASSES.index("traffic-sign")] = 5.0 * red[:, 0]
        return logits


def test_the_windowed_gate_segments_a_window_around_each_box_and_maps_the_box_into_it():
    """The window's geometry: a 20 px red sign of a 1280x720 frame, 2.5 cells of the whole frame's map, is
    8 cells wide in its own window and found there; a box beside it is not sign, nor one at the edge."""
    from mapstore.perception.segmenter import Segmenter, box_support

    seg = Segmenter()
    seg.infer_net = _RedIsSign()
    frame = np.zeros((720, 1280, 3), np.uint8)
    frame[300:320, 900:920] = (0, 0, 255)
    sign, beside, edge = (900, 300, 920, 320), (600, 300, 620, 320), (0, 0, 20, 20)
    win = seg.window_supports(frame, [sign, beside, edge], 6, 0.3)
    assert win[0] > 0.5 and win[1] == 0 and win[2] == 0, win
    assert seg.window_supports(frame, [], 6, 0.3) == []
    seg.sign_gate = dict(window_factor=6, window_min_share=0.3)
    p = np.zeros((len(SEG_CLASSES), 90, 160), np.float32)   # a whole-frame map that sees nothing
    assert seg.box_supports(frame, p, [sign, beside]) == win[:2]
    assert box_support(p.argmax(0) == SEG_CLASSES.index("traffic-sign"), sign, 1280, 720) == 0
    seg.sign_gate = None
    assert seg.box_supports(frame, p, [sign]) is None


def test_calibrating_the_gate_on_the_frames_it_is_measured_on_is_refused(run_cli):
    need_realdata()
    res = run_cli("eval", "segmenter", "--weights", "real", "--gtsdb", GTSDB, "--calibrate-gate", "700-720",
                  "--gtsdb-frames", "700-799")
    assert res.exit_code != 0 and "overlaps --gtsdb-frames 700-799" in res.output, res.output
    res = run_cli("eval", "segmenter", "--weights", "real", "--camvid", CAMVID, "--calibrate-gate", "100-120")
    assert res.exit_code != 0 and "give --gtsdb DIR" in res.output, res.output


def test_the_gate_is_calibrated_on_a_synthetic_worlds_true_boxes(small_world, run_cli):
    """The default segmenter's windowed gate takes the small world's far signs that its whole-frame map
    misses, and a world is not both where the gate is chosen and where it is measured."""
    from mapstore.perception.segmenter import Segmenter

    frames = eval_perception.world_sign_frames(small_world, every=6)
    assert frames and all(b[3] - b[1] >= 10 for _, boxes in frames for b, _ in boxes)
    seg = Segmenter()
    whole = eval_perception.eval_sign_gate(seg, frames)
    cal = eval_perception.calibrate_sign_gate(seg, frames, factors=(3,), min_shares=(0.24,))
    assert (cal["window_factor"], cal["window_min_share"], cal["boxes"]) == (3, 0.24, whole["boxes"])
    assert cal["accepted"] > whole["accepted"] and cal["false_accepted"] < 0.1, (cal, whole)
    res = run_cli("eval", "segmenter", small_world, "--calibrate-gate", small_world)
    assert res.exit_code != 0 and "the world it was chosen on" in res.output, res.output
    res = run_cli("eval", "segmenter", "--calibrate-gate", "nowhere")
    assert res.exit_code == 2 and "or a synthetic world's folder" in res.output, res.output


def test_synthetic_worlds_with_photographed_sign_faces(tmp_path, run_cli):
    """``synth --real-faces``: the classes GTSRB has carry its photographs, masked by the sign's shape; the
    world is otherwise the same world (its truth unchanged), and the other classes stay drawn."""
    from mapstore.synth.faces import face_texture, read_faces
    from mapstore.synth.signs import draw_sign

    need_realdata()
    faces = read_faces(GTSRB_CROPS)
    assert set(faces) == {"regulatory--maximum-speed-limit-30--g1", "regulatory--yield--g1", "regulatory--stop--g1",
                          "warning--roadworks--g1", "regulatory--keep-right--g1", "regulatory--keep-left--g1",
                          "regulatory--roundabout--g1"}
    stop, drawn = face_texture("regulatory--stop--g1", faces), draw_sign("regulatory--stop--g1", 128)
    assert stop.shape == drawn.shape == (128, 128, 4) and np.array_equal(stop[..., 3], drawn[..., 3])
    inside = drawn[..., 3] > 0
    photo = cv2.resize(faces["regulatory--stop--g1"], (128, 128), interpolation=cv2.INTER_CUBIC)
    assert np.array_equal(stop[..., :3][inside], photo[inside])
    assert np.abs(stop[..., :3][inside].astype(int) - drawn[..., :3][inside]).mean() > 20   # not the drawing
    assert np.array_equal(face_texture("regulatory--no-parking--g1", faces), draw_sign("regulatory--no-parking--g1"))
    plain, real = tmp_path / "plain", tmp_path / "real"
    synth(plain, seed=77, length_m=150, days=1, width=320, height=180, fps=5, labels_every=0)   # a keep-right sign
    r = run_cli("synth", real, "--seed", "77", "--length-m", "150", "--days", "1", "--width", "320", "--height", "180",
                "--fps", "5", "--labels-every", "0", "--real-faces", GTSRB_CROPS, "-q")
    assert r.exit_code == 0 and "photographed faces: regulatory--keep-left--g1" in r.output, r.output
    assert json.loads((real / "world.json").read_text())["real_faces"]["classes"] == sorted(faces)
    for truth in ("signs_day1.geojson", "boxes_day1.json", "poses_day1.csv"):
        assert (plain / "truth" / truth).read_bytes() == (real / "truth" / truth).read_bytes(), truth
    classes = {f["properties"]["sign_class"] for f in json.loads((real / "truth" / "signs_day1.geojson").read_text())
               ["features"]}
    assert classes & set(faces) and classes - set(faces)   # photographed and drawn faces, side by side
    assert (plain / "day1" / "video.mp4").read_bytes() != (real / "day1" / "video.mp4").read_bytes()


def test_the_default_pair_names_a_photographed_sign_face(tmp_path):
    """The default pair on a world whose keep-right sign wears a GTSRB photograph (``synth --real-faces``):
    the photograph is found and named, where the synthetic-only pair, which learned drawn faces, finds
    nothing there."""
    from mapstore.perception.segmenter import Segmenter

    need_realdata()
    world = tmp_path / "w"
    synth(world, seed=77, length_m=150, days=1, width=640, height=360, fps=5, labels_every=0,
          real_faces=GTSRB_CROPS)
    keep = "regulatory--keep-right--g1"
    r = eval_perception.eval_detector(detector_mod.load_detector(), world, day=1, segmenter=Segmenter())
    assert r["per_class"][keep]["true"] >= 4 and r["per_class"][keep]["recall"] >= 0.6, r["per_class"][keep]
    assert r["per_class"][keep]["precision"] >= 0.8 and r["mAP"] > 0.7, r
    before = eval_perception.eval_detector(detector_mod.load_detector("synthetic"), world, day=1,
                                           segmenter=Segmenter("synthetic"))
    assert before["per_class"][keep]["recall"] < 0.3, before["per_class"][keep]


def test_spotter_batches_keep_their_real_share_and_a_segmenter_fine_tunes_from_shipped_weights(tmp_path):
    """`train detector --spot-real-share` and `train segmenter --start`, CI-sized."""
    need_realdata()
    from mapstore.perception import nets
    from mapstore.perception.segmenter import weights_path

    world = tmp_path / "w"
    synth(world, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=5)
    frames = [f for f in datasets.read_gtsdb(GTSDB, 100, 110) if f[1]][:4]
    recipe = training.DetectorRecipe(epochs=1, n_per_class=4, spot_steps=2, spot_real_share=0.5, refine_epochs=1)
    _, card = training.train_detector([world], recipe, gtsdb=frames)
    assert card["spotter"]["real_share"] == 0.5 and card["spotter"]["steps"] == 2
    assert card["refiner"]["epochs"] == 1 and card["refiner"]["real_samples"] == 40 * sum(len(b) for _, b in frames)
    drawn = []
    real = training_data.spot_frames(frames, ())
    real_ids = {id(img) for img, _ in real}
    orig = training_data.spot_batch

    def counting(rng, fr, n, *a, **k):
        drawn.append((n, all(id(img) in real_ids for img, _ in fr)))
        return orig(rng, fr, n, *a, **k)

    training.spot_batch = counting
    try:
        training.train_spotter(training_data.spot_frames((), [world]), steps=2, batch=8, real=real, real_share=0.25)
    finally:
        training.spot_batch = orig
    assert drawn == [(6, False), (2, True)] * 2, drawn
    # fine-tuning: a few steps at a small rate leave the shipped net nearly as it was
    start = weights_path("real")
    recipe = training.SegmenterRecipe(epochs=1, batch=4, lr=1e-6)
    net, card = training.train_segmenter([world], recipe, start=start)
    assert card["training"]["start"] == start.name and card["training"]["optimizer"] == "AdamW + one-cycle 1e-06"
    shipped = nets.SegNet()
    nets.load_weights(shipped, start)
    a, b = net.state_dict(), shipped.state_dict()
    conv = [k for k in a if k.endswith("weight") and a[k].dim() == 4]
    assert max(float((a[k] - b[k]).abs().max()) for k in conv) < 1e-3
    assert max(float((a[k] - nets.SegNet().state_dict()[k]).abs().max()) for k in conv) > 0.01


def test_the_shipped_refiner_redraws_missed_boxes_of_held_out_real_signs():
    """The default detector's box refiner on GTSDB frames none of its networks learned: true boxes moved and
    resized as a spotter misses them come back closer to the sign."""
    need_realdata()
    det = detector_mod.load_detector()
    assert det.box_net is not None and det.card["refiner"]["gtsdb"]["frames"] == [100, 699]
    rng = np.random.default_rng(0)
    before, after = [], []
    for path, boxes in datasets.read_gtsdb(GTSDB, 700, 739):
        img = cv2.imread(str(path))
        truth = [b for b, _ in boxes]
        moved = [training_data.jitter_box(rng, b) for b in truth]
        for t, m, r in zip(truth, moved, detector_mod.refine_boxes(det.box_net, img, moved)):
            before.append(detector_mod.box_iou(t, m))
            after.append(detector_mod.box_iou(t, r))
    before, after = np.array(before), np.array(after)
    assert len(before) >= 30
    assert after.mean() >= before.mean() + 0.15 and (after >= 0.5).mean() >= 0.9, (before.mean(), after.mean())


def test_a_box_refiner_is_trained_for_a_kept_spotter_and_classifier(tmp_path, run_cli):
    """`train detector --start`, CI-sized: the start's spotter and classifier are kept and the card says
    what the refiner learned from; a detector without a spotter, or sets only a classifier learns from, are
    refused."""
    need_realdata()
    world = tmp_path / "w"
    synth(world, seed=5, length_m=60, days=1, width=320, height=180, fps=5, labels_every=5)
    frames = datasets.read_gtsdb(GTSDB, 100, 103)
    recipe = training.DetectorRecipe(refine_epochs=1, refine_shift=0.2)
    net, card = training.add_refiner("real", [world], frames, recipe)
    assert card["refiner"]["jitter"] == dict(shift=0.2, scale=0.3)
    save_model(net, tmp_path / "det", card)
    det, shipped = detector_mod.Detector(tmp_path / "det"), detector_mod.Detector("real")
    assert det.card["refiner"]["epochs"] == 1 and det.card["refiner"]["start"] == "real"
    assert det.card["refiner"]["real_samples"] == 40 * sum(len(b) for _, b in frames)
    for part in ("spot", "cls"):
        kept = zip(getattr(det.net, part).state_dict().values(), getattr(shipped.net, part).state_dict().values())
        assert all(torch.equal(a, b) for a, b in kept), part
    (path, _), = datasets.read_gtsdb(GTSDB, 701, 701)
    assert all(d.sign_class in MAP_CLASSES for d in det.detect(cv2.imread(str(path))))
    res = run_cli("train", "detector", "--start", "synthetic", "--world", world, "-o", tmp_path / "no")
    assert res.exit_code == 8 and "not a two-stage detector" in res.output, res.output
    # the classifier's own sets would be ignored: said, before minutes of reading them
    res = run_cli("train", "detector", "--start", "real", "--world", world, "--gtsrb", GTSRB_CROPS,
                  "-o", tmp_path / "no")
    assert res.exit_code == 8 and "leave out --gtsrb" in res.output, res.output
    res = run_cli("train", "detector", "--photo-copies", "2", "--world", world, "-o", tmp_path / "no")
    assert res.exit_code == 8 and "give --gtsrb DIR" in res.output, res.output
    # a classifier trained again keeps the start's spotter: what only the spotter learns by is refused
    res = run_cli("train", "detector", "--start", "real", "--stage", "classifier", "--spot-paste", "0.5",
                  "--world", world, "-o", tmp_path / "no")
    assert res.exit_code == 8 and "leave out --spot-paste" in res.output, res.output
    res = run_cli("train", "detector", "--start", "real", "--stage", "classifier", "--spot-steps", "800",
                  "--world", world, "-o", tmp_path / "no")
    assert res.exit_code == 8 and "leave out --spot-steps" in res.output, res.output
    res = run_cli("train", "detector", "--start", "real", "--spot-steps", "800", "--world", world,
                  "-o", tmp_path / "no")
    assert res.exit_code == 8 and "leave out --spot-steps" in res.output, res.output
    res = run_cli("train", "detector", "--stage", "classifier", "--world", world, "-o", tmp_path / "no")
    assert res.exit_code == 8 and "give --start MODEL" in res.output, res.output
    res = run_cli("train", "detector", "--start", "real", "--stage", "spotter", "--epochs", "3", "--world", world,
                  "-o", tmp_path / "no")
    assert res.exit_code == 8 and "leave out --epochs" in res.output, res.output
    assert not (tmp_path / "no.safetensors").exists()
