"""Photographed sign faces for a synthetic world (``mapstore synth --real-faces DIR``).

A detector that learned drawn faces may read a drawn world well and a street badly; a world whose signs
carry real photographs of their faces tells the two apart. The faces come from a GTSRB-layout folder
(one folder a class, each with its ``GT-*.csv`` of file names, regions of interest and class ids): for
every class of the map that GTSRB has, the largest crop of its track, cut to its region of interest and
masked by the drawn sign's own shape. Classes GTSRB lacks keep their drawn faces.
"""

import csv
from pathlib import Path

import cv2
import numpy as np

from mapstore.errors import BadInput
from mapstore.synth.signs import draw_sign
from mapstore.taxonomy import GTSRB_CLASSES, SIGN_CLASSES


def read_faces(folder):
    """{map class: BGR face photograph} of every class of the synthetic worlds that ``folder`` has."""
    # its own reading of the GTSRB tables, not mapstore.io.gtsrb's: synth imports nothing of the pipeline
    # (tests/test_layout.py): the worlds that test the pipeline are made apart from it
    folder = Path(folder)
    tables = sorted(folder.glob("*/GT-*.csv"))
    if not tables:
        raise BadInput(f"{folder} holds no GTSRB-layout folders (CLASS/GT-NNNNN.csv beside the crops); give the "
                       f"folder of a GTSRB training set")
    best = {}
    for table in tables:
        with open(table, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f, delimiter=";"):
                cls = GTSRB_CLASSES.get(int(row["ClassId"]))
                if cls not in SIGN_CLASSES:
                    continue
                x0, y0, x1, y1 = (int(row[k]) for k in ("Roi.X1", "Roi.Y1", "Roi.X2", "Roi.Y2"))
                area = (x1 - x0) * (y1 - y0)
                if area > best.get(cls, (0, None, None))[0]:
                    best[cls] = (area, table.parent / row["Filename"], (x0, y0, x1, y1))
    faces = {}
    for cls, (_, path, (x0, y0, x1, y1)) in sorted(best.items()):
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise BadInput(f"{path}: OpenCV cannot read this crop")
        faces[cls] = img[y0:y1 + 1, x0:x1 + 1]
    return faces


def face_texture(sign_class, faces, size=128):
    """A sign face as a (size, size, 4) BGRA texture: the photograph of ``faces`` where there is one, masked
    by the drawn sign's shape (so a plate keeps its outline), else the drawn face."""
    drawn = draw_sign(sign_class, size)
    photo = (faces or {}).get(sign_class)
    if photo is None:
        return drawn
    out = drawn.copy()
    out[..., :3] = cv2.resize(photo, (size, size), interpolation=cv2.INTER_CUBIC)
    out[..., 3] = drawn[..., 3]
    return np.ascontiguousarray(out)
