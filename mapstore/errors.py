"""Errors of mapstore: plain exceptions with an exit code.

The library raises these; the CLI turns each into one line on stderr and exits
with its code. They subclass a builtin as well, so callers that do not know
mapstore can still catch them sensibly (as rasterio does).
"""

import errno
import os
import shutil

# Exit codes, one table so scripts can rely on them.
EXIT_USAGE = 2
EXIT_NOT_FOUND = 3
EXIT_BAD_STORE = 4
EXIT_STORE_TOO_NEW = 5
EXIT_LOCKED = 6
EXIT_READ_ONLY = 7
EXIT_BAD_INPUT = 8
EXIT_STAGE_FAILED = 9
EXIT_DAMAGED = 10
EXIT_DRIVES_FAILED = 11   # a batch (update --manifest) did some drives, not all
EXIT_INTERRUPTED = 130


class MapstoreError(Exception):
    """Base of every error mapstore reports to a user."""

    exit_code = 1


class StoreNotFound(MapstoreError, FileNotFoundError):
    """No store at the given path."""

    exit_code = EXIT_NOT_FOUND


class StoreExists(MapstoreError, FileExistsError):
    """Something would be overwritten (a store, a drive, an output folder) without --replace/--overwrite."""

    exit_code = EXIT_USAGE


class NotAGeoPackage(MapstoreError, ValueError):
    """The file is not an SQLite GeoPackage."""

    exit_code = EXIT_BAD_STORE


class NotAMapstore(MapstoreError, ValueError):
    """A GeoPackage made by another tool (no mapstore tables)."""

    exit_code = EXIT_BAD_STORE


class StoreTooNew(MapstoreError, RuntimeError):
    """A store written by a newer mapstore, with migrations this one does not know."""

    exit_code = EXIT_STORE_TOO_NEW


class StoreLocked(MapstoreError, TimeoutError):
    """Another process kept writing the store longer than MAPSTORE_LOCK_TIMEOUT."""

    exit_code = EXIT_LOCKED


class ReadOnlyStore(MapstoreError, PermissionError):
    """A write to a store that is read-only (file mode, or opened for reading)."""

    exit_code = EXIT_READ_ONLY


class DrivesFailed(MapstoreError, RuntimeError):
    """Some drives of a batch (``update --manifest``) failed and the others are in the store; ``failed``:
    [(manifest row, its error)]."""

    exit_code = EXIT_DRIVES_FAILED

    def __init__(self, message, failed=()):
        super().__init__(message)
        self.failed = list(failed)


class NoSuchLayer(MapstoreError, KeyError):
    """A layer name that the store does not have."""

    exit_code = EXIT_NOT_FOUND

    def __str__(self):  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class NoSuchVersion(MapstoreError, LookupError):
    """A version number or date that the store does not have (see mapstore log)."""

    exit_code = EXIT_NOT_FOUND


class BadInput(MapstoreError, ValueError):
    """A user's file or argument that mapstore cannot use."""

    exit_code = EXIT_BAD_INPUT


class StageFailed(MapstoreError, RuntimeError):
    """A stage ran but could not produce a usable result (too few frames, ...)."""

    exit_code = EXIT_STAGE_FAILED


class GpsMisfit(StageFailed):
    """A model was built but its frames' GPS could not align it (the track, not the frames, is at fault)."""


class DiskFull(StageFailed):
    """The disk filled up while a stage wrote: nothing of the stage was kept."""


class StoreDamaged(MapstoreError, RuntimeError):
    """SQLite finds the store's file malformed, truncated or unreadable: nothing is written to it."""

    exit_code = EXIT_DAMAGED


# SQLite's result codes of a file that is not what its own structure says (sqlite3's ``sqlite_errorname``)
_DAMAGE_CODES = ("SQLITE_CORRUPT", "SQLITE_NOTADB")
_DAMAGE_WORDS = ("database disk image is malformed", "file is not a database")


def is_damaged(e):
    """Whether an exception is SQLite (or GDAL's copy of it) finding a damaged file."""
    code = str(getattr(e, "sqlite_errorname", "") or "")
    return any(code.startswith(c) for c in _DAMAGE_CODES) or any(w in str(e) for w in _DAMAGE_WORDS)


def damaged(path, e):
    """StoreDamaged naming the store, what SQLite said, and what to do."""
    what = str(e).strip().rstrip(".") or type(e).__name__
    return StoreDamaged(f"{path} is damaged (SQLite: {what}); nothing was written to it. Restore it from a copy, "
                        f"and see what is wrong with: mapstore info {path} --check")


def disk_full(path):
    """DiskFull naming the disk (mount point) that holds ``path`` and what is free on it now."""
    p = os.path.abspath(path or ".")
    while not os.path.exists(p):
        p = os.path.dirname(p)
    mount = p
    while not os.path.ismount(mount):
        mount = os.path.dirname(mount)
    free = shutil.disk_usage(mount).free
    return DiskFull(f"the disk mounted at {mount} (holding {path}) is full ({free / 1e6:.1f} MB free); nothing of "
                    f"this command was kept, the store is at its previous version. Free some space, or move the "
                    f"store to a larger disk, and run the command again")


def is_disk_full(e):
    """Whether an exception is the disk filling up (OSError ENOSPC, SQLite's SQLITE_FULL)."""
    if isinstance(e, OSError) and e.errno == errno.ENOSPC:
        return True
    return type(e).__name__ == "OperationalError" and "database or disk is full" in str(e)
