"""Folders beside the store that a stage replaces in step with its version (ingest's frame images).

SQLite commits the rows and the file system moves the folders; no single step does both. So a stage
that replaces a folder writes a journal beside the store before its first move and removes it after
its commit. A kill between the moves and the commit leaves the journal behind, and the next open of
the store reads it: if the version it names was committed, the old folder is thrown away; if not, the
folders are put back as they were, so the images always match the rows of the store's version.
"""

import hashlib
import json
import os
import shutil
import signal
import socket
import threading
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path, PurePath

from mapstore.errors import BadInput

PAUSE_ENV = "MAPSTORE_PAUSE_AT"


def pause_point(name):
    """For tests: with ``MAPSTORE_PAUSE_AT=NAME:FLAG`` in the environment, the process writes its pid to
    the file FLAG at the step NAME (unless FLAG exists) and waits there for a signal, so that a test
    interrupts a stage at a known step instead of racing it. Without the variable it does nothing."""
    want = os.environ.get(PAUSE_ENV, "")
    point, _, flag = want.partition(":")
    if point != name or not flag:
        return
    try:   # the first process to get there pauses; a task run again elsewhere (Dask) goes on
        with open(flag, "x") as f:
            f.write(str(os.getpid()))
    except FileExistsError:
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # started with SIGINT ignored (nohup, a shell's background job): Python then installs no handler, and
        # the test's Ctrl-C, the one signal it waits for, would never end the wait
        signal.signal(signal.SIGINT, signal.default_int_handler)
    while True:
        signal.pause()   # SIGINT's handler raises KeyboardInterrupt here, as in any step of the stage


def frames_root(store_path):
    """The folder beside the store that holds every file its rows may name: ``<store>_frames``."""
    p = Path(store_path)
    return p.with_name(f"{p.stem}_frames")


def inside(store_path, path):
    """Whether ``path`` (absolute, or relative to the store's folder) lies inside the store's frames folder
    once every link is followed: a stranger's store is data, and its rows may name no other file."""
    root = frames_root(store_path).resolve()
    p = Path(path) if Path(path).is_absolute() else Path(store_path).parent / path
    try:
        return p.resolve().is_relative_to(root) and p.resolve() != root
    except (OSError, RuntimeError):   # a link loop
        return False


def own_file(store_path, rel):
    """The absolute path of a file a row names (``rel``, relative to the store's folder), refused (BadInput)
    when it is absolute, climbs with ``..`` or leads out of the store's frames folder by a link."""
    parts = PurePath(str(rel).replace("\\", "/")).parts
    if PurePath(str(rel)).is_absolute() or ".." in parts or not inside(store_path, rel):
        raise BadInput(f"{Path(store_path).name} names the file {rel}, outside its own folder "
                       f"{frames_root(store_path).name}/: a store's rows may name only its own files. The store "
                       f"was edited or comes from elsewhere; do not trust its frames (ingest them again)")
    return Path(store_path).parent / rel


def _refuse_outside(store_path, what, paths):
    bad = [str(p) for p in paths if p and not inside(store_path, p)]
    if bad:
        raise BadInput(f"{what} names {bad[0]}, outside the store's folder {frames_root(store_path)}: it is not "
                       f"this store's; nothing was moved or removed. Remove {what} and run the command again")


@dataclass
class Swap:
    """``tmp`` (filled by the stage) becomes ``final``; what was at ``final`` waits at ``trash``."""

    tmp: str
    final: str
    trash: str
    had_final: bool = False


def journal_path(store_path):
    p = Path(store_path)
    return p.with_name(f".{p.name}.folders-journal.json")


def apply(store_path, version, created, swaps):
    """Write the journal, then move the folders. Called just before the stage's COMMIT."""
    for s in swaps:
        s.had_final = Path(s.final).exists()
    j = journal_path(store_path)
    tmp = j.with_suffix(".tmp")
    with open(tmp, "w") as f:
        json.dump(dict(version=version, created=created, swaps=[asdict(s) for s in swaps]), f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, j)   # the journal appears whole or not at all
    for s in swaps:
        if s.had_final:
            os.replace(s.final, s.trash)
        os.replace(s.tmp, s.final)


def finish(store_path, swaps):
    """After the COMMIT: the old folders go, then the journal."""
    for s in swaps:
        if Path(s.trash).exists():
            shutil.rmtree(s.trash, ignore_errors=True)
    journal_path(store_path).unlink(missing_ok=True)


def undo(store_path, swaps):
    """The version did not commit: put every folder back as it was, whatever step the moves reached."""
    for s in reversed(swaps):
        tmp, final, trash = Path(s.tmp), Path(s.final), Path(s.trash)
        moved_in = not tmp.exists() and (trash.exists() or not s.had_final)
        if moved_in and final.exists():
            shutil.rmtree(final)          # images the uncommitted version brought
        elif tmp.exists():
            shutil.rmtree(tmp)
        if trash.exists():
            os.replace(trash, final)
    journal_path(store_path).unlink(missing_ok=True)


def _host_tag(host=None):
    return hashlib.sha1((host or socket.gethostname()).encode()).hexdigest()[:8]


def _filling_marker(store_path, pid, tag=None, host=None):
    # one marker a thread: a batch's drives may fill their folders in threads of one process (update --engine
    # dask); and a host's tag after "@": workers in containers on a shared disk often have the same pids
    p = Path(store_path)
    tag = threading.get_ident() if tag is None else tag
    return p.with_name(f".{p.name}.filling-{pid}-{tag}@{_host_tag(host)}.json")


def _mark(marker, pid, folder, host=None):
    # the host too: a worker on another machine that shares the disk has pids this machine cannot judge
    marker.write_text(json.dumps(dict(pid=pid, host=host or socket.gethostname(), folder=str(folder))))


def owner():
    """This process, as :func:`filling`'s ``hand_over_to`` names a process: (host, pid)."""
    return socket.gethostname(), os.getpid()


@contextmanager
def filling(store_path, folder, hand_over_to=None):
    """A stage fills ``folder`` beside the store: a marker names it, so that if the process is killed the
    next open of the store removes the half-filled folder (:func:`recover`).

    ``hand_over_to``: the process, (host, pid) as :func:`owner` gives it, that will move the filled folder
    into the store (a Dask batch's writer). When the block ends without an error the folder is left for it,
    marked as that process's before this one's marker goes (:func:`release` once moved or thrown away), so
    that at no moment a kill of either leaves it unmarked. On an error it is removed."""
    marker = _filling_marker(store_path, os.getpid())
    try:
        # written inside the try: a Ctrl-C that lands while the marker is being written (the file exists,
        # its text not yet) or just after must still remove it
        _mark(marker, os.getpid(), folder)
        pause_point("filling")
        yield folder
        if hand_over_to is not None:
            host, pid = hand_over_to
            _mark(_handed_marker(store_path, pid, folder, host), pid, folder, host)
    except BaseException:
        if hand_over_to is not None:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        marker.unlink(missing_ok=True)


def _handed_marker(store_path, pid, folder, host=None):
    return _filling_marker(store_path, pid, "h" + hashlib.sha1(str(folder).encode()).hexdigest()[:12], host)


def release(store_path, folder, to=None):
    """The marker :func:`filling` left on ``folder`` for the process ``to`` ((host, pid); this one by default),
    removed: the folder was moved into the store, or thrown away."""
    host, pid = to or owner()
    _handed_marker(store_path, pid, folder, host).unlink(missing_ok=True)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def drop_handed(store_path):
    """The folders handed to this process (:func:`filling`) and never released, removed with their markers:
    a Dask batch's writer, at its end, throws away what a worker that died after staging a drive left."""
    p = Path(store_path)
    for marker in p.parent.glob(f".{p.name}.filling-{os.getpid()}-h*@{_host_tag()}.json"):
        try:
            folder = Path(json.loads(marker.read_text())["folder"])
        except (ValueError, KeyError, TypeError, OSError):
            folder = None
        if folder is not None:
            _refuse_outside(store_path, marker, [folder])
            shutil.rmtree(folder, ignore_errors=True)
        marker.unlink(missing_ok=True)


def _clear_abandoned(store_path):
    p = Path(store_path)
    for marker in p.parent.glob(f".{p.name}.filling-*.json"):
        try:
            data = json.loads(marker.read_text())
            pid, folder = int(data["pid"]), Path(data["folder"])
        except (ValueError, KeyError, TypeError, OSError):
            # a process killed while writing its marker: the name still says whose it was
            data, pid, folder = {}, _pid_in_name(marker), None
            if pid is None:
                continue
        # a marker of before the host tags names no host: this machine's, as it was then
        rest = marker.name.rsplit(".filling-", 1)[1][:-len(".json")]
        named = rest.rsplit("@", 1)[1] if "@" in rest else _host_tag()
        if data.get("host", socket.gethostname()) != socket.gethostname() or named != _host_tag():
            continue   # another machine's process: alive or not, this one cannot tell
        if pid != os.getpid() and not _alive(pid):
            if folder is not None:
                _refuse_outside(store_path, marker, [folder])
                shutil.rmtree(folder, ignore_errors=True)
            marker.unlink(missing_ok=True)


def _pid_in_name(marker):
    # .NAME.filling-PID-THREAD@HOST.json (before host tags: .NAME.filling-PID-THREAD.json)
    try:
        return int(marker.name.rsplit(".filling-", 1)[1].split("-", 1)[0])
    except (IndexError, ValueError):
        return None


def recover(store_path, committed):
    """On open: finish or undo a swap a killed stage left half done. ``committed(version, created)`` says
    whether that version is in the store. Returns 'finished', 'undone' or None (nothing to do)."""
    j = journal_path(store_path)
    done = None
    if j.exists():
        try:
            data = json.loads(j.read_text())
            swaps = [Swap(**s) for s in data["swaps"]]
        except (ValueError, KeyError, TypeError):
            data = None   # written by os.replace, so never half a journal; unreadable means not ours
            j.unlink()
        if data is not None:
            _refuse_outside(store_path, j, [p for s in swaps for p in (s.tmp, s.final, s.trash)])
            done = "finished" if committed(data["version"], data["created"]) else "undone"
            (finish if done == "finished" else undo)(store_path, swaps)
    _clear_abandoned(store_path)
    return done
