"""GPS embedded in a camera's own video file.

GoPro's GPMF is read by py-gpmf-parser (:func:`mapstore.io.gps.read_gpmf`). Every other maker's track is
read by ExifTool (``exiftool -ee``): CAMM (Google's camera motion metadata: 360 cameras, phones, Street
View apps), BlackVue's ``gps `` box, Novatek's ``freeGPS`` blocks (Viofo and most low-cost dashcams),
Garmin, Kenwood, Nextbase, DJI, Insta360 and more. ExifTool rather than mapillary_tools' parsers:
mapillary_tools reads CAMM, BlackVue and GPMF but not Novatek, the format of most cheap cameras, and
ExifTool has followed the makers' undocumented variants for years (Debian: libimage-exiftool-perl).
"""

import datetime as dt
import json
import logging
import shutil
import subprocess
from collections import OrderedDict
from pathlib import Path

import numpy as np

from mapstore.errors import BadInput
from mapstore.io import gps as gps_io

log = logging.getLogger(__name__)

EXIFTOOL_INSTALL = ("ExifTool reads the GPS that most dashcams embed in their videos; install it "
                    "(Debian/Ubuntu: apt install libimage-exiftool-perl, macOS: brew install exiftool)")


def exiftool():
    """The exiftool program's path, or None when it is not installed."""
    return shutil.which("exiftool")


def missing_reader_hint():
    """A sentence for a "no GPS" message when the reader of embedded tracks is missing, else ''."""
    return "" if exiftool() else f" ({EXIFTOOL_INSTALL})"


def read_embedded(path):
    """The GPS track embedded in a video, or None if it carries none (or ExifTool is not installed).

    The track's ``video_start`` is the UTC time of the video's first frame where the file says when
    each fix was taken within the video (GoPro, CAMM); otherwise it is left to the container's
    clock. A track that is there but unusable (impossible coordinates, no times) raises BadInput naming
    the file."""
    track = gps_io.read_gpmf(path)
    if track is not None:
        return track
    return read_exiftool(path)


def read_clock(path):
    """The embedded track of a video whose GPS is given another way (--gps): only its clock is wanted, so
    a damaged one is None rather than an error."""
    try:
        return read_embedded(path)
    except BadInput:
        return None


# the last few files' ExifTool records, by (path, inode, size, modification time): ingest reads a video's GPS and
# then its lens from the same record, and reading a long video takes ExifTool seconds
_RECORDS = OrderedDict()
_KEEP_RECORDS = 4


def _record_key(path):
    st = path.stat()
    return str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns


def exiftool_record(path):
    """ExifTool's ``-ee -n -json -G3`` record of ``path``: every tag, the file's own in the ``Main:`` group and
    each embedded sample in its own ``DocN:`` group; {} if it reads nothing, None when ExifTool is missing.
    The record is kept while the file is unchanged (:func:`cached_record`)."""
    exe = exiftool()
    if exe is None:
        return None
    path = Path(path)
    key = _record_key(path)
    if key in _RECORDS:
        return _RECORDS[key]
    try:
        # -n: numbers, not degrees-minutes strings; -G3: each sample its own "DocN:" group
        run = subprocess.run([exe, "-ee", "-n", "-json", "-G3", "-api", "LargeFileSupport=1", str(path)],
                             capture_output=True, text=True, timeout=900, check=False)
    except subprocess.TimeoutExpired:
        raise BadInput(f"{path.name}: ExifTool took over 15 minutes to read its embedded GPS; pass --gps "
                       f"with a track instead") from None
    try:
        meta = json.loads(run.stdout)[0] if run.stdout.strip() else {}
    except (json.JSONDecodeError, IndexError):
        meta = {}
    if not meta:
        log.debug("exiftool read nothing of %s: %s", path, run.stderr.strip())
    _RECORDS[key] = meta
    while len(_RECORDS) > _KEEP_RECORDS:
        _RECORDS.popitem(last=False)
    return meta


def cached_record(path):
    """The record :func:`exiftool_record` already read of ``path`` as it is now, else None (nothing is run)."""
    try:
        return _RECORDS.get(_record_key(Path(path)))
    except OSError:
        return None


def read_exiftool(path):
    """The GPS fixes ExifTool finds embedded in ``path`` as a Track, or None if there are none."""
    meta = exiftool_record(path)
    if not meta:
        return None
    return track_from_exiftool(meta, Path(path).name)


def track_from_exiftool(meta, name):
    """A Track from ExifTool's ``-ee -n -json -G3`` record of one file (its ``DocN:`` samples)."""
    docs = {}
    for key, value in meta.items():
        group, _, tag = key.partition(":")
        if group.startswith("Doc") and group[3:].isdigit():
            docs.setdefault(int(group[3:]), {})[tag] = value
    fixes, offsets, untimed, void = [], [], 0, 0
    for _, d in sorted(docs.items()):
        lat, lon = d.get("GPSLatitude"), d.get("GPSLongitude")
        if not isinstance(lat, (int, float)) or not isinstance(lon, (int, float)):
            continue
        if lat == 0 and lon == 0:   # cameras write zeros before their first fix
            void += 1
            continue
        t = _exif_time(d.get("GPSDateTime"))
        if t is None:
            untimed += 1
            continue
        speed = d.get("GPSSpeed")   # km/h in ExifTool's tags
        fixes.append((t, float(lat), float(lon), _number(d.get("GPSAltitude")),
                      None if not isinstance(speed, (int, float)) else speed / 3.6, _number(d.get("GPSTrack"))))
        if isinstance(d.get("SampleTime"), (int, float)):
            offsets.append(t.timestamp() - float(d["SampleTime"]))
    if not fixes:
        if untimed:
            raise BadInput(f"{name}: its embedded GPS has {untimed} fixes but no times; pass --gps with a track")
        return None
    warnings = [f"{name}: {void} embedded fixes without a position (before the first fix) left out"] if void else []
    track = gps_io.Track.from_fixes(fixes, f"embedded:{name}", warnings)
    # the first frame's time: each fix's time less its time within the video (the camera's clock on both)
    track.video_start = (dt.datetime.fromtimestamp(float(np.median(offsets)), dt.UTC) if offsets else None)
    return track


def _number(v):
    return float(v) if isinstance(v, (int, float)) else None


def _exif_time(text):
    """ExifTool's ``YYYY:MM:DD HH:MM:SS[.f][Z|+hh:mm]`` as a UTC datetime, or None."""
    if not isinstance(text, str) or len(text) < 19:
        return None
    try:   # its date's colons made ISO 8601's dashes; the rest is ISO already
        return gps_io.parse_time(text[:4] + "-" + text[5:7] + "-" + text[8:10] + "T" + text[11:])
    except BadInput:
        return None
