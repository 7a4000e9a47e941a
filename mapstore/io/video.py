"""Frames in: a dashcam video decoded with OpenCV, or a folder of images, with their capture times.
"""

import datetime as dt
import logging
import re
import shutil
from pathlib import Path

import av
import cv2

from mapstore.errors import BadInput
from mapstore.io import embedded as embedded_io
from mapstore.io import gps as gps_io
from mapstore.io.frames import frame_image_name

log = logging.getLogger(__name__)


VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".m4v", ".ts"}


IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}


# times dashcams write into file names: 20240501_083015, 2024-05-01_08-30-15, 20240501-083015
_NAME_TIME = re.compile(r"(20\d{2})[-_]?(\d{2})[-_]?(\d{2})[-_T ]?(\d{2})[-_:]?(\d{2})[-_:]?(\d{2})")



def write_jpeg(path, img):
    """Encode with OpenCV, write with Python: cv2.imwrite only returns False when the disk is full, while
    a Python write raises the OSError (ENOSPC, with the file name) that the CLI reports as a full disk."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise BadInput(f"OpenCV cannot encode the frame {Path(path).name} as JPEG")
    try:
        Path(path).write_bytes(buf.tobytes())
    except OSError as e:   # a failed write() names no file; the message must name the disk
        raise OSError(e.errno, e.strerror, str(path)) from None

def video_start_time(path, track_hint=None):
    """When the video started, as a real camera records it: (UTC datetime or None, how it was found).

    Order: GPS embedded in the video (its UTC clock), the container's
    creation time, a time in the file name (taken as UTC).
    """
    if track_hint is not None and getattr(track_hint, "video_start", None) is not None:
        return track_hint.video_start, "embedded GPS time"
    try:
        with av.open(str(path)) as c:
            ct = c.metadata.get("creation_time")
        if ct:
            t = dt.datetime.fromisoformat(ct.replace("Z", "+00:00"))
            if t.year > 1971:
                return (t if t.tzinfo else t.replace(tzinfo=dt.UTC)), "container creation time"
    except (av.error.FFmpegError, ValueError, OSError) as e:  # unreadable container: try the file name
        log.debug("no creation time from %s: %s", path, e)
    m = _NAME_TIME.search(Path(path).stem)
    if m:
        try:
            return dt.datetime(*map(int, m.groups()), tzinfo=dt.UTC), "time in the file name"
        except ValueError:
            pass
    return None, None


def check_video(path):
    """Refuse, before anything else is asked of it, a video file that holds no frame OpenCV can read."""
    path = Path(path)
    if path.stat().st_size == 0:
        raise BadInput(f"{path.name} is empty (0 bytes): it has no video frames")
    cap = cv2.VideoCapture(str(path))
    try:
        ok = cap.isOpened() and cap.read()[0]
    finally:
        cap.release()
    if not ok:
        raise BadInput(f"{path.name}: OpenCV cannot open this video: it has no video frames that can be read "
                       f"(not a video, or damaged); give a video file (mp4, mov, avi, mkv) or a folder of images")


def decode_video(path, fps, start, tmp, progress):
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise BadInput(f"{Path(path).name}: OpenCV cannot open this video (corrupt, or an unsupported codec)")
    src_fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    if not (1.0 <= src_fps <= 1000.0):
        cap.release()
        raise BadInput(f"{Path(path).name}: the video reports no usable frame rate ({src_fps}); re-encode it")
    if fps > src_fps + 1e-6:
        log.warning("requested %.2f fps but the video has %.2f fps; keeping every frame", fps, src_fps)
        fps = src_fps
    frames = []
    i = 0
    next_t = 0.0
    size = None
    while True:
        ok, img = cap.read()
        if not ok:
            break
        t = i / src_fps
        if t + 0.5 / src_fps >= next_t:
            name = frame_image_name(len(frames))
            write_jpeg(tmp / name, img)
            size = img.shape[1], img.shape[0]
            frames.append((name, start + dt.timedelta(seconds=t)))
            next_t += 1.0 / fps
        i += 1
        if progress and i % 10 == 0:
            progress("decode", i, max(expected, i))
    cap.release()
    warnings = []
    if i == 0:
        raise BadInput(f"{Path(path).name}: no frame could be decoded (corrupt or truncated video)")
    if expected and i < expected * 0.98:
        warnings.append(f"the video ended after {i} of {expected} frames (truncated?)")
    return frames, size, src_fps, fps, warnings


def read_images(folder, tmp, start_time, fps, progress):
    """A folder's images in file-name order, copied into ``tmp`` as frames (name, UTC time or None).

    Times: ``start_time`` + k / ``fps`` when given, else each image's EXIF time. When not every image has
    a time, the images are placed by their own EXIF positions (ingest); a folder whose images have neither
    a time nor a position is refused. Returns (frames, size, exifs, how the times were found).
    """
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise BadInput(f"{folder}: no video clips ({', '.join(sorted(VIDEO_EXTS))}) and no images (jpg, png, tif) "
                       f"in this folder; give a video, a folder of one drive's clips, or a folder of images")
    exifs = [gps_io.read_exif(p) for p in files]
    times = [e["time"] for e in exifs]
    if start_time is not None:
        times = [start_time + dt.timedelta(seconds=k / fps) for k in range(len(files))]
        how = "--start-time and --fps"
    elif all(t is not None for t in times):
        how = "EXIF GPS time"
    elif any(e["lat"] is not None for e in exifs):
        how = "none: each image placed by its own EXIF position"
    else:
        raise BadInput(
            f"{folder}: its {len(files)} images carry neither a capture time nor a GPS position in EXIF, so "
            f"nothing places them; pass --gps with a track and --start-time (and --fps for their rate)"
        )
    frames = []
    size = None
    for k, (p, t) in enumerate(zip(files, times)):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise BadInput(f"{p.name}: OpenCV cannot read this image")
        name = frame_image_name(k)
        if p.suffix.lower() in (".jpg", ".jpeg") and exifs[k].get("orientation") in (None, 1):
            # the camera's own file: no second JPEG loss, and its EXIF (focal length) reaches COLMAP
            shutil.copyfile(p, tmp / name)
        else:   # PNG/TIFF, or a rotated JPEG: the upright pixels OpenCV decoded
            write_jpeg(tmp / name, img)
        size = img.shape[1], img.shape[0]
        frames.append((name, t))
        if progress:
            progress("images", k + 1, len(files))
    return frames, size, exifs, how


def exif_track(folder, exifs, frames):
    """The track of the images' own EXIF positions at their times."""
    fixes = [(t, e["lat"], e["lon"], e["h"], None, e["heading"]) for (_, t), e in zip(frames, exifs)
             if e["lat"] is not None]
    if not fixes:
        raise BadInput(f"{folder}: the images carry no EXIF GPS; pass --gps with a track")
    return gps_io.Track.from_fixes(fixes, f"exif:{Path(folder).name}")


# a clip's camera in the names dashcams give it: BlackVue's N/E/P/M (normal, event, parking, manual) then
# F/R (front, rear), or a bare _F/_R as Viofo and others write
_CLIP_SIDE = re.compile(r"[-_](?:[NEPMI])?([FR])$", re.I)
SIDES = ("front", "rear")
# clips of one drive follow each other within this many seconds; a longer pause (a parked car) is a gap
CLIP_GAP_S = 2.0


def clip_side(path):
    """``front`` or ``rear`` from a clip's file name (front when the name says neither)."""
    m = _CLIP_SIDE.search(Path(path).stem)
    return "rear" if m and m.group(1).upper() == "R" else "front"


def list_clips(folder, side="front"):
    """A dashcam's folder of clips of one drive: (the clips of camera ``side``, how many of other cameras).

    A folder with images and no video is not a folder of clips: None."""
    if side not in SIDES:
        raise BadInput(f"unknown camera side {side!r}; use front or rear")
    videos = sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in VIDEO_EXTS)
    if not videos:
        return None
    images = [p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS]
    if images:
        raise BadInput(f"{folder} holds both videos and images; give a folder of one drive's clips, or of its images")
    mine = [p for p in videos if clip_side(p) == side]
    if not mine:
        raise BadInput(f"{folder}: none of its {len(videos)} clips is of the {side} camera (by their names)")
    return mine, len(videos) - len(mine)


def clip_track(clip, given=None):
    """A clip's GPS, as (track, its embedded track or None): ``given`` (the drive's --gps) first; else the
    clip's own embedded track (GoPro GPMF, CAMM, BlackVue, Novatek...: :mod:`embedded`); else a track file of
    the same name beside it (GPX, NMEA, CSV, a BlackVue .gps). The embedded track is read with --gps too,
    for the clip's start time."""
    if given is not None:
        return given, embedded_io.read_clock(clip)
    embedded = embedded_io.read_embedded(clip)
    if embedded is not None:
        return embedded, embedded
    for ext in (".gpx", ".nmea", ".csv", ".gps"):
        for side_file in (clip.with_suffix(ext), clip.with_suffix(ext.upper())):
            if side_file.exists():
                return gps_io.read_track(side_file), None
    return None, None


def decode_clips(clips, fps, tmp, progress, track=None):
    """Every clip's frames in start-time order, one drive: (frames, size, rates, warnings, the merged track,
    the clips' report). Frames follow each other across clip boundaries; a pause between clips longer than
    CLIP_GAP_S is recorded in the report, and no frame is made up for it."""
    starts, skipped = [], []
    for clip in clips:
        try:
            check_video(clip)
            own, embedded = clip_track(clip, track)
        except BadInput as e:   # one damaged clip (a card pulled mid-write): named, and the drive goes on
            skipped.append(f"{clip.name} skipped: {e}")
            continue
        start, how = video_start_time(clip, embedded)
        if start is None:
            raise BadInput(f"{clip.name}: no start time (no embedded GPS time, no creation time, no time in its "
                           f"name); a drive of clips is put in order by their start times")
        if own is None:
            raise BadInput(f"{clip.name} carries no GPS of its own{embedded_io.missing_reader_hint()} and has no "
                           f"track file of its name beside it; pass --gps with the drive's track")
        starts.append((start, clip, own, how))
    if not starts:
        raise BadInput(f"no clip of {clips[0].parent} could be read: " + "; ".join(skipped))
    starts.sort(key=lambda s: s[0])
    frames, size, rates, warnings, report, tracks = [], None, set(), list(skipped), [], {}
    prev_end = None
    for start, clip, own, how in starts:
        part = tmp / f".clip-{len(report)}"
        part.mkdir()
        got, size_k, src_fps, used, warn = decode_video(clip, fps, start, part, progress)
        if size is not None and size_k != size:
            raise BadInput(f"{clip.name} is {size_k[0]}x{size_k[1]}, the clips before it {size[0]}x{size[1]}: "
                           f"one drive is one camera")
        size = size_k
        rates.add(used)
        for name, t in got:   # renumbered after the clips before it
            new = frame_image_name(len(frames))
            (part / name).rename(tmp / new)
            frames.append((new, t))
        part.rmdir()
        end = got[-1][1] if got else start
        gap = (start - prev_end).total_seconds() if prev_end is not None else 0.0
        row = dict(clip=clip.name, start=start.isoformat(), start_from=how, frames=len(got),
                   gps=own.source if own is not None else None)
        if gap > CLIP_GAP_S:
            row["gap_before_s"] = round(gap, 2)
        report.append(row)
        warnings += [f"{clip.name}: {w}" for w in warn]
        tracks[own.source] = own
        prev_end = end
    return frames, size, (src_fps, max(rates)), warnings, _merged(list(tracks.values())), report


def _merged(tracks):
    """One track of the clips' tracks (the same file named by every clip counts once)."""
    if len(tracks) == 1:
        return tracks[0]
    fixes = []
    for tr in tracks:
        for k in range(len(tr)):
            fixes.append((dt.datetime.fromtimestamp(tr.t[k], dt.UTC), tr.lat[k], tr.lon[k], tr.h[k],
                          None if tr.speed is None else tr.speed[k], None if tr.heading is None else tr.heading[k]))
    return gps_io.Track.from_fixes(fixes, "clips: " + ", ".join(tr.source for tr in tracks),
                                   warnings=[w for tr in tracks for w in tr.warnings])
