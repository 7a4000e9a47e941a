"""``mapstore update``: a drive through the map update (steps B and C), or a night's batch of them.

On a store with no map yet, the first drive builds it (step A): ``ingest``, ``reconstruct``, ``detect``,
``build-map`` and ``train localizer``, a version each. Every later drive goes through ``ingest``,
``detect``, ``observe``, ``detect-changes`` and ``promote``; each is still its own version, so ``log``
and ``diff --since`` read as if the stages had been run one by one.
A batch (a manifest CSV, one row a drive) runs the drives one after another in the manifest's order:
each drive's changes are judged against the belief the drives before it left. A batch that stopped
(a kill, a bad video in row 7) is run again with the same manifest: the stages a drive has already
done are read from the store's versions and skipped, so no drive is counted twice.
"""

import csv
import json
import logging
import os
import re
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from mapstore.cluster import dask_client
from mapstore.errors import BadInput, DrivesFailed, MapstoreError, StageFailed
from mapstore.geometry.joins import DEFAULT_ENGINE
from mapstore.geometry.registration import quiet_colmap
from mapstore.io import frames as frames_mod
from mapstore.stages import (
    build_map,
    detect,
    detect_changes,
    georegister,
    ingest,
    observe,
    promote,
    reconstruct,
    train_localizer,
)
from mapstore.store import folders
from mapstore.store.store import Store

log = logging.getLogger(__name__)

STEPS = ("ingest", "detect", "observe", "detect-changes", "promote")
# a first drive builds the map; georegister needs a later drive to average with, so it waits for one
# (``update --manifest --georegister``)
FIRST_STEPS = ("ingest", "reconstruct", "detect", "build-map", "train-localizer")

MANIFEST_COLUMNS = ("source", "gps", "drive", "vehicle")          # required
MANIFEST_OPTIONAL = ("start_time", "date", "fps", "gps_offset")


def ready(store):
    """BadInput unless the store has what a later drive is compared with: a geometric model, a map, a
    trained localizer (checked before anything of a drive is written)."""
    name = store.path.name
    if not len(store.read("geometric_models")):
        raise BadInput(f"{name} has no geometric model yet; run mapstore reconstruct on a first drive")
    if not store.count("temporary_signs"):
        raise BadInput(f"the map of {name} is empty; run mapstore build-map first")
    if not store.count("store_models", where="name = 'localizer'"):
        raise BadInput(f"{name} has no trained localizer; run mapstore train localizer {name}")


def has_map(store):
    """Whether the store has a geometric model, a map and a trained localizer (what :func:`ready` asks)."""
    return (len(store.read("geometric_models")) > 0 and store.count("temporary_signs") > 0
            and store.count("store_models", where="name = 'localizer'") > 0)


def map_drives(store):
    """The drives the store's geometric model was reconstructed from."""
    models = store.read("geometric_models")
    return set(json.loads(models["drives"].iloc[-1])) if len(models) else set()


def first_done_steps(store, drive):
    """The steps of a first drive already in the store, in order, each newer than the step before it."""
    last = {}
    for v in store.versions():
        p, c = v.get("params") or {}, v["command"]
        if c in ("ingest", "detect") and p.get("drive") == drive:
            last[c] = v["id"]
        elif c == "reconstruct" and drive in (p.get("drives") or []):
            last[c] = v["id"]
        elif c in ("build-map", "train-localizer"):
            last[c] = v["id"]
    return _in_order(last, FIRST_STEPS)


def _in_order(last, steps):
    """The first of ``steps`` that ``last`` ({step: its newest version}) has, each newer than the one before."""
    done, prev = [], 0
    for step in steps:
        if step not in last or last[step] < prev:
            break
        done.append(step)
        prev = last[step]
    return done


def first_drive(store, d, options, progress=None, around=None):
    """The first drive ``d`` of a store with no map: the map built from it, a version each step.
    Returns {step: its report}; the steps done before (a stopped run) are skipped. ``around``: as :func:`run`."""
    o = options
    done = first_done_steps(store, d.drive)
    _same_source(store, d, bool(done))
    todo = {
        "ingest": lambda: _ingest(store, d, progress),
        "reconstruct": lambda: reconstruct.run(store, [d.drive], reconstruct.ReconstructOptions(
            focal_px=o.focal_px, min_baseline_m=o.min_baseline_m), progress=progress),
        "detect": lambda: detect.run(store, d.drive, detector=o.detector, segmenter=o.segmenter, progress=progress),
        "build-map": lambda: build_map.run(store, progress=progress),
        "train-localizer": lambda: train_localizer.run(store, epochs=o.localizer_epochs, progress=progress),
    }
    out = {}
    for step in FIRST_STEPS:
        if step in done:
            out[step] = {"skipped": True}
            continue
        log.info("update %s (first drive): %s", d.drive, step)
        out[step] = _step(step, todo[step], around)
    return out


def _step(step, call, around):
    """``call()``, inside ``around(step)`` when given (a context manager: bench/drive.py measures each step)."""
    if around is None:
        return call()
    with around(step):
        return call()


def _ingest(store, d, progress):
    """The ingest step of drive ``d``, first or later."""
    return ingest.run(store, d.source, d.drive, d.vehicle, gps=d.gps, fps=d.fps, gps_offset=d.gps_offset,
                      start_time=d.start_time, progress=progress)


def _same_source(store, d, known):
    """Refuse a drive whose name the store already has from another source (or at all, if ``known`` is
    false: nothing of it was done by update)."""
    if known:
        first = next(v for v in store.versions() if v["command"] == "ingest"
                     and (v.get("params") or {}).get("drive") == d.drive)
        was = first["params"].get("source")
        if was and Path(was).resolve() != Path(d.source).resolve():
            raise BadInput(f"drive {d.drive!r} is already in {store.path.name}, from {was}; give the new drive "
                           f"its own --drive name")
    elif store.read("drives", where="drive = ?", args=(d.drive,)).shape[0]:
        raise BadInput(f"drive {d.drive!r} is already in {store.path.name}; give the new drive its own --drive name")


def done_steps(store, drive):
    """The steps of ``drive`` already in the store, in order, each newer than the step before it."""
    last = {}
    for v in store.versions():
        p = v.get("params") or {}
        if v["command"] in STEPS[:4] and p.get("drive") == drive:
            last[v["command"]] = v["id"]
        elif v["command"] == "promote" and p.get("after_drive") == drive:
            last["promote"] = v["id"]
    return _in_order(last, STEPS)


@dataclass(frozen=True)
class Drive:
    """One later drive: its video or image folder, name and vehicle, its GPS track and how to read its clock
    (as ``ingest``), and ``day``, the day it counts for in ``--min-days`` (None: the date of its frames)."""

    source: Path
    drive: str
    vehicle: str
    gps: Path | None = None
    fps: float = 10.0
    gps_offset: float = 0.0
    start_time: str | None = None
    day: str | None = None

    @classmethod
    def of_row(cls, r):
        """The drive of a manifest row (:func:`read_manifest`)."""
        return cls(r["source"], r["drive"], r["vehicle"], gps=r["gps"], fps=r["fps"], gps_offset=r["gps_offset"],
                   start_time=r["start_time"], day=r["date"])


@dataclass(frozen=True)
class UpdateOptions:
    """How a drive updates the map: the detect step's ``detector`` and ``segmenter`` (None: the defaults),
    detect-changes' ``radius`` R and join ``engine``, and promote's ``min_vehicles`` and ``min_days``."""

    detector: str | None = None
    segmenter: str | None = None
    radius: float = 20.0
    engine: str = DEFAULT_ENGINE
    min_vehicles: int = 2
    min_days: int = 2
    focal_px: float | None = None      # a first drive's camera, as reconstruct --focal-px
    min_baseline_m: float = 1.0        # a first drive's key frames, as reconstruct --min-baseline-m
    localizer_epochs: int = 20         # a first drive's localizer, as train localizer --epochs


def is_first(store, drive):
    """Whether ``drive`` goes the first drive's way: the store has no geometric model yet, or its model is
    built from this drive (a first drive that stopped goes on; a later drive is never reconstructed anew)."""
    return not len(store.read("geometric_models")) or drive in map_drives(store)


def run(store, d, options=UpdateOptions(), progress=None, steps=STEPS, around=None):
    """One drive ``d`` (:class:`Drive`) through the five steps (one version each). Returns {step: its report}.

    On a store with no geometric model the drive builds the map instead (:func:`first_drive`). A drive
    already in the store from this same source continues where it stopped: the steps it has done are
    skipped (reported as ``{"skipped": True}``); one from another source is refused. ``steps``: the steps
    to run here, in order (a batch on Dask runs the perception steps in workers and the map's steps in
    order). ``around(step)``: a context manager each step that runs is run inside (None: none)."""
    o = options
    drive = d.drive
    if steps == STEPS and is_first(store, drive):
        return first_drive(store, d, options, progress=progress, around=around)
    ready(store)
    done = done_steps(store, drive)
    _same_source(store, d, bool(done))
    out = {}
    todo = {
        "ingest": lambda: _ingest(store, d, progress),
        "detect": lambda: detect.run(store, drive, detector=o.detector, segmenter=o.segmenter, progress=progress),
        "observe": lambda: observe.run(store, drive, progress=progress),
        "detect-changes": lambda: detect_changes.run(store, drive, radius=o.radius, engine=o.engine, day=d.day),
        "promote": lambda: promote.run(store, min_vehicles=o.min_vehicles, min_days=o.min_days, after_drive=drive),
    }
    for step in steps:
        if step in done:
            out[step] = {"skipped": True}
            continue
        log.info("update %s: %s", drive, step)
        out[step] = _step(step, todo[step], around)
    return out


def read_manifest(path):
    """The rows of a manifest CSV (header ``source,gps,drive,vehicle[,start_time,date,fps,gps_offset]``), checked
    whole before any drive is processed; relative paths are taken from the manifest's folder."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no manifest at {path}; give a CSV with the columns {', '.join(MANIFEST_COLUMNS)}")
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        missing = [c for c in MANIFEST_COLUMNS if c not in cols]
        if missing:
            raise BadInput(f"{path.name}: no column(s) {', '.join(missing)}; its header must name "
                           f"{', '.join(MANIFEST_COLUMNS)} (and optionally {', '.join(MANIFEST_OPTIONAL)})")
        unknown = [c for c in cols if c not in MANIFEST_COLUMNS + MANIFEST_OPTIONAL]
        if unknown:
            raise BadInput(f"{path.name}: unknown column(s) {', '.join(unknown)}")
        rows = []
        for n, raw in enumerate(reader, start=2):   # line 1 is the header
            r = {k.strip(): (v or "").strip() for k, v in raw.items() if k}
            if not any(r.values()):
                continue
            rows.append(_manifest_row(path, n, r))
    if not rows:
        raise BadInput(f"{path.name} lists no drive")
    seen = {}
    for r in rows:
        if r["drive"] in seen:
            raise BadInput(f"{path.name} line {r['line']}: drive {r['drive']!r} is already on line {seen[r['drive']]}")
        seen[r["drive"]] = r["line"]
    return rows


def _manifest_row(path, n, r):
    where = f"{path.name} line {n}"
    for c in MANIFEST_COLUMNS:
        if c != "gps" and not r.get(c):
            raise BadInput(f"{where}: no {c}")
    out = dict(line=n, drive=r["drive"], vehicle=r["vehicle"], start_time=r.get("start_time") or None,
               date=r.get("date") or None)
    for c in ("source", "gps"):
        p = Path(r[c]) if r.get(c) else None
        if p is not None and not p.is_absolute():
            p = path.parent / p
        if p is not None and not p.exists():
            raise BadInput(f"{where}: {c} {p} does not exist")
        out[c] = p
    if out["date"] and not re.fullmatch(r"\d{4}-\d{2}-\d{2}", out["date"]):
        raise BadInput(f"{where}: date {out['date']!r}: give the day as YYYY-MM-DD")
    for c, default in (("fps", 10.0), ("gps_offset", 0.0)):
        try:
            out[c] = float(r[c]) if r.get(c) else default
        except ValueError:
            raise BadInput(f"{where}: {c} {r[c]!r} is not a number") from None
    return out


PERCEPTION = STEPS[:3]    # a drive's own steps: they read the model, never the belief
MAP_STEPS = STEPS[3:]     # the belief's steps: in the manifest's order, each drive after the ones before it


def run_manifest(store, manifest, options=UpdateOptions(), engine="local", scheduler=None, progress=None,
                 on_drive=None, then_georegister=False, on_georegister=None, workers=None):
    """Every drive of ``manifest`` (see :func:`run`, with ``options``), resuming what a stopped batch left.
    Returns [(row, reports)]; ``on_drive(row, reports)`` is called after each drive.

    ``then_georegister``: once every drive is in, the geo-registration is fitted to the batch's GPS too
    (``mapstore georegister --with-map`` with its drives, one more version; see :func:`georegister_batch`),
    and ``on_georegister(report)`` is called with its report (None when nothing was left to average).

    ``engine`` "dask": each drive's ingest, detect and observe are computed as a Dask task on a worker
    (:func:`perceive_drive`; ``scheduler``'s workers, with the store on a disk they share, else a local
    cluster of ``workers`` processes, one a core by default), which reads the store and writes nothing.
    This process is the one writer: drive after drive in the manifest's order it writes the drive's
    three versions, then runs detect-changes and promote, so each drive is judged against the belief a
    serial batch gives it. A task whose worker dies is run again on another one.

    A drive that fails with a mapstore error (a bad video in row k) is left out and the batch goes on;
    once the rest are done, :class:`DrivesFailed` names every such row (exit code 11). The first row,
    which builds the map, stops the batch instead."""
    if engine not in ("local", "dask"):
        raise BadInput(f"unknown --engine {engine!r}; use local or dask")
    if workers is not None and workers < 1:
        raise BadInput("--workers must be at least 1")
    rows = read_manifest(manifest)
    out, failed = [], []

    def finish(r, reports):
        out.append((r, reports))
        if on_drive:
            on_drive(r, reports)

    everything = rows
    if is_first(store, rows[0]["drive"]):   # the first row builds the map the others are compared with
        finish(rows[0], _drive(store, rows[0], options, progress=progress))
        rows = rows[1:]
    if rows:
        ready(store)
    if engine == "local":
        for r in rows:
            try:   # the error is said with its row at the end, with the others (DrivesFailed)
                finish(r, run(store, Drive.of_row(r), options, progress=progress))
            except MapstoreError as e:
                failed.append((r, e))
    elif rows:
        _dask_batch(store, rows, options, scheduler, workers, finish, failed, progress)
    if failed:
        failed.sort(key=lambda f: f[0]["line"])
        said = "; ".join(_where(r, e, hint=False) for r, e in failed)
        raise DrivesFailed(f"{len(failed)} of the {len(everything)} drives failed: {said}. The other drives are in "
                           f"the store; fix those rows and run the same manifest again to do them", failed)
    if then_georegister:
        later = [r["drive"] for r in everything if r["drive"] not in map_drives(store)]
        g = georegister_batch(store, later, progress=progress) if later else None
        if on_georegister:
            on_georegister(g)
    return out


def _dask_batch(store, rows, options, scheduler, workers, finish, failed, progress):
    """The later drives of a batch on Dask (see :func:`run_manifest`): perceived in workers, written here."""
    ahead = {}
    for r in rows:
        try:
            done = done_steps(store, r["drive"])
            _same_source(store, Drive.of_row(r), bool(done))
        except MapstoreError as e:
            failed.append((r, e))
            continue
        ahead[r["drive"]] = done
    n = len(ahead)
    try:
        _dask_drives(store, rows, options, scheduler, workers, finish, failed, progress, ahead)
    finally:
        folders.drop_handed(store.path)   # a drive a worker staged, then died before handing it over
    log.info("update --engine dask: %d drives perceived in workers", n)


def _dask_drives(store, rows, options, scheduler, workers, finish, failed, progress, ahead):
    todo = {}
    with dask_client(scheduler, processes=workers or os.cpu_count() or 1) as client:
        me = folders.owner()
        for r in rows:
            done = ahead.get(r["drive"])
            if done is not None and not set(PERCEPTION) <= set(done):
                todo[r["drive"]] = client.submit(perceive_drive, str(store.path), r, options, done, me,
                                                 key=f"perceive-{r['drive']}-{uuid.uuid4().hex[:8]}", pure=False)
        finished = 0
        if progress and todo:
            progress("perceive", 0, len(todo))
        for r in rows:
            if r["drive"] not in ahead:
                continue
            f = todo.get(r["drive"])
            try:
                reports = {}
                if f is not None:
                    work = _result(f, r)
                    finished += 1
                    if progress:
                        progress("perceive", finished, len(todo))
                    reports = _write_perceived(store, work)
                reports.update(run(store, Drive.of_row(r), options, steps=STEPS if f is None else MAP_STEPS))
            except MapstoreError as e:
                failed.append((r, e))
                continue
            finish(r, reports)


def _result(future, r):
    """A drive's task's result; a task Dask gave up on (its workers died each time it ran) is the drive's
    failure, not the batch's."""
    from distributed.scheduler import KilledWorker

    try:
        return future.result()
    except KilledWorker:
        raise StageFailed(f"the workers that perceived drive {r['drive']} died each time (out of memory?); "
                          f"see the workers' logs") from None


@dataclass
class Perceived:
    """What a worker hands the writer for one drive: the steps' results not yet in the store (None for a
    step a stopped batch had written), the worker's name and peak resident memory (MB), and the task's
    seconds."""

    drive: str
    ingest: object
    detect: object
    observe: object
    worker: str
    peak_mb: float
    seconds: float


def perceive_drive(store_path, r, options, done=(), owner=None):
    """A Dask task: drive ``r``'s (a manifest row's) ingest, detect and observe, the ones not ``done``, computed
    on this worker from the store at ``store_path`` (its model and localizer, and the drive's steps a stopped
    batch wrote); nothing is written to it. The decoded frames wait in a folder beside the store, handed to
    the writer ``owner`` ((host, pid)); the frames stream from that folder, a batch at a time, and never
    all sit in memory. One thread each for torch and OpenCV: a worker runs a task a thread."""
    import resource

    import cv2
    import torch

    t0 = time.perf_counter()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    quiet_colmap()
    d = Drive.of_row(r)
    staged = found = None
    with Store.open(store_path, only_read=True) as s:
        try:
            if "ingest" in done:
                frames, image = frames_mod.read(s, d.drive), (lambda rel: s.root / rel)
            else:
                staged = ingest.prepare(s, d.source, d.drive, d.vehicle, gps=d.gps, fps=d.fps,
                                        gps_offset=d.gps_offset, start_time=d.start_time, hand_over_to=owner)
                frames, image = frames_of(staged.rows), staged.image
            if "detect" not in done:
                found = detect.perceive(frames, image, d.drive, options.detector, options.segmenter, workers=1)
            folders.pause_point("perceive")   # tests: a worker killed mid-drive
            source = observe.HeldPerception(found.det_rows, found.seg_rows, image) if found else None
            seen = observe.compute(s, d.drive, frames=frames if staged else None, source=source, vehicle=d.vehicle)
        except BaseException:
            if staged is not None:
                drop_staged(s.path, staged, owner)
            raise
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return Perceived(d.drive, staged, found, seen, f"{socket.gethostname()}:{os.getpid()}", peak,
                     time.perf_counter() - t0)


def frames_of(rows):
    """A drive's rows of the frames layer, as :func:`mapstore.io.frames.read` gives them (before the write)."""
    import geopandas as gpd

    return gpd.GeoDataFrame(rows, geometry="geometry", crs="EPSG:4326").reset_index(drop=True)


def drop_staged(store_path, staged, owner=None):
    """A staged drive's folder that will not be committed, and its hand-over marker, removed."""
    shutil.rmtree(staged.tmp, ignore_errors=True)
    folders.release(store_path, staged.tmp, owner)


def _write_perceived(store, work):
    """The writer's part of a drive a worker perceived (:class:`Perceived`): its versions, one a step."""
    out = {}
    if work.ingest is not None:
        try:
            ingest.commit(store, work.ingest)
            out["ingest"] = work.ingest.report
        finally:
            drop_staged(store.path, work.ingest)   # moved into the store by now, unless the commit failed
    else:
        out["ingest"] = {"skipped": True}
    if work.detect is not None:
        detect.commit(store, work.detect)
        out["detect"] = work.detect.report
    else:
        out["detect"] = {"skipped": True}
    observe.commit(store, work.observe)
    out["observe"] = dict(work.observe.report, worker=work.worker, worker_peak_mb=round(work.peak_mb, 1),
                          worker_s=round(work.seconds, 2))
    return out


def georegister_batch(store, drives, progress=None):
    """After a batch: ``georegister --with-map`` with its drives, so that the map's place, heading and scale
    are the fit to every drive's GPS so far (one drive's GPS bias, a metre or two, is what the first model
    inherits; a fleet of n drives leaves about 1/sqrt(n) of it). Run after the batch rather than after each
    drive: the fit does not depend on the order, and the drives' observations are all in by then (a Dask batch
    observes them in parallel), so every layer moves once. A batch run again whose drives the
    geo-registration is fitted to already writes nothing (returns None)."""
    if set(drives) <= set(georegister.registered_drives(store.read("geometric_models").iloc[-1])):
        return None
    return georegister.run(store, list(drives), progress=progress, with_map=True)


def _where(r, e, hint=True):
    said = f"line {r['line']} (drive {r['drive']}): {e}"
    return said + (" (the drives before it are in the store; run the same manifest again to go on)" if hint else "")


def _drive(store, r, options, steps=STEPS, progress=None):
    try:
        return run(store, Drive.of_row(r), options, progress=progress, steps=steps)
    except MapstoreError as e:
        raise type(e)(_where(r, e)) from None
