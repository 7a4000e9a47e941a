"""Drives in: dashcam video or image folders with their GPS, into the store's drives and frames.

Video is decoded with OpenCV and decimated to the requested rate; each kept
frame gets a UTC time and a GPS position interpolated from the track. Frame
images go to ``<store>_frames/<drive>/`` beside the store (paths relative to
the store's folder). The images are written to a temporary folder and moved
into place only as the stage commits, so a failed ingest leaves neither rows
nor images behind.
"""

import datetime as dt
import os
import re
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapely.geometry import Point

from mapstore.errors import BadInput, StoreExists
from mapstore.geo import bearing_deg
from mapstore.io import embedded as embedded_io
from mapstore.io import gps as gps_io
from mapstore.io import lens as lens_io
from mapstore.io import video as video_mod
from mapstore.io.frames import frame_image_name, frames_dir
from mapstore.io.video import VIDEO_EXTS, check_video, decode_video, exif_track, read_images, video_start_time
from mapstore.store import folders

_DRIVE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def run(store, source, drive, vehicle, gps=None, fps=10.0, gps_offset=0.0, start_time=None, replace=False,
        camera=None, progress=None, side="front"):
    """Ingest one drive into the store as one version. Returns the stage report (a dict).

    ``source`` is a video file or a folder of images; ``gps`` a GPX, NMEA or
    CSV track (optional for GoPro video with GPMF and for images with EXIF GPS).
    ``gps_offset`` (seconds) is added to the track's clock; ``start_time``
    overrides the video's own start time.
    """
    staged = prepare(store, source, drive, vehicle, gps=gps, fps=fps, gps_offset=gps_offset, start_time=start_time,
                     replace=replace, camera=camera, progress=progress, side=side, then=lambda st: commit(store, st))
    return staged.report


@dataclass
class Staged:
    """A drive decoded and placed but not yet in the store: its version's ``params``, ``drive_row`` and frame
    ``rows`` (their images named as they will be once in the store), its ``report``, and the folder ``tmp``
    beside the store that holds the images until :func:`commit` makes it ``final``."""

    params: dict
    drive_row: dict
    rows: list
    report: dict
    tmp: Path
    final: Path

    def image(self, rel):
        """Where the image a row names (``rel``) is before the commit."""
        return self.tmp / Path(rel).name


def prepare(store, source, drive, vehicle, gps=None, fps=10.0, gps_offset=0.0, start_time=None, replace=False,
            camera=None, progress=None, side="front", then=None, hand_over_to=None):
    """Everything of :func:`run` but the write: decodes and places the drive's frames into a folder beside
    the store, reading the store only. Returns the :class:`Staged` drive, after ``then(staged)`` (run while the
    folder is still marked as this process's; :func:`run` commits there). ``hand_over_to``: the pid of the
    process on this machine that will commit it (a Dask batch's driver; see :func:`folders.filling`)."""
    source = Path(source)
    if not _DRIVE_NAME.match(drive or ""):
        raise BadInput(f"drive name {drive!r}: use letters, digits, '-', '_' or '.', up to 64 characters")
    if not vehicle:
        raise BadInput("--vehicle must not be empty")
    if fps <= 0:
        raise BadInput("--fps must be positive")
    if not source.exists():
        raise BadInput(f"{source} does not exist; give a video file or a folder of images")
    existing = store.read("drives", where="drive = ?", args=(drive,))
    if len(existing) and not replace:
        raise StoreExists(f"drive {drive!r} is already in {store.path.name}; pass --replace to ingest it again")
    if isinstance(start_time, str):
        start_time = gps_io.parse_time(start_time, "--start-time")
    is_video = source.is_file() and source.suffix.lower() in VIDEO_EXTS
    if source.is_file() and not is_video:
        raise BadInput(f"{source.name}: unknown source format; give a video ({', '.join(sorted(VIDEO_EXTS))}) "
                       f"or a folder of images")
    track = gps_io.read_track(gps) if gps else None
    rel_dir = frames_dir(store, drive)
    final = store.root / rel_dir
    # the pid and thread: drives of a batch are staged side by side, in processes and threads
    tmp = final.parent / f".{drive}.ingest-{os.getpid()}-{threading.get_ident()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        with folders.filling(store.path, tmp, hand_over_to=hand_over_to):
            src = _decode(source, is_video, track, start_time, fps, tmp, progress, side)
            frames, size, warnings = src["frames"], src["size"], src["warnings"]
            if src["track"] is None:   # images without capture times: each where its own EXIF puts it
                rows, dropped = _place_by_exif(frames, src["exifs"], drive, rel_dir, tmp, warnings)
                gps_source, gps_fixes = f"exif:{source.name}", sum(e["lat"] is not None for e in src["exifs"])
            else:
                track = src["track"].shifted(gps_offset) if gps_offset else src["track"]
                warnings += track.warnings
                rows, dropped = _place(frames, track, drive, rel_dir, tmp, warnings)
                gps_source, gps_fixes = track.source, len(track)
            report = dict(
                drive=drive, vehicle=vehicle, source=str(source), source_kind=src["kind"], frames=len(rows),
                dropped=dropped, source_fps=src["source_fps"], fps=src["fps"],
                start_time=_iso(frames[0][1]) if frames[0][1] is not None else None,
                start_time_from=src["how"], gps_source=gps_source, gps_fixes=gps_fixes, width=size[0],
                height=size[1], warnings=warnings, frames_dir=str(rel_dir),
            )
            # the focal the file says (phones, some dashcams): reconstruct starts from it, no search
            lens = lens_io.read_lens(src["first_video"], *size) if src.get("first_video") else None
            report["lens"] = lens
            if src["kind"] == "clips":
                report.update(clips=src["clips"], side=side, other_camera_clips=src["other_clips"],
                              gaps_s=[c["gap_before_s"] for c in src["clips"] if "gap_before_s" in c])
            params = dict(source=str(source), drive=drive, vehicle=vehicle, gps=str(gps) if gps else None, fps=fps,
                          gps_offset=gps_offset, start_time=_iso(start_time) if start_time else None, replace=replace)
            drive_row = dict(drive=drive, vehicle=vehicle, camera=camera or "camera0", source=str(source),
                             gps_source=gps_source, start_time=rows[0]["time"], end_time=rows[-1]["time"],
                             fps=src["fps"], n_frames=len(rows), n_dropped=dropped, width=size[0], height=size[1],
                             frames_dir=str(rel_dir), focal_px=lens["focal_px"] if lens else None,
                             focal_source=lens["source"] if lens else None)
            staged = Staged(params, drive_row, rows, report, tmp, final)
            if then is not None:
                then(staged)
            return staged
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise


def _decode(source, is_video, track, start_time, fps, tmp, progress, side="front"):
    """Decode the source's frames into ``tmp``: frames (decoded name, UTC time), size, rates, the track
    (``track``, else the video's GPMF or the images' EXIF GPS) and how the start time was found. A folder
    of videos is one drive of a dashcam's consecutive clips (of the camera ``side``)."""
    clips = None if is_video else video_mod.list_clips(source, side)
    if clips is not None:
        if start_time is not None:
            raise BadInput(f"{source}: clips are put in order by their own start times; leave out --start-time")
        mine, others = clips
        frames, size, (src_fps, used), warnings, track, report = video_mod.decode_clips(mine, fps, tmp, progress,
                                                                                       track=track)
        return dict(frames=frames, size=size, source_fps=src_fps, fps=used, how="each clip's own start time",
                    kind="clips", warnings=warnings, track=track, clips=report, other_clips=others,
                    first_video=mine[0] if mine else None)
    if not is_video:
        frames, size, exifs, how = read_images(source, tmp, start_time, fps, progress)
        timed = all(t is not None for _, t in frames)
        if track is not None and not timed:
            raise BadInput(f"{source.name}: its images carry no capture time, so a --gps track cannot place them; "
                           f"leave out --gps to place each image by its own EXIF position, or pass --start-time")
        if track is None and timed:
            track = exif_track(source, exifs, frames)
        return dict(frames=frames, size=size, source_fps=None, fps=None, how=how, kind="images", warnings=[],
                    track=track, exifs=exifs)
    check_video(source)
    if track is None:
        embedded = embedded_io.read_embedded(source)
        if embedded is None:
            raise BadInput(f"{source.name} carries no GPS of its own{embedded_io.missing_reader_hint()}; pass "
                           f"--gps with a GPX, NMEA or CSV track")
        track = embedded
    else:   # --gps comes first; the video's own track, if it has a sound one, still gives its clock
        embedded = embedded_io.read_clock(source)
    how = "--start-time"
    if start_time is None:
        start_time, how = video_start_time(source, embedded)
        if start_time is None:
            raise BadInput(f"{source.name}: no start time in the video (no creation time, no time in its name); "
                           f"pass --start-time")
    frames, size, src_fps, used_fps, warnings = decode_video(source, fps, start_time, tmp, progress)
    return dict(frames=frames, size=size, source_fps=src_fps, fps=used_fps, how=how, kind="video",
                warnings=list(warnings), track=track, first_video=source)


def _place(frames, track, drive, rel_dir, tmp, warnings):
    """The frames the track places, as rows of the frames layer; the others' images are deleted and the
    kept images renamed after their frame_index. Returns (rows, how many were dropped)."""
    times = np.array([t.timestamp() for _, t in frames])
    pos = track.interpolate(times)
    keep = np.flatnonzero(pos["valid"])
    dropped = len(frames) - len(keep)
    if len(keep) == 0:
        raise BadInput(
            f"the GPS track ({track.start:%Y-%m-%d %H:%M:%S} to {track.end:%H:%M:%S} UTC) covers none of the "
            f"{len(frames)} frames ({frames[0][1]:%Y-%m-%d %H:%M:%S} to {frames[-1][1]:%H:%M:%S} UTC); "
            f"check the track, or shift it with --gps-offset SECONDS"
        )
    if dropped:
        warnings.append(f"dropped {dropped} of {len(frames)} frames outside the GPS track or in gaps of its fixes")
    # The kept images are renamed to follow frame_index, and each row names the file it
    # will find after the renaming (the decoded name is only the image's place in the source).
    kept_names = _renumber(tmp, [frames[k][0] for k in keep])
    rows = []
    for new_idx, k in enumerate(keep):
        name, t = frames[k]
        h = pos["h"][k]
        rows.append(dict(
            drive=drive, frame_index=new_idx, time=_iso(t), image=str(rel_dir / kept_names[name]),
            speed_mps=float(pos["speed"][k]),
            heading_deg=None if np.isnan(pos["heading"][k]) else float(pos["heading"][k]),
            geometry=Point(float(pos["lon"][k]), float(pos["lat"][k]), 0.0 if np.isnan(h) else float(h)),
        ))
    return rows, dropped


def _place_by_exif(frames, exifs, drive, rel_dir, tmp, warnings):
    """Rows of the images that carry their own EXIF position (the others' images are deleted), renamed after
    their frame_index. Heading: the image's own (EXIF, Mapillary), else the bearing from the previous to the
    next placed image. Returns (rows, how many were dropped)."""
    keep = [k for k, e in enumerate(exifs) if e["lat"] is not None]
    dropped = len(frames) - len(keep)
    if dropped:
        warnings.append(f"dropped {dropped} of {len(frames)} images without an EXIF GPS position")
    lon = np.array([exifs[k]["lon"] for k in keep], float)
    lat = np.array([exifs[k]["lat"] for k in keep], float)
    prev, nxt = np.r_[0, np.arange(len(keep) - 1)], np.r_[np.arange(1, len(keep)), len(keep) - 1]
    moved = (lon[prev] != lon[nxt]) | (lat[prev] != lat[nxt])
    along = np.where(moved, bearing_deg(lon[prev], lat[prev], lon[nxt], lat[nxt]), np.nan)
    kept_names = _renumber(tmp, [frames[k][0] for k in keep])
    rows = []
    for i, k in enumerate(keep):
        e, (name, t) = exifs[k], frames[k]
        heading = e["heading"] if e["heading"] is not None else (None if np.isnan(along[i]) else float(along[i]))
        rows.append(dict(drive=drive, frame_index=i, time=_iso(t) if t is not None else None,
                         image=str(rel_dir / kept_names[name]), speed_mps=None, heading_deg=heading,
                         geometry=Point(float(e["lon"]), float(e["lat"]), float(e["h"] or 0.0))))
    return rows, dropped


def _renumber(tmp, kept):
    """Delete the images in ``tmp`` that are not ``kept`` and rename the kept ones after their new
    frame_index (their order in ``kept``); returns {decoded name: new name}."""
    kept_names = {name: frame_image_name(i) for i, name in enumerate(kept)}
    for p in tmp.iterdir():
        if p.name not in kept_names:
            p.unlink()
    # new names never exceed old ones, so renaming in ascending order never overwrites a kept image
    # that has not been moved yet
    for old, new in sorted(kept_names.items()):
        if old != new:
            os.replace(tmp / old, tmp / new)
    return kept_names


def commit(store, staged):
    """One version: the :class:`Staged` drive and its frames (replacing an earlier ingest of it); its images
    become its ``final`` folder at the commit, journalled by the store so that a kill leaves rows and images
    together."""
    drive = staged.drive_row["drive"]
    existing = store.read("drives", where="drive = ?", args=(drive,))
    if len(existing) and not staged.params["replace"]:
        raise StoreExists(f"drive {drive!r} is already in {store.path.name}; pass --replace to ingest it again")
    with store.stage("ingest", staged.params) as w:
        if len(existing):
            w.remove("drives", existing["feature_id"].tolist())
            w.remove_where("frames", "drive = ?", (drive,))
        w.add("drives", [staged.drive_row])
        w.add("frames", staged.rows)
        w.report = staged.report
        w.replace_folder(staged.tmp, staged.final, staged.final.parent / f".{drive}.old-{os.getpid()}")


def _iso(t):
    return t.astimezone(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
