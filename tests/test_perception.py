"""Sign perception: the shipped models load safely, detect and segment held-out synthetic frames."""

import json

import numpy as np
import pytest
import torch

from mapstore.errors import BadInput
from mapstore.evaluation import perception as eval_perception
from mapstore.perception import datasets as datasets_mod
from mapstore.perception import detector as detector_mod
from mapstore.perception import nets
from mapstore.perception import segmenter as segmenter_mod
from mapstore.perception import training as training_mod
from mapstore.perception.tracking import MIN_BOX_SUPPORT
from mapstore.stages import detect as detect_mod
from mapstore.store import blobs
from mapstore.synth.world import synth
from mapstore.taxonomy import MAP_CLASSES, SEG_CLASSES, SEG_SIGN

MODELS = nets.MODELS_DIR


@pytest.fixture(scope="module")
def heldout_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("heldout") / "w"
    synth(out, seed=77, length_m=150, days=1, width=640, height=360, fps=10, labels_every=4)
    return out


def test_default_weights_are_small_safetensors_with_cards():
    total = 0
    for name in ("detector", "detector-synthetic", "segmenter", "segmenter-synthetic"):
        st = MODELS / f"{name}.safetensors"
        assert st.exists(), f"{st} missing: run mapstore train {name}"
        total += st.stat().st_size
        card = json.loads((MODELS / f"{name}.json").read_text())
        assert card["training"]["seed"] == 0 and "evaluation" in card
    assert total <= 25 * 2**20


def test_corrupt_or_foreign_weights_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(BadInput, match="not a readable safetensors file"):
        segmenter_mod.Segmenter(bad)
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(3)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(BadInput, match="does not hold weights of a SegNet"):
        segmenter_mod.Segmenter(tmp_path / "foreign")
    with pytest.raises(BadInput, match="no detector named .*missing.*: give one of the shipped ones \\('real'"):
        detector_mod.Detector(tmp_path / "missing")
    with pytest.raises(BadInput, match="no segmenter named 'rael': give one of the shipped ones \\('real'"):
        segmenter_mod.Segmenter("rael")


def test_segmenter_on_heldout_frames(heldout_world):
    r = eval_perception.eval_segmenter(segmenter_mod.Segmenter().net, [heldout_world])
    assert r["frames"] > 20
    assert r["iou"]["road"] > 0.8 and r["iou"]["sky"] > 0.8 and r["iou"]["building"] > 0.6
    assert r["mean_iou"] > 0.5


def test_detector_on_heldout_frames(heldout_world):
    r = eval_perception.eval_detector(detector_mod.Detector(), heldout_world, day=1,
                                      segmenter=segmenter_mod.Segmenter())
    assert r["mAP"] > 0.5, r
    found = sum(v["detected"] for v in r["per_class"].values())
    right = sum(round(v["recall"] * v["true"]) for v in r["per_class"].values() if v["recall"] is not None)
    # full-resolution proposals trade some precision for recall (far signs); a frame's false positives are
    # filtered downstream (tracks, segment support), so ask here for more right than wrong
    assert found and right / found > 0.5, (right, found)


def test_a_detection_on_a_wholly_hidden_sign_is_false_and_one_on_a_half_hidden_sign_is_not_scored(heldout_world):
    """A detector that reports every truth box of the day: the boxes in sight are right (AP 1), the boxes of
    signs wholly behind something nearer (``visible`` 0) are false detections, the half-hidden ignored."""
    import json

    boxes = json.loads((heldout_world / "truth" / "boxes_day1.json").read_text())
    assert any(b["visible"] == 0 for b in boxes) and any(0 < b["visible"] < 0.5 for b in boxes)

    class TruthBoxes:
        def __init__(self, keep):
            self.frame, self.keep = -1, keep

        def detect(self, img, sign_prob=None):
            self.frame += 1
            return [detector_mod.Detection(tuple(b["box"]), b["sign_class"], 0.9) for b in boxes
                    if b["frame"] == self.frame and self.keep(b)]

    # (not quite 1: a box in sight that overlaps an ignored one is ignored with it)
    seen = eval_perception.eval_detector(TruthBoxes(lambda b: b["visible"] > 0), heldout_world, day=1)
    assert seen["mAP"] > 0.98
    everything = eval_perception.eval_detector(TruthBoxes(lambda b: True), heldout_world, day=1)
    hidden = {b["sign_class"] for b in boxes if b["visible"] == 0 and b["box"][3] - b["box"][1] >= 10}
    assert hidden
    for c in hidden:
        assert everything["per_class"][c]["precision"] < (seen["per_class"].get(c) or {}).get("precision", 1) - 0.05


def test_average_precision_by_hand():
    truths = {0: [(0, 0, 10, 10)], 1: [(0, 0, 10, 10)]}
    dets = [(0, 0.9, (0, 0, 10, 10)), (1, 0.8, (50, 50, 60, 60)), (1, 0.7, (1, 1, 10, 10))]
    ap, tp, n = eval_perception.average_precision(dets, truths, 0.4)
    # precision 1 at recall 0.5, then 2/3 at recall 1
    assert (tp, n) == (2, 2) and ap == pytest.approx(0.5 * 1 + 0.5 * (2 / 3))


def test_probability_maps_pack_compactly():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(len(SEG_CLASSES)), (90, 160)).transpose(2, 0, 1)
    blob = blobs.pack_probs(p)
    back = blobs.unpack_probs(blob)
    assert back.shape == p.shape and np.abs(back - p).max() <= 1 / 255 + 1e-6


def test_detect_stage_writes_one_version(heldout_world, tmp_path):
    from mapstore.stages import ingest
    from mapstore.store.store import Store

    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, heldout_world / "day1" / "video.mp4", "d", "v", gps=heldout_world / "day1" / "track.gpx", fps=2)
    r = detect_mod.run(s, "d")
    assert s.head() == 2 and s.count("frame_segmentations") == r["frames"]
    assert s.count("frame_detections") == r["detections"] > 0
    dets = s.read("frame_detections")
    assert set(dets["sign_class"]) <= set(MAP_CLASSES)   # the paper's classes, GTSRB's and other-sign
    # the stored boxes are the world's signs, mostly of their own class (truth by the frames' times)
    truth = {}
    for b in json.loads((heldout_world / "truth" / "boxes_day1.json").read_text()):
        truth.setdefault(b["time"], []).append(b)
    time_of = dict(zip(s.read("frames")["frame_index"], s.read("frames")["time"]))
    on_sign = same_class = 0
    for d in dets.itertuples():
        box = (d.box_x0, d.box_y0, d.box_x1, d.box_y1)
        best = max(truth.get(time_of[d.frame_index], []), key=lambda b: detector_mod.box_iou(box, b["box"]),
                   default=None)
        if best is not None and detector_mod.box_iou(box, best["box"]) >= 0.3:
            on_sign += 1
            same_class += best["sign_class"] == d.sign_class
    assert on_sign >= 0.8 * len(dets) and same_class >= 0.7 * on_sign, (len(dets), on_sign, same_class)
    seg = s.read("frame_segmentations")
    assert blobs.unpack_probs(seg["probs"].iloc[0]).shape == (len(SEG_CLASSES), 90, 160)
    s.close()


def test_frames_perceived_side_by_side_give_the_rows_of_one_worker(heldout_world, tmp_path):
    import cv2

    from mapstore.stages import ingest
    from mapstore.store.store import Store

    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, heldout_world / "day1" / "video.mp4", "d", "v", gps=heldout_world / "day1" / "track.gpx", fps=2)
    threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    got = {}
    for workers in (1, 2):
        # batch 5 of the frames into 2 workers: shares of 3 and 2, interleaved, and a short last batch
        r = detect_mod.run(s, "d", batch=5, workers=workers)
        cols = ["frame_index", "sign_class", "box_x0", "box_y0", "box_x1", "box_y1", "score", "sign_support"]
        dets = s.read("frame_detections")[cols]
        segs = s.read("frame_segmentations")
        got[workers] = (r["detections"], r["per_class"], dets[cols[:2]].values.tolist(), segs["frame_index"].tolist(),
                        dets[cols[2:]].to_numpy(float), np.stack([blobs.unpack_probs(b) for b in segs["probs"]]))
    assert got[1][0] > 0 and got[1][3] == sorted(got[1][3])
    assert got[1][:4] == got[2][:4]
    # a batch split in two may round a convolution differently: the spotter's boxes, the scores and the maps
    # the same to that rounding; the refiner redraws each box from a window of the frame resampled at the
    # spotter's box, so its corners agree to a hundredth of a pixel, and a box's sign share (a count of its
    # pixels in the window's map) to a pixel or two of it
    boxes, score, support = (slice(0, 4), slice(4, 5), slice(5, 6))
    assert np.allclose(got[1][4][:, boxes], got[2][4][:, boxes], atol=1e-2)
    assert np.allclose(got[1][4][:, score], got[2][4][:, score], atol=1e-3)
    assert np.allclose(got[1][4][:, support], got[2][4][:, support], atol=1e-2, equal_nan=True)
    assert np.abs(got[1][5] - got[2][5]).max() <= 1 / 255 + 1e-6
    assert (torch.get_num_threads(), cv2.getNumThreads()) == (threads, cv_threads)   # the pools given back
    s.close()


def _annotated_images(tmp_path, n=2):
    """Images with signs pasted at known boxes, as a user's annotated data would have them."""
    import cv2

    from mapstore.synth.signs import draw_sign

    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        img = (rng.random((240, 320, 3)) * 80 + 80).astype(np.uint8)
        boxes = []
        for j, cls in enumerate(["regulatory--stop--g1", "regulatory--yield--g1"]):
            s = draw_sign(cls, 48)
            x, y = 30 + 120 * j, 60 + 20 * i
            a = s[..., 3:] / 255.0
            img[y:y + 48, x:x + 48] = (s[..., :3] * a + img[y:y + 48, x:x + 48] * (1 - a)).astype(np.uint8)
            boxes.append((cls, x, y, 48, 48))
        boxes.append(("warning--slippery-road-surface--g1", 250, 150, 30, 30))  # not one of the classes
        p = tmp_path / f"img{i}.jpg"
        cv2.imwrite(str(p), img)
        out.append((p, boxes))
    return out


def test_coco_and_mtsd_annotations_become_training_crops(tmp_path):
    imgs = _annotated_images(tmp_path)
    names = sorted({b[0] for _, bs in imgs for b in bs})
    coco = {"images": [{"id": i, "file_name": p.name} for i, (p, _) in enumerate(imgs)],
            "categories": [{"id": k, "name": n} for k, n in enumerate(names)],
            "annotations": [{"id": 10 * i + j, "image_id": i, "category_id": names.index(b[0]), "bbox": list(b[1:])}
                            for i, (_, bs) in enumerate(imgs) for j, b in enumerate(bs)]}
    (tmp_path / "ann.json").write_text(json.dumps(coco))
    crops, labels, skipped = datasets_mod.crops_from_coco(tmp_path / "ann.json")
    assert crops.shape == (4, 32, 32, 3) and skipped == 2
    assert labels.count("regulatory--stop--g1") == 2
    mtsd = tmp_path / "mtsd"
    (mtsd / "annotations").mkdir(parents=True)
    (mtsd / "images").mkdir()
    for i, (p, bs) in enumerate(imgs):
        (mtsd / "images" / f"k{i}.jpg").write_bytes(p.read_bytes())
        objs = [{"label": b[0], "bbox": {"xmin": b[1], "ymin": b[2], "xmax": b[1] + b[3], "ymax": b[2] + b[4]}}
                for b in bs]
        (mtsd / "annotations" / f"k{i}.json").write_text(json.dumps({"width": 320, "height": 240, "objects": objs}))
    c2, l2, s2 = datasets_mod.crops_from_mtsd(mtsd)
    assert c2.shape == crops.shape and sorted(l2) == sorted(labels) and s2 == 2
    with pytest.raises(BadInput, match="not a COCO detection file"):
        (tmp_path / "bad.json").write_text("{}")
        datasets_mod.crops_from_coco(tmp_path / "bad.json")
    with pytest.raises(BadInput, match="no annotations/ folder"):
        datasets_mod.crops_from_mtsd(tmp_path)


def test_training_with_real_crops_runs(heldout_world, tmp_path):
    imgs = _annotated_images(tmp_path, n=1)
    crops = np.stack([detector_mod.crop_box(__import__("cv2").imread(str(imgs[0][0])), (b[1], b[2], b[1] + b[3],
                                                                                        b[2] + b[4]))
                      for b in imgs[0][1][:2]])
    recipe = training_mod.DetectorRecipe(epochs=1, n_per_class=4, spot_steps=3, refine_epochs=1)
    net, card = training_mod.train_detector([heldout_world], recipe, extra=(crops, [b[0] for b in imgs[0][1][:2]]))
    assert card["training"]["real_samples"] == 2
    out = net.cls(nets.to_tensor(crops))
    assert out.shape == (2, len(detector_mod.DET_CLASSES)) and torch.isfinite(out).all()


def _onnx_detector(path, boxes, scores, labels, classes=None):
    """A user's ONNX detector following the documented layout (a fixed answer, whatever the frame)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes = [helper.make_node("Shape", ["image"], ["shape"])]  # uses its input, as any detector does
    outs = []
    for name, arr in (("boxes", np.asarray(boxes, np.float32).reshape(-1, 4)), ("scores", np.asarray(scores,
                                                                                                     np.float32)),
                      ("labels", np.asarray(labels, np.int64))):
        nodes.append(helper.make_node("Constant", [], [name], value=numpy_helper.from_array(arr, name + "_v")))
        outs.append(helper.make_tensor_value_info(name, TensorProto.INT64 if name == "labels" else TensorProto.FLOAT,
                                                  None))
    outs.append(helper.make_tensor_value_info("shape", TensorProto.INT64, None))
    graph = helper.make_graph(nodes, "user_detector",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, None, None])], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    if classes:
        path.with_suffix(".json").write_text(json.dumps({"classes": classes}))


def test_user_onnx_detector_plugs_in(tmp_path, heldout_world):
    p = tmp_path / "theirs.onnx"
    _onnx_detector(p, [[10, 20, 50, 60], [100, 100, 120, 130]], [0.9, 0.2], [1, 0],
                   classes=["regulatory--stop--g1", "regulatory--yield--g1"])
    det = detector_mod.load_detector(p)
    frame = np.zeros((360, 640, 3), np.uint8)
    out = det.detect(frame)
    assert [(d.sign_class, d.box) for d in out] == [("regulatory--yield--g1", (10.0, 20.0, 50.0, 60.0))]
    # and through the stage, as a user would pass it with --detector
    from mapstore.stages import ingest
    from mapstore.store.store import Store

    s = Store.create(tmp_path / "m.gpkg")
    ingest.run(s, heldout_world / "day1" / "video.mp4", "d", "v", gps=heldout_world / "day1" / "track.gpx", fps=1)
    r = detect_mod.run(s, "d", detector=p)
    assert r["detections"] == r["frames"] and set(s.read("frame_detections")["sign_class"]) == {"regulatory--yield--g1"}
    s.close()
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(BadInput, match="not a readable ONNX model"):
        detector_mod.load_detector(tmp_path / "junk.onnx")


def test_segmenter_training_runs(heldout_world):
    torch.manual_seed(0)
    untrained = eval_perception.eval_segmenter(nets.SegNet(), [heldout_world])["mean_iou"]
    net, card = training_mod.train_segmenter([heldout_world], training_mod.SegmenterRecipe(epochs=1, batch=8))
    assert card["training"]["frames"] > 20 and not net.training
    r = eval_perception.eval_segmenter(net, [heldout_world])
    # one epoch already learns the street: measured 0.065 against 0.013 for the same net untrained
    assert r["mean_iou"] > max(0.04, 3 * untrained), (r["mean_iou"], untrained)


def test_inference_copies_give_the_trained_models_outputs():
    torch.manual_seed(0)
    n_classes = len(nets.read_card(MODELS / "detector-synthetic")["classes"])   # the paper's 24 + background
    real = detector_mod.DetectorNet(refiner=True)
    nets.load_weights(real, MODELS / "detector")
    for net, x, name in ((nets.SignNet(n_classes), torch.rand(7, 3, 32, 32), "detector-synthetic"),
                         (nets.SegNet(), torch.rand(2, 3, 96, 160), "segmenter"),
                         (real.spot, torch.rand(1, 3, 192, 320), None), (real.cls, torch.rand(7, 3, 32, 32), None),
                         (real.box, torch.rand(5, 3, nets.REFINE_SIZE, nets.REFINE_SIZE), None)):
        if name:
            nets.load_weights(net, MODELS / name)
        fast = nets.for_inference(net)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # the original is left as trained
        with torch.no_grad():
            a, b = net(x), fast(x.contiguous(memory_format=torch.channels_last))
        assert torch.allclose(a, b, atol=1e-4), float((a - b).abs().max())


def test_weights_with_a_dotted_name_keep_their_name(tmp_path):
    """``-o detector.v2`` writes detector.v2.safetensors and .json, and loads back by either name."""
    net = nets.SignNet(5)
    nets.save_model(net, tmp_path / "detector.v2", dict(classes=list("abcd") + ["background"]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["detector.v2.json", "detector.v2.safetensors"]
    for name in ("detector.v2", "detector.v2.safetensors"):
        other = nets.SignNet(5)
        assert nets.load_weights(other, tmp_path / name)["classes"][-1] == "background"
        assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), other.state_dict().values()))


def test_bfloat16_perception_gives_the_float32_detections_and_gate(heldout_world):
    """The spotter, the box classifier and the windowed gate's pass run in bfloat16 where the CPU does so
    natively; their detections are float32's (the same classes, boxes within a few percent, scores within
    0.03) and the gate decides every box as float32 does."""
    import cv2

    seg, seg16 = segmenter_mod.Segmenter(bf16=False), segmenter_mod.Segmenter(bf16=True)
    fp32, bf16 = detector_mod.Detector(bf16=False), detector_mod.Detector(bf16=True)
    gate = seg.sign_gate
    same = total = 0
    shares = []
    for img_path in sorted((heldout_world / "day1").glob("*.mp4"))[:1]:
        cap = cv2.VideoCapture(str(img_path))
        k = 0
        while total < 30:
            ok, img = cap.read()
            if not ok:
                break
            k += 1
            if k % 5:
                continue
            p = seg.probabilities([img])[0][SEG_SIGN]
            a, b = fp32.detect(img, p), bf16.detect(img, p)
            total += 1
            pairs = [(x, max(b, key=lambda y: detector_mod.box_iou(x.box, y.box))) for x in a if b]
            same += len(a) == len(b) and all(detector_mod.box_iou(x.box, y.box) > 0.9 and x.sign_class == y.sign_class
                                             for x, y in pairs)
            for x, y in pairs:
                if detector_mod.box_iou(x.box, y.box) > 0.9 and x.sign_class == y.sign_class:
                    assert abs(x.score - y.score) < 0.03
            boxes = [d.box for d in a]
            shares += zip(seg.window_supports(img, boxes, gate["window_factor"], gate["window_min_share"]),
                          seg16.window_supports(img, boxes, gate["window_factor"], gate["window_min_share"]))
    assert total >= 20 and same >= 0.9 * total, (same, total)
    s32, s16 = np.array(shares).T
    assert len(s32) >= 10 and np.abs(s32 - s16).max() < 0.05
    assert ((s32 >= MIN_BOX_SUPPORT) == (s16 >= MIN_BOX_SUPPORT)).mean() >= 0.95


def test_overlapping_single_thread_blocks_give_the_thread_counts_back_once_the_last_ends():
    import threading

    import cv2

    before = (torch.get_num_threads(), cv2.getNumThreads())
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def first():
        with nets.one_thread_each(2):
            a_in.set()
            b_in.wait()
        a_out.set()

    def second():   # enters while the first is inside, leaves after it
        a_in.wait()
        with nets.one_thread_each(2):
            b_in.set()
            a_out.wait()
            seen["inside"] = (torch.get_num_threads(), cv2.getNumThreads())

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen["inside"] == (1, 1)
    assert (torch.get_num_threads(), cv2.getNumThreads()) == before


def test_spotter_frames_get_drawn_signs_of_every_class_pasted_where_no_sign_is(heldout_world):
    """``train detector --spot-paste``: a world holds some of the map's classes; the spotter's frames get
    drawn signs of the others, each with its box, none over a sign the frame has."""
    from mapstore.perception.training_data import paste_signs, spot_frames

    rng = np.random.default_rng(0)
    img = np.full((360, 640, 3), 90, np.uint8)
    there = [(100.0, 50.0, 140.0, 90.0)]
    boxes = paste_signs(rng, img, there, 3)
    assert boxes[:1] == there and len(boxes) == 4
    for x0, y0, x1, y1 in boxes[1:]:
        assert detector_mod.box_iou((x0, y0, x1, y1), there[0]) == 0 and x1 - x0 >= 8
        assert (img[int(y0):int(y1), int(x0):int(x1)] != 90).any()   # the sign is drawn inside its box
    assert (img[50:90, 100:140] == 90).all()   # the frame's own sign is left alone
    plain = spot_frames((), [heldout_world], every=10)
    pasted = spot_frames((), [heldout_world], every=10, paste=1.0)
    assert len(plain) == len(pasted)
    assert all(len(q) > len(p) and q[:len(p)] == p for (_, p), (_, q) in zip(plain, pasted))
    assert sum(len(q) - len(p) for (_, p), (_, q) in zip(plain, pasted)) >= 1.5 * len(plain)
