"""The frames of ingested drives and their images beside the store: one reader for every stage.

A drive's images live in ``<store>_frames/<drive>/`` and are named after
``frame_index`` (:func:`frame_image_name`). Every stage that reads images gets
its frames here, so a store whose rows do not name the file that holds their
frame is refused before anything is computed from the wrong pictures.

mapstore 0.1 before this check renamed the kept images after dropping frames
outside the GPS track but wrote the old names into ``frames.image``: frame
``i`` pointed at the image of a later frame. Its images were renamed
correctly, so such a store is repaired by pointing each row at
``frame_image_name(frame_index)`` (:func:`check`, ``mapstore info --check --repair``).
"""

from pathlib import Path, PurePosixPath

from mapstore.errors import BadInput
from mapstore.store.folders import own_file

# layers computed from a drive's images: a repair of its frames leaves them built on the wrong pictures
_DERIVED = ("geometric_cameras", "frame_detections", "frame_segmentations", "realtime_detections")


def frame_image_name(frame_index):
    """File name of a frame's image inside its drive's folder: it follows ``frame_index``."""
    return f"{int(frame_index):06d}.jpg"


def frames_dir(store, drive):
    """Folder of a drive's frame images, relative to the store's folder."""
    return Path(f"{store.path.stem}_frames") / drive


def _misnamed(frames):
    """Rows whose image is not the file named after their frame_index in their drive's folder."""
    bad = []
    for r in frames.itertuples():
        p = PurePosixPath(str(r.image).replace("\\", "/"))
        if p.name != frame_image_name(r.frame_index):
            bad.append(r)
    return bad


def read(store, drives, check_images=True):
    """The current frames of ``drives`` (a name or a list), sorted by drive and frame_index.

    Refuses (BadInput) an unknown drive, rows that point at the wrong image
    and, with ``check_images``, images that are missing.
    """
    single = isinstance(drives, str)
    drives = [drives] if single else list(drives)
    frames = store.read("frames")
    known = set(frames["drive"]) if len(frames) else set()
    missing = [d for d in drives if d not in known]
    if missing:
        names = ", ".join(sorted(known)) or "none"
        raise BadInput(f"no drive {repr(missing[0]) if single else ', '.join(missing)} in {store.path.name} (drives: "
                       f"{names}); "
                       f"ingest it first")
    frames = frames[frames["drive"].isin(drives)].sort_values(["drive", "frame_index"]).reset_index(drop=True)
    for image in frames["image"]:
        own_file(store.path, image)
    bad = _misnamed(frames)
    if bad:
        raise BadInput(
            f"{len(bad)} frames of drive {bad[0].drive!r} point at the wrong image (first: frame {bad[0].frame_index} "
            f"-> {bad[0].image}), written by an earlier mapstore that dropped frames outside the GPS track; "
            f"run `mapstore info {store.path.name} --check --repair`, or ingest the drive again with --replace"
        )
    if check_images:
        absent = [p for p in frames["image"] if not (store.root / p).exists()]
        if absent:
            raise BadInput(f"{len(absent)} frame images are missing under {store.root} (first: {absent[0]}); "
                           f"ingest the drive again with --replace")
    return frames


def check(store, repair=False):
    """Check every drive's frames against their images; with ``repair``, fix misnamed rows in one version.

    Returns a dict: ``problems`` (one line each), ``repaired`` (drives),
    ``unresolved`` (how many problems are left) and ``version`` (the repair's version, or None).
    """
    frames = store.read("frames")
    problems, fixes, repaired = [], [], []
    if not len(frames):
        return dict(problems=problems, repaired=repaired, unresolved=0, version=None, frames=0, drives=0)
    for drive, rows in frames.sort_values(["drive", "frame_index"]).groupby("drive", sort=True):
        for image in rows["image"]:
            own_file(store.path, image)
        bad = _misnamed(rows)
        absent = [p for p in rows["image"] if not (store.root / p).exists()]
        if bad:
            folder = frames_dir(store, drive)
            target = [str(folder / frame_image_name(r.frame_index)) for r in rows.itertuples()]
            fixable = all((store.root / t).exists() for t in target)
            derived = [lay for lay in _DERIVED if store.count(lay, where="drive = ?", args=(drive,))]
            line = (f"drive {drive!r}: {len(bad)} of {len(rows)} frames point at the wrong image "
                    f"(first: frame {bad[0].frame_index} -> {bad[0].image})")
            if not fixable:
                line += "; the images named after the frames are not all there: ingest the drive again with --replace"
            elif derived:
                line += (f"; {', '.join(derived)} were computed from these frames: ingest the drive again with "
                         f"--replace and run its stages again")
            elif repair:
                fix = rows.copy()
                fix["image"] = target
                fixes.append(fix)
                repaired.append(drive)
                line += f"; repaired: each row now names {folder}/NNNNNN.jpg after its frame_index"
            else:
                line += "; `--repair` points each row at its own image"
            problems.append(line)
        elif absent:
            problems.append(f"drive {drive!r}: {len(absent)} of {len(rows)} frame images are missing "
                            f"(first: {absent[0]}); ingest the drive again with --replace")
    version = None
    if fixes:
        with store.stage("repair-frames", dict(drives=repaired)) as w:
            for fix in fixes:
                w.update("frames", fix)
            w.report = dict(repaired=repaired, problems=problems)
            version = w.version
    return dict(problems=problems, repaired=repaired, unresolved=len(problems) - len(repaired), version=version,
                frames=len(frames), drives=int(frames["drive"].nunique()))
