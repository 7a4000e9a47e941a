"""The GTSRB training layout (Stallkamp et al., IJCNN 2011): one folder a class, each with its GT-NNNNN.csv
(``Filename;Width;Height;Roi.X1;Roi.Y1;Roi.X2;Roi.Y2;ClassId``) beside the crops it names: the tables of the
detector's training sets (:mod:`mapstore.perception.datasets`), read by column name."""

import csv
from pathlib import Path

from mapstore.errors import BadInput

ROI = ("Roi.X1", "Roi.Y1", "Roi.X2", "Roi.Y2")


def rows(root):
    """(crop path, region of interest (x0, y0, x1, y1) in the crop's pixels, GTSRB class id) of every row of
    ``root``'s GT-NNNNN.csv files, the class folders in name order."""
    root = Path(root)
    tables = sorted(root.glob("*/GT-*.csv"))
    if not tables:
        raise BadInput(f"{root} holds no GTSRB-layout folders (CLASS/GT-NNNNN.csv beside the crops); give the "
                       f"folder of a GTSRB training set")
    for table in tables:
        with open(table, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f, delimiter=";"):
                try:
                    roi, cid = tuple(float(row[k]) for k in ROI), int(row["ClassId"])
                    name = row["Filename"]
                except (KeyError, TypeError, ValueError):
                    raise BadInput(f"{table}: a row without a Filename, {', '.join(ROI)} and ClassId: "
                                   f"{dict(row)}") from None
                yield table.parent / name, roi, cid
