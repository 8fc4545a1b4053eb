"""Files that a kill can't tear: each written whole under a temporary name, flushed to
disk, then renamed into place (`write_file`).

A sweep file is never written in place while the sweep runs (`jshear.io`): every commit
is a new file, and a rename is its one step that changes what is committed. A process
killed (or a machine losing power) at any instant leaves either the file as it was
before the rename or the new file whole: a file torn inside an HDF5 write only ever has
a temporary name, which the next run removes. On a file system that honours fsync, what
a rename committed survives a power cut too.

Every step of a write passes a named point (`point`): a test hook (`fault_hook`) can stop
or kill the process there, or fail the write as a full disk would.
"""

from __future__ import annotations

import contextlib
import errno
import os
from typing import Callable

import h5py
import numpy as np

# The suffix of a file being written; a file of this name is never committed.
TEMP_SUFFIX = ".tmp"

# Test hook: called with the name of every point of a write, before its step.
_hook: Callable[[str], None] | None = None


@contextlib.contextmanager
def fault_hook(hook: Callable[[str], None] | None):
    """Call `hook(point name)` at every point of every write inside the block (tests:
    a hook that kills the process, or raises an OSError as a full disk would)."""
    global _hook
    before, _hook = _hook, hook
    try:
        yield
    finally:
        _hook = before


def point(name: str) -> None:
    """A named point of a write (a no-op but under `fault_hook`)."""
    if _hook is not None:
        _hook(name)


class WriteError(OSError):
    """A sweep's file could not be written (full disk, quota, I/O error, read-only
    folder). The message names the file and what failed; what was committed before is
    kept."""

    def __str__(self):
        return str(self.args[0])


def write_error(message: str, cause: OSError, path: str) -> WriteError:
    """A WriteError of `message`, with the cause's errno and the file's name."""
    error = WriteError(message)
    error.errno, error.filename = cause.errno, path
    return error


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: str) -> None:
    # A rename is durable once the folder's entry is on disk; not every file system
    # lets a folder be fsynced (then the rename is as durable as that system makes it).
    try:
        _fsync(folder)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.EBADF, errno.EACCES, errno.EPERM):
            raise


def describe(err: BaseException) -> str:
    """An OSError as 'No space left on device (ENOSPC)'."""
    if isinstance(err, OSError) and err.errno:
        return f"{os.strerror(err.errno)} ({errno.errorcode.get(err.errno, err.errno)})"
    return str(err)


def write_file(path: str, fill: Callable[[h5py.File], None], *, durable: bool = True,
               what: str = "file") -> None:
    """Write the HDF5 file `path` whole or not at all: `fill(file)` writes its content
    under the temporary name `path + TEMP_SUFFIX`, which is flushed to disk (`durable`)
    and renamed to `path` (replacing a file there).

    Raises:
      WriteError: any step failed (naming `what`, the file and the cause); `path` is as
        it was, and the temporary file is removed.
    """
    name = os.path.basename(path)
    temp = path + TEMP_SUFFIX
    try:
        point(f"{name}: create")
        with h5py.File(temp, "w", libver=("v110", "latest")) as f:
            fill(f)
            point(f"{name}: close")
        if durable:
            point(f"{name}: fsync")
            _fsync(temp)
        point(f"{name}: rename")
        os.replace(temp, path)
        if durable:
            point(f"{name}: fsync folder")
            _fsync_folder(os.path.dirname(os.path.abspath(path)))
    except BaseException as err:  # the temporary file goes; what was committed stays
        with contextlib.suppress(OSError):
            os.remove(temp)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise write_error(f"writing {what} {path!r} failed: {describe(err)}", err,
                              path) from err
        raise


def dataset(f: h5py.Group, name: str, data=None, **kwargs) -> h5py.Dataset:
    """`f.create_dataset(name, data=..., ...)` as a named point of a write."""
    point(f"{os.path.basename(f.file.filename).removesuffix(TEMP_SUFFIX)}: write {name}")
    return f.create_dataset(name, data=None if data is None else np.asarray(data), **kwargs)


def remove(path: str) -> None:
    """Remove a file that is no longer committed (a missing one is fine)."""
    point(f"{os.path.basename(path)}: remove")
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)
