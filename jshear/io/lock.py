"""One writer per sweep file: a lock that the operating system releases when its holder
dies, taken before a sweep writes or removes anything of its file (`acquire`).

The lock is on the file `<out>.lock` beside the sweep file (`flock`; on Windows, where
there is no fcntl, `msvcrt.locking` of one byte far past the record, since a locked range
can't be read by another process); its holder writes its pid, host and command into it,
so that a second writer is refused at once with an error that names them (`SweepLocked`).
A process killed with SIGKILL leaves the lock file behind, but not the lock: the next run
takes it. A writer that finishes removes the file while it still holds the lock; a
process that opened the same file just before finds it gone (or replaced) once it gets
the lock, and opens it again. (Windows removes no file that is open: there the holder
closes the file first, and a file another process opened in the meantime stays, with its
lock.)

Within one process the lock is re-entrant for the thread that holds it (a driver merges
into the file it holds) and refused to any other thread. Where the file system doesn't
support locks (some NFS mounts: ENOLCK, EOPNOTSUPP), the sweep goes on unlocked with a
RuntimeWarning saying so; so does a platform with neither fcntl nor msvcrt.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import threading
import time
import warnings

from jshear.io import commits

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None
try:
    import msvcrt
except ImportError:
    msvcrt = None

LOCK_SUFFIX = ".lock"
# flock's errors where the file system has no (working) locks: go on unlocked.
UNSUPPORTED = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS)
# msvcrt.locking's errors where another process holds the range.
_HELD_ELSEWHERE = (errno.EACCES, errno.EDEADLK)
# Where msvcrt.locking locks: past any record, which stays readable to a refused process.
_MSVCRT_OFFSET = 1 << 30


class SweepLocked(RuntimeError):
    """Another process (or thread) writes this sweep file: it holds the file's lock.

    Attributes:
      path: the sweep file.
      lock_path: its lock file (`<path>.lock`).
      holder: what the holder wrote into the lock file ({"pid", "host", "since",
        "command"}), or None where it couldn't be read.
    """

    def __init__(self, message: str, path: str, lock_path: str, holder: dict | None):
        super().__init__(message)
        self.path, self.lock_path, self.holder = path, lock_path, holder

    def __reduce__(self):  # from a worker process to its driver
        return type(self), (str(self.args[0]), self.path, self.lock_path, self.holder)


class Lock:
    """A held lock on a sweep file; `release()` it (the last release of a re-entrant
    hold removes the lock file). `fd` is None where the file system has no locks."""

    def __init__(self, path: str, lock_path: str, fd: int | None, holder: dict):
        self.path, self.lock_path, self.fd, self.holder = path, lock_path, fd, holder
        self.pid, self.thread, self.depth = os.getpid(), threading.get_ident(), 1

    def release(self) -> None:
        with _registry:
            self.depth -= 1
            if self.depth > 0 or self.pid != os.getpid():
                return
            _held.pop(self.lock_path, None)
            if self.fd is not None and fcntl is None:  # Windows removes no open file
                os.close(self.fd)
                self.fd = None
            try:  # remove it while holding it: see the module's docstring
                if self.fd is None or _same_file(self.fd, self.lock_path):
                    os.remove(self.lock_path)
            except OSError:
                pass
            if self.fd is not None:
                os.close(self.fd)
                self.fd = None


_registry = threading.Lock()
_held: dict[str, Lock] = {}  # this process's locks, by lock file


def lock_path_of(path: str) -> str:
    """`<path>.lock`, in its folder as the folder's real path names it (one key for a
    folder reached through a link)."""
    folder = os.path.realpath(os.path.dirname(os.path.abspath(path)))
    return os.path.join(folder, os.path.basename(path) + LOCK_SUFFIX)


def acquire(path: str) -> Lock:
    """Take the lock of the sweep file `path`, or refuse at once.

    Raises:
      SweepLocked: another process or thread holds it (naming its pid, host and command).
      WriteError: the lock file can't be made (naming it and the cause).
    """
    path = os.fspath(path)
    lock_path = lock_path_of(path)
    with _registry:
        held = _held.get(lock_path)
        if held is not None and held.pid == os.getpid():  # (not a parent's, after a fork)
            if held.thread != threading.get_ident():
                raise _locked(path, lock_path, held.holder, "another thread of")
            held.depth += 1
            return held
        while True:
            try:
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | _O_FLAGS, 0o644)
            except OSError as err:
                raise commits.write_error(f"making the lock file {lock_path!r} of {path!r} failed: "
                                          f"{commits.describe(err)}", err, lock_path) from err
            try:
                _lock(fd)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise _locked(path, lock_path, holder, "another process:") from None
            except OSError as err:
                os.close(fd)
                if err.errno not in UNSUPPORTED:
                    raise commits.write_error(f"locking {lock_path!r} failed: "
                                              f"{commits.describe(err)}", err, lock_path) from err
                warnings.warn(
                    f"the file system of {path!r} doesn't support file locks "
                    f"({commits.describe(err)}): nothing stops a second process from writing "
                    f"this sweep file at the same time, which would corrupt it. Run one job "
                    f"per out, or put out on a local file system (or one with working locks)",
                    RuntimeWarning, stacklevel=4)
                lock = Lock(path, lock_path, None, _holder_record())
                break
            if _same_file(fd, lock_path):
                lock = Lock(path, lock_path, fd, _write_holder(fd))
                break
            os.close(fd)  # its last holder removed it as we opened it: open the new one
        _held[lock_path] = lock
        return lock


@contextlib.contextmanager
def hold(path: str):
    """`acquire` the lock of `path` for the block."""
    held = acquire(path)
    try:
        yield held
    finally:
        held.release()


# Not inherited by a child process (os.open's fds aren't on Windows); binary on Windows.
_O_FLAGS = getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)


def _lock(fd: int) -> None:
    """Lock the open file `fd` at once.

    Raises:
      BlockingIOError: another process holds it.
      OSError: it can't be locked (ENOSYS: this platform has no file locks).
    """
    if fcntl is not None:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    if msvcrt is None:
        raise OSError(errno.ENOSYS, "this platform has neither fcntl nor msvcrt file locks")
    os.lseek(fd, _MSVCRT_OFFSET, os.SEEK_SET)
    try:
        msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
    except OSError as err:
        if err.errno in _HELD_ELSEWHERE:
            raise BlockingIOError(err.errno, err.strerror) from None
        raise


def _same_file(fd: int, path: str) -> bool:
    """Whether the open file `fd` is the file at `path` (not one removed or replaced)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (own.st_dev, own.st_ino) == (st.st_dev, st.st_ino)


def _holder_record() -> dict:
    return dict(pid=os.getpid(), host=socket.gethostname(),
                since=time.strftime("%Y-%m-%d %H:%M:%S"),
                command=" ".join([os.path.basename(sys.executable)] + sys.argv)[:300])


def _write_holder(fd: int) -> dict:
    record = _holder_record()
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)  # (no os.pwrite on Windows)
    os.write(fd, json.dumps(record).encode() + b"\n")
    return record


def _read_holder(fd: int) -> dict | None:
    """What the holder wrote, waiting a moment for a holder that just took the lock."""
    for _ in range(20):
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            return json.loads(os.read(fd, 4096).decode())
        except (OSError, ValueError):
            time.sleep(0.01)
    return None


def _locked(path: str, lock_path: str, holder: dict | None, who: str) -> SweepLocked:
    if holder is None:
        by = f"{who} (its pid and host could not be read from the lock)"
    else:
        here = "" if holder.get("host") == socket.gethostname() else ", not this one"
        by = (f"{who} pid {holder.get('pid')} on host {holder.get('host')}{here}, since "
              f"{holder.get('since')} ({holder.get('command')})")
    return SweepLocked(
        f"the sweep file {path!r} is being written by {by}, which holds its lock "
        f"{lock_path!r}. One process writes a sweep file at a time: wait for that one to "
        f"finish (the same call then resumes or loads its file), stop it, or choose "
        f"another out. A process that died holds no lock.", path, lock_path, holder)
