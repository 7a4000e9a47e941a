"""Labelled data in: a synthetic world's label maps and videos, COCO detection files, the MTSD layout.
"""

import itertools
import json
from pathlib import Path

import cv2
import numpy as np

from mapstore.errors import BadInput
from mapstore.io import gtsrb
from mapstore.perception.detector import crop_box
from mapstore.perception.nets import CROP, SEG_INPUT
from mapstore.taxonomy import SEG_CLASSES, SIGN_CLASSES, map_class


def seg_training_data(worlds, every=1):
    """(frames at SEG_INPUT, labels at half that) from synthetic worlds' videos and truth/labels_dayN."""
    xs, ys = [], []
    for w in worlds:
        w = Path(w)
        for labdir in sorted((w / "truth").glob("labels_day*")):
            day = labdir.name.split("_")[-1]
            wanted = {int(p.stem): p for p in labdir.glob("*.png")}
            for idx, img in video_frames(w / day / "video.mp4"):
                if idx in wanted and (idx // max(1, every)) * every == idx:
                    lab = cv2.imread(str(wanted[idx]), cv2.IMREAD_GRAYSCALE)
                    xs.append(cv2.resize(img, SEG_INPUT, interpolation=cv2.INTER_AREA))
                    ys.append(cv2.resize(lab, (SEG_INPUT[0] // 2, SEG_INPUT[1] // 2), interpolation=cv2.INTER_NEAREST))
    if not xs:
        raise BadInput("no labelled frames found (worlds need truth/labels_dayN, see mapstore synth --labels-every)")
    return np.stack(xs), np.stack(ys).astype(np.int64)


def video_frames(path, every=1):
    """(index, BGR frame) of every ``every``-th frame of a video, decoded with OpenCV in order."""
    cap = cv2.VideoCapture(str(path))
    try:
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                return
            if i % every == 0:
                yield i, img
            i += 1
    finally:
        cap.release()


def video_frame_list(path, every=1, max_frames=10**6):
    """The first ``max_frames`` of :func:`video_frames`, as a list of frames."""
    return [img for _, img in itertools.islice(video_frames(path, every), max_frames)]


def _crops_from(image_path, boxes, cache):
    img = cache.get(image_path)
    if img is None:
        img = cv2.imread(str(image_path))
        if img is None:
            raise BadInput(f"cannot read annotated image {image_path}")
        cache.clear()
        cache[image_path] = img
    return [crop_box(img, b) for b in boxes]


def _read_coco(json_path, images_dir=None):
    """A COCO detection file's parts: (path, {category id: name}, {image id: file name}, annotations,
    the images' folder); a file that is not one is a BadInput."""
    json_path = Path(json_path)
    try:
        doc = json.loads(json_path.read_text())
        cats = {c["id"]: c["name"] for c in doc["categories"]}
        images = {im["id"]: im["file_name"] for im in doc["images"]}
        anns = doc["annotations"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BadInput(f"{json_path.name}: not a COCO detection file ({e})") from None
    return json_path, cats, images, anns, Path(images_dir) if images_dir else json_path.parent


def crops_from_coco(json_path, images_dir=None):
    """Classifier crops from a COCO detection file whose category names are Mapillary sign classes.

    Returns (crops, class names, skipped): annotations of other categories are skipped and counted.
    """
    json_path, cats, images, anns, root = _read_coco(json_path, images_dir)
    crops, names, skipped, cache = [], [], 0, {}
    for a in sorted(anns, key=lambda a: a["image_id"]):
        name = cats.get(a.get("category_id"))
        if name not in SIGN_CLASSES:
            skipped += 1
            continue
        x, y, w, h = a["bbox"]
        crops += _crops_from(root / images[a["image_id"]], [(x, y, x + w, y + h)], cache)
        names.append(name)
    return np.array(crops).reshape(-1, CROP, CROP, 3), names, skipped


def crops_from_mtsd(root):
    """Classifier crops from a folder in the Mapillary Traffic Sign Dataset layout.

    ``root/annotations/KEY.json`` (``objects`` with ``label`` and ``bbox`` xmin/ymin/xmax/ymax)
    and ``root/images/KEY.jpg``. Labels outside the sign classes are skipped and counted.
    """
    root = Path(root)
    ann_dir = root / "annotations"
    if not ann_dir.is_dir():
        raise BadInput(f"{root}: no annotations/ folder; the MTSD layout is annotations/KEY.json and images/KEY.jpg")
    crops, names, skipped, cache = [], [], 0, {}
    for p in sorted(ann_dir.glob("*.json")):
        try:
            objs = json.loads(p.read_text())["objects"]
        except (ValueError, KeyError) as e:
            raise BadInput(f"{p.name}: not an MTSD annotation ({e})") from None
        for o in objs:
            if o.get("label") not in SIGN_CLASSES:
                skipped += 1
                continue
            b = o["bbox"]
            crops += _crops_from(root / "images" / f"{p.stem}.jpg", [(b["xmin"], b["ymin"], b["xmax"], b["ymax"])],
                                 cache)
            names.append(o["label"])
    return np.array(crops).reshape(-1, CROP, CROP, 3), names, skipped


def read_gtsdb(root, first=None, last=None):
    """Frames of a folder in the GTSDB layout with their boxes: [(image path, [(box, map class)])].

    ``root/gt.txt`` holds ``name;x0;y0;x1;y1;class`` (GTSRB class ids, mapped through the taxonomy);
    every image of the folder is a frame, those without a line in gt.txt have no sign (negatives).
    The names in gt.txt may say ``.ppm`` where the files are ``.jpg``: the stem is what counts.
    ``first``/``last`` keep frames whose number is in that range (GTSDB's split is by number).
    """
    root = Path(root)
    gt = root / "gt.txt"
    if not gt.is_file():
        raise BadInput(f"{root}: no gt.txt; the GTSDB layout is gt.txt (name;x0;y0;x1;y1;class) beside the images")
    boxes = {}
    for n, line in enumerate(gt.read_text().splitlines(), 1):
        if not line.strip():
            continue
        parts = line.strip().split(";")
        try:
            box, cls = tuple(float(v) for v in parts[1:5]), int(parts[5])
        except (ValueError, IndexError):
            raise BadInput(f"{gt}:{n}: expected name;x0;y0;x1;y1;class, found {line.strip()[:80]!r}") from None
        boxes.setdefault(Path(parts[0]).stem, []).append((box, map_class(cls)))
    images = sorted(p for p in root.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".ppm"))
    out = []
    for p in images:
        num = int(p.stem) if p.stem.isdigit() else None
        if (first is not None or last is not None) and num is None:
            continue
        if (first is not None and num < first) or (last is not None and num > last):
            continue
        out.append((p, boxes.get(p.stem, [])))
    if not out:
        raise BadInput(f"{root}: no images{' in the range asked' if first is not None or last is not None else ''}")
    return out


def _read_crop(path):
    img = cv2.imread(str(path))
    if img is None:
        raise BadInput(f"cannot read {path}")
    return img


def read_gtsrb(root):
    """Sign crops of a folder in the GTSRB training layout: one folder a class, each with GT-NNNNN.csv
    (``Filename;Width;Height;Roi.X1;Roi.Y1;Roi.X2;Roi.Y2;ClassId``). Returns (crops, map class names)."""
    crops, names = [], []
    for path, roi, cid in gtsrb.rows(root):
        crops.append(crop_box(_read_crop(path), roi))
        names.append(map_class(cid))
    return np.array(crops).reshape(-1, CROP, CROP, 3), names


# The outline of each GTSRB class's plate: the warnings are triangles, 12 the priority road's diamond,
# 13 yield, 14 stop; the rest are round.
GTSRB_OUTLINES = {**{i: "triangle" for i in (11, *range(18, 32))}, 12: "diamond", 13: "yield", 14: "octagon"}


def plate_mask(outline, size):
    """A (size, size) uint8 mask, 255 on a plate of ``outline`` (round, triangle, yield, diamond, octagon)
    that fills the square."""
    m = np.zeros((size, size), np.uint8)
    s = size - 1
    corners = {"triangle": [(s / 2, 0), (s, s), (0, s)], "yield": [(0, 0), (s, 0), (s / 2, s)],
               "diamond": [(s / 2, 0), (s, s / 2), (s / 2, s), (0, s / 2)],
               "octagon": [(s * a, s * b) for a, b in ((0.29, 0), (0.71, 0), (1, 0.29), (1, 0.71), (0.71, 1),
                                                       (0.29, 1), (0, 0.71), (0, 0.29))]}
    if outline in corners:
        cv2.fillPoly(m, [np.round(np.array(corners[outline]) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    else:
        cv2.circle(m, (s * 8, s * 8), s * 8, 255, -1, cv2.LINE_AA, shift=4)
    return m


def read_gtsrb_photos(root, size=64, min_px=24, with_classes=False):
    """The sign photographs of a GTSRB-layout folder as (N, size, size, 4) BGRA: each crop at least
    ``min_px`` wide, cut to its region of interest and masked by its plate's outline (GTSRB_OUTLINES), so
    that it can be pasted into a frame as a sign and not as a square of another street. ``with_classes``:
    (photos, map class names)."""
    out, names = [], []
    for path, (x0, y0, x1, y1), cid in gtsrb.rows(root):
        if x1 - x0 + 1 < min_px:
            continue
        face = _read_crop(path)[int(y0):int(y1) + 1, int(x0):int(x1) + 1]
        bgra = np.dstack([cv2.resize(face, (size, size), interpolation=cv2.INTER_AREA),
                          plate_mask(GTSRB_OUTLINES.get(cid, "round"), size)])
        out.append(bgra)
        names.append(map_class(cid))
    if not out:
        raise BadInput(f"{root}: no GTSRB crop of at least {min_px} px to paste")
    return (np.stack(out), names) if with_classes else np.stack(out)


def read_coco_frames(json_path, images_dir=None):
    """Frames of a COCO detection file with their boxes: [(image path, [(box, map class)])].

    Category names go through the taxonomy: a Mapillary name stays, a name the map does not know is
    other-sign (counted by the class-agnostic figures, never as a wrong class). Images without
    annotations are frames without signs.
    """
    json_path, cats, images, anns, root = _read_coco(json_path, images_dir)
    boxes = {k: [] for k in images}
    for a in anns:
        try:
            x, y, w, h = (float(v) for v in a["bbox"])
            boxes[a["image_id"]].append(((x, y, x + w, y + h), map_class(cats.get(a["category_id"], ""))))
        except (KeyError, TypeError, ValueError) as e:
            raise BadInput(f"{json_path.name}: annotation {a.get('id')} is not a COCO box ({e})") from None
    return [(root / images[k], boxes[k]) for k in sorted(images)]


# CamVid's 11 classes (SegNet's split: 0 sky, 1 building, 2 pole, 3 road, 4 pavement, 5 tree, 6 sign-symbol,
# 7 fence, 8 car, 9 pedestrian, 10 bicyclist; 11 unlabelled) as the segmenter's classes; 255 is ignored
CAMVID_TO_SEG = np.array([SEG_CLASSES.index(c) for c in (
    "sky", "building", "pole", "road", "other", "vegetation", "traffic-sign", "other", "vehicle", "other", "other",
)] + [255] * 245, np.uint8)


def read_camvid(root, split="val"):
    """Frames and label maps of a CamVid folder as SegNet splits it (``split/*.jpg|png`` with
    ``splitannot/*.png``): (BGR frames, labels in the segmenter's classes, 255 unlabelled), full size."""
    root = Path(root)
    img_dir, lab_dir = root / split, root / f"{split}annot"
    if not img_dir.is_dir() or not lab_dir.is_dir():
        raise BadInput(f"{root}: no {split}/ and {split}annot/ folders (CamVid as SegNet splits it)")
    xs, ys = [], []
    for p in sorted(img_dir.iterdir()):
        lab = lab_dir / f"{p.stem}.png"
        if not lab.exists():
            continue
        img, y = cv2.imread(str(p)), cv2.imread(str(lab), cv2.IMREAD_GRAYSCALE)
        if img is None or y is None:
            raise BadInput(f"cannot read {p.name} or its label map")
        xs.append(img)
        ys.append(CAMVID_TO_SEG[y])
    if not xs:
        raise BadInput(f"{img_dir}: no frames with a label map in {lab_dir.name}/")
    return xs, ys


NOT_SIGN = 254   # a label of box-labelled frames: not a sign, its class unknown (see sign_box_labels)


def sign_box_labels(frames, shrink=0.8, margin=1.3, ring=3.0):
    """Label maps for the segmenter from frames whose signs are boxed (GTSDB's ``read_gtsdb`` rows):
    (BGR frames, labels). Inside each box an ellipse ``shrink`` of its size is traffic-sign (a disc fills
    its box; the shrink keeps a triangle's corners out); the rest of the box, and a ``margin`` around it,
    is unlabelled (255); the ``ring`` around that, up to ``ring`` times the box (its pole, the sky and the
    trees behind it), is NOT_SIGN; the rest of the frame is unlabelled, since the set boxes only its 43
    classes and the direction signs over a motorway are signs too.

    Box labels teach the sign class real signs at a dashcam's scale, which CamVid (a few hundred British
    signs, most of them large) does not."""
    xs, ys = [], []
    for path, boxes in frames:
        img = cv2.imread(str(path))
        if img is None:
            raise BadInput(f"cannot read {path}")
        lab = np.full(img.shape[:2], 255, np.uint8)
        for k, value in ((ring, NOT_SIGN), (margin, 255)):
            for (x0, y0, x1, y1), _ in boxes:
                cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
                cv2.rectangle(lab, (int(cx - k * w / 2), int(cy - k * h / 2)),
                              (int(np.ceil(cx + k * w / 2)), int(np.ceil(cy + k * h / 2))), value, -1)
        for (x0, y0, x1, y1), _ in boxes:
            cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
            axes = (max(1, int(shrink * w / 2)), max(1, int(shrink * h / 2)))
            cv2.ellipse(lab, (int(round(cx)), int(round(cy))), axes, 0, 0, 360, SEG_CLASSES.index("traffic-sign"), -1)
        xs.append(img)
        ys.append(lab)
    return xs, ys
