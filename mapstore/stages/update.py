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
import re
from dataclasses import dataclass
from pathlib import Path

from mapstore.cluster import dask_client
from mapstore.errors import BadInput, MapstoreError
from mapstore.geometry.joins import DEFAULT_ENGINE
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
                 on_drive=None, then_georegister=False, on_georegister=None):
    """Every drive of ``manifest`` (see :func:`run`, with ``options``), resuming what a stopped batch left.
    Returns [(row, reports)]; ``on_drive(row, reports)`` is called after each drive.

    ``then_georegister``: once every drive is in, the geo-registration is fitted to the batch's GPS too
    (``mapstore georegister --with-map`` with its drives, one more version; see :func:`georegister_batch`),
    and ``on_georegister(report)`` is called with its report (None when nothing was left to average).

    ``engine`` "dask": the drives' ingest, detect and observe run as parallel Dask tasks (a local cluster,
    or ``scheduler`` with the store on a disk the workers share); their writes are serialised by the
    store's lock, one version each. detect-changes and promote then run here, drive after drive in the
    manifest's order, so that the belief each drive is judged against is the one a serial batch gives."""
    if engine not in ("local", "dask"):
        raise BadInput(f"unknown --engine {engine!r}; use local or dask")
    rows = read_manifest(manifest)
    out = []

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
            finish(r, _drive(store, r, options, progress=progress))
    else:
        with dask_client(scheduler) as client:
            futures = {r["drive"]: client.submit(_perceive, str(store.path), r, options, key=f"perceive-{r['drive']}",
                                                 pure=False) for r in rows if not is_first(store, r["drive"])}
            for r in rows:
                f = futures.get(r["drive"])
                if f is None:   # the map's own drive again: every step is done
                    finish(r, _drive(store, r, options, progress=progress))
                    continue
                try:
                    first = f.result()
                except MapstoreError as e:   # a worker's refusal, raised here: name the drive it belongs to
                    raise type(e)(_where(r, e)) from None
                reports = dict(first, **_drive(store, r, options, steps=MAP_STEPS))
                finish(r, reports)
    if then_georegister:
        later = [r["drive"] for r in everything if r["drive"] not in map_drives(store)]
        g = georegister_batch(store, later, progress=progress) if later else None
        if on_georegister:
            on_georegister(g)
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


def _where(r, e):
    return (f"line {r['line']} (drive {r['drive']}): {e} (the drives before it are in the store; run the same "
            f"manifest again to go on)")


def _drive(store, r, options, steps=STEPS, progress=None):
    try:
        return run(store, Drive.of_row(r), options, progress=progress, steps=steps)
    except MapstoreError as e:
        raise type(e)(_where(r, e)) from None


def _perceive(store_path, r, options):
    """A Dask task: one drive's ingest, detect and observe, on the worker's own connection to the store."""
    with Store.open(store_path, write=True) as s:
        return run(s, Drive.of_row(r), options, steps=PERCEPTION)
