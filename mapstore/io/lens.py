"""The lens a video file says it was shot with: a focal length the focal search can start from.

Phones and some action and dash cameras write the 35 mm equivalent focal length
(``FocalLengthIn35mmFormat``, in EXIF, XMP or QuickTime tags), or the focal length with the crop
factor (``ScaleFactor35efl``). ExifTool reads them from every container and maker's variant, as it
reads embedded GPS (:mod:`mapstore.io.embedded`); without it there is no prior and the search runs.
"""

import json
import logging
import math
import subprocess
from pathlib import Path

from mapstore.io.embedded import _number, cached_record, exiftool

log = logging.getLogger(__name__)

# the diagonal of a 36 x 24 mm frame: a 35 mm equivalent focal length is the focal that gives the same
# diagonal field of view on it (CIPA DC-008's definition)
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


def focal_px_of_35mm(focal_35mm, width, height):
    """The focal length in pixels of a ``width`` x ``height`` image whose 35 mm equivalent is ``focal_35mm``."""
    return float(focal_35mm) * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM


def read_lens(path, width, height):
    """``{"focal_px", "focal_35mm", "source"}`` of a video whose metadata gives a focal length, else None
    (none given, ExifTool missing, or a value no lens has)."""
    exe = exiftool()
    if exe is None:
        return None
    path = Path(path)
    tags = ["FocalLengthIn35mmFormat", "FocalLength", "ScaleFactor35efl", "Make", "Model"]
    record = cached_record(path)   # the GPS reader's, when it ran ExifTool on this file: no second run
    if record is not None:
        meta = {t: record[f"Main:{t}"] for t in tags if f"Main:{t}" in record}
    else:   # only these tags: quicker than the whole record with its embedded samples
        try:
            run = subprocess.run([exe, "-n", "-json", "-api", "LargeFileSupport=1", *(f"-{t}" for t in tags),
                                  str(path)], capture_output=True, text=True, timeout=120, check=False)
            meta = json.loads(run.stdout)[0] if run.stdout.strip() else {}
        except (subprocess.TimeoutExpired, json.JSONDecodeError, IndexError):
            meta = {}
    f35, how = _number(meta.get("FocalLengthIn35mmFormat")), "FocalLengthIn35mmFormat"
    if not f35 and _number(meta.get("FocalLength")) and _number(meta.get("ScaleFactor35efl")):
        f35, how = meta["FocalLength"] * meta["ScaleFactor35efl"], "FocalLength x ScaleFactor35efl"
    # 8 mm (a 180-degree fisheye's diagonal) to 600 mm: outside it the tag is a placeholder, not a lens
    if f35 is None or not 8 <= f35 <= 600:
        if f35:
            log.warning("%s: its metadata's 35 mm equivalent focal length %s mm is no lens's; ignored",
                        path.name, f35)
        return None
    camera = " ".join(str(meta[k]) for k in ("Make", "Model") if meta.get(k))
    source = f"{how} {f35:g} mm" + (f", {camera}" if camera else "")
    return dict(focal_px=round(focal_px_of_35mm(f35, width, height), 2), focal_35mm=float(f35), source=source)
