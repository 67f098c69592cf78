"""Whole-file writes that a killed process (or a full disk) cannot leave half done; a lock for the
computations that fill a cache; the error a bad data file raises."""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import threading
from pathlib import Path

log = logging.getLogger("sgf_jax.io")
_THREAD_LOCKS: dict[str, threading.Lock] = {}
_THREAD_LOCKS_GUARD = threading.Lock()


class DataFileError(ValueError):
    """A data file (a depth image, a pickle, a list, a YAML, a mesh) is missing, unreadable,
    corrupt or holds the wrong fields; the message names the file. Not a setting's fault, so
    callers that report bad settings let it through as it is."""


# the errors of a write that found no room: full disk, quota, a file-size limit (RLIMIT_FSIZE)
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def is_disk_full(err: BaseException) -> bool:
    return isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS


def unwritable_folder(path: str | os.PathLike) -> str | None:
    """Why ``path`` could not be made or written as a folder, checked without writing anything
    (a file in its place or above it, a folder without write permission), or None."""
    path = Path(os.path.abspath(path))
    there = path
    while not there.exists() and there != there.parent:
        there = there.parent
    if not there.is_dir():
        return f"{there} is a file, not a folder"
    if not os.access(there, os.W_OK | os.X_OK):
        return f"no permission to write in {there}"
    return None


def disk_full_reason(err: BaseException | str) -> str | None:
    """The OS's words for a write that found no room ('No space left on device', ...) when
    ``err`` is such an OSError or its message carries them (tensorstore's and array_record's
    errors are ValueError / RuntimeError texts); None otherwise."""
    if isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS:
        return os.strerror(err.errno)
    text = str(err)
    return next((os.strerror(e) for e in DISK_FULL_ERRNOS if os.strerror(e) in text), None)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", fsync: bool = True):
    """``with atomic_write(path, "wb") as f: ...``: ``f`` is a temporary file in ``path``'s folder,
    renamed to ``path`` once the block has written it all: readers see the old file or the new
    one, never part of it, and a write that fails (a full disk) leaves no partial file and the old
    one as it was. The OSError it raises then names ``path``, not the temporary file nor none (a
    write() error names no file). ``fsync``: the data reaches the disk before the rename, so a
    power cut too leaves the old file or the new one, at the cost of a disk flush a file
    (infer's per-frame files skip it: a killed process still leaves none partial)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if err.filename not in (None, str(tmp), tmp) or err.errno is None:
            raise
        raise OSError(err.errno, err.strerror, str(path)) from err  # errno picks the subclass
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str, fsync: bool = True) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and one rename
    (atomic_write)."""
    with atomic_write(path, "w", fsync) as f:
        f.write(text)


def savefig_atomic(fig, path: str | os.PathLike, fsync: bool = True, **kwargs) -> None:
    """``fig.savefig(path, **kwargs)`` through atomic_write (the format from the suffix); closes
    ``fig`` whether or not the write succeeds."""
    import matplotlib.pyplot as plt

    try:
        with atomic_write(path, "wb", fsync) as f:
            fig.savefig(f, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    finally:
        plt.close(fig)


@contextlib.contextmanager
def cache_lock(path: str | os.PathLike, what: str):
    """Hold ``path`` (a lock file, created if missing) exclusively while a cache entry is computed
    and written: the threads of this process and other processes (grain workers, the ranks of a
    node sharing one cache) wait, then find the entry written, so it is computed once. The caller
    looks the entry up again inside the block. ``what`` names the work in the log line a waiting
    process writes. Where the folder is read-only or the filesystem has no locks, nothing is
    locked (the cache files themselves are written atomically, so the worst case is repeated
    work)."""
    import fcntl

    path = Path(path)
    with _THREAD_LOCKS_GUARD:
        thread_lock = _THREAD_LOCKS.setdefault(str(path.resolve()), threading.Lock())
    with thread_lock:
        fd = None
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                log.info("waiting for another process: %s (lock %s)", what, path)
                fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as err:  # a read-only folder; ENOLCK / EOPNOTSUPP: no locks on this filesystem
            log.warning("%s: cannot lock (%s); %s is not locked", path, err, what)
        try:
            yield
        finally:
            if fd is not None:
                os.close(fd)  # releases the lock
