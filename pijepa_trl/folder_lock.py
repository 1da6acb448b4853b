"""One command at a time per output folder.

Two commands writing one folder at once (the same command started in two
terminals, or a job array given one ``--out``) both pass the reuse check of
:func:`~pijepa_trl.configuration.check_reuse` before either has written its
``config.json``: each then trains, encodes or evaluates into the other's files,
and the folder ends with one's config over the other's checkpoints, and logs
holding both. The ``pijepa`` console script therefore holds an exclusive lock
on its output folder from before its argument checks to its exit; a second
command on that folder stops at once with :class:`FolderInUse` (exit 2). It
also holds a shared lock on the folders it reads (``--data``, ``--features``,
the trainings ``evaluate`` scores, the runs ``pool`` pools): readers share
them, but a folder being written cannot be read, and one being read cannot be
written (:func:`input_lock`). The example scripts that read a finished run and
write into it hold its lock the same way (:func:`hold_for_script`).

Why ``flock`` on the folder itself and not a lock-file library (``filelock``):
a lock file would be written into the folder, so a command refused for a bad
argument would still have changed a folder it must leave as it was, and a
lock file deleted on release lets two commands hold "the" lock (one on the
old file, one on a new one). The folder's own lock writes nothing and, being
the kernel's, dies with its process, so a killed command leaves none behind.
Where ``flock`` is missing (Windows), commands run unlocked, as before; where a
file system refuses it (some network ones), they do too, with a warning.

A command whose output is one file (``train-encoder --out enc.pt``, which also keeps
``enc.pt.resume`` while it trains) cannot lock that file: it is written by an atomic
replace, which swaps the inode a lock would sit on. Nor its folder: two such commands
writing two files of one folder (a seed sweep) must run side by side. It holds
:func:`file_lock` instead, on ``enc.pt.lock``: made for the lock and removed, while
still held, at the end. A lock file removed while another command had it open leaves
that command holding the lock of a file no longer there, so the lock counts only once
the path still names the file locked (checked after locking, retried otherwise). A
killed command's lock file stays, unlocked; the next command takes it over.
"""

from __future__ import annotations

import argparse
import errno
import os
import warnings
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None


class FolderInUse(FileExistsError):
    """Another command holds the folder's lock."""


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its ancestors that do not exist yet, deepest first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def _lock(folder: Path, *, shared: bool = False, name: str = "out") -> int | None:
    """An fd holding ``folder``'s exclusive (or shared) lock (None: locks unavailable here)."""
    if fcntl is None:
        return None
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # unreadable: the command's own checks say so, in their words
        return None
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            if shared:
                raise FolderInUse(
                    f"{name}: {folder} is being written by another pijepa command; wait for "
                    "that one to end"
                ) from None
            raise FolderInUse(
                f"{name}: {folder} is in use by another pijepa command; wait for that one "
                "to end, or give another output folder"
            ) from None
        warnings.warn(f"{folder}: cannot lock it ({e.strerror}); running unlocked", stacklevel=3)
        return None
    return fd


@contextmanager
def folder_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold ``folder``'s lock for the ``with`` block (the folder is created for it).

    Raises:
        FolderInUse: another process holds it.
        FileExistsError: ``folder`` is a file.
        ValueError: it cannot be created.

    A folder made here that is still empty when the block ends is removed again,
    with the parents made for it: a command refused for a bad argument leaves no
    output folder behind.

    Example:
        >>> import tempfile
        >>> with folder_lock(Path(tempfile.mkdtemp()) / "run") as run:
        ...     run.is_dir()
        True
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FileExistsError(f"out: expected a folder, found the file {str(folder)!r}")
    created = _missing_folders(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # an unwritable parent, a read-only file system
        raise ValueError(
            f"out: expected a writable folder, found {str(folder)!r} ({e.strerror or e})"
        ) from None
    try:
        fd = _lock(folder)
    except FolderInUse:
        _remove_empty(created)
        raise
    try:
        yield folder
    finally:
        _remove_empty(created)  # while still held
        if fd is not None:
            os.close(fd)  # releases the lock


@contextmanager
def input_lock(folder: str | os.PathLike, name: str) -> Iterator[None]:
    """Hold a shared lock on the input folder ``folder`` (argument ``name``) for the block.

    Raises :class:`FolderInUse` when a command writes it (holds its exclusive lock).
    A missing folder, or a file, is not locked: the command's own checks report it.
    """
    fd = _lock(Path(folder), shared=True, name=name) if Path(folder).is_dir() else None
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)


#: Appended to an output file's name for :func:`file_lock`'s lock file.
LOCK_SUFFIX = ".lock"


@contextmanager
def file_lock(out: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of the output file ``out`` for the block, in ``OUT.lock`` (see the
    module's docstring); ``out``'s folder must exist, or nothing is locked (the command's
    own checks say that it is missing).

    Raises:
        FolderInUse: another command writes ``out``.
    """
    path = Path(out).with_name(Path(out).name + LOCK_SUFFIX)
    fd = _locked_file(path) if fcntl is not None and path.parent.is_dir() else None
    try:
        yield
    finally:
        if fd is not None:
            path.unlink(missing_ok=True)  # before the release: no one else holds it yet
            os.close(fd)


def _locked_file(path: Path) -> int | None:
    """An fd holding the exclusive lock of the lock file ``path`` (made if missing)."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # an unwritable folder: the command's own write says so
            warnings.warn(f"{path}: cannot make it ({e.strerror}); running unlocked", stacklevel=4)
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise FolderInUse(
                    f"out: {path.with_suffix('')} is being written by another pijepa command "
                    f"(it holds {path}); wait for that one to end, or give another --out"
                ) from None
            path.unlink(missing_ok=True)  # no command can lock it here: none holds it
            warnings.warn(f"{path}: cannot lock it ({e.strerror}); running unlocked", stacklevel=4)
            return None
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                return fd
        except FileNotFoundError:  # removed by its holder between our open and our lock
            pass
        os.close(fd)  # a file no longer at the path: lock the one there now


def hold_for_script(parser: argparse.ArgumentParser, folder: str | os.PathLike, held: ExitStack):
    """For the example scripts, which read a finished run and write into it (tuning stores,
    ceilings): hold the run folder's lock in ``held``; a folder in use is ``parser.error``
    (one line, exit 2), so a main job still running is neither read nor written."""
    try:
        held.enter_context(folder_lock(folder))
    except (FileExistsError, ValueError) as e:  # FolderInUse is a FileExistsError
        parser.error(str(e))


def _remove_empty(created: list[Path]) -> None:
    for made in created:
        if made.is_dir() and not any(made.iterdir()):
            made.rmdir()


__all__ = ["FolderInUse", "file_lock", "folder_lock", "hold_for_script", "input_lock"]
