"""One writer per sweep file: a second process is refused at once, naming the first,
before it touches anything; a lock left by a killed process blocks nothing; the lock's
own rules (re-entrant for its thread, the inode check, file systems without locks)."""

import errno
import fcntl
import os
import pickle
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import jshear
from jshear import cli
from jshear.io import commits
from jshear.io import lock

KW = dict(delta=[0.1, 0.5], seeds=2, L=16, steps=200, burn_in=20, n_blocks=4, progress=False)


def _child(tmp_path, body: str) -> subprocess.Popen:
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(body))
    return subprocess.Popen([sys.executable, os.fspath(script)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(path, proc, timeout=120):
    end = time.time() + timeout
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise AssertionError(f"the child ended early: {proc.communicate()[1]}")
        if time.time() > end:
            raise AssertionError("the child did not get there")
        time.sleep(0.02)


@pytest.mark.heavy
def test_a_held_file_is_refused_at_once_and_nothing_is_touched(tmp_path, capsys):
    """Another process holds the sweep file's lock: a sweep into it is refused at once,
    naming the file, the holder's pid and host, before it reads or removes anything
    (not even overwrite=True touches the file or its commit folder); so are the command
    line and a merge into it. Killed, the holder leaves its lock file but no lock.
    (Two real sweeps into one out, the holder SIGKILLed and resumed bit for bit:
    test_crash_safety's random kills.)"""
    out, ready = tmp_path / "same.h5", tmp_path / "ready"
    out.write_text("not a sweep file")  # read by an unlocked sweep: a ValueError
    folder = tmp_path / "same.h5.commits"
    folder.mkdir()
    (folder / "state-000001.h5.tmp").write_text("a write in flight")
    holder = _child(tmp_path, f"""
        import time
        from jshear.io import lock
        lock.acquire({os.fspath(out)!r})
        open({os.fspath(ready)!r}, "w").close()
        time.sleep(600)
    """)
    try:
        _wait_for(ready, holder)
        t0 = time.perf_counter()
        with pytest.raises(jshear.io.SweepLocked) as caught:
            jshear.sweep("meso", out=out, overwrite=True, **KW)
        assert time.perf_counter() - t0 < 5  # at once, not after a wait
        text = str(caught.value)
        assert repr(os.fspath(out)) in text and f"pid {holder.pid}" in text
        assert f"host {socket.gethostname()}" in text and "another process" in text
        assert caught.value.holder["pid"] == holder.pid
        assert out.read_text() == "not a sweep file"
        assert os.listdir(folder) == ["state-000001.h5.tmp"]
        rc = cli.main(["sweep", "meso", "--out", os.fspath(out), "--no-progress", "--delta",
                       "0.1", "--seeds", "1", "--L", "8", "--steps", "20", "--burn-in", "0",
                       "--n-blocks", "2"])
        err = capsys.readouterr().err
        assert rc == 2 and f"pid {holder.pid}" in err and "Traceback" not in err
        with pytest.raises(jshear.io.SweepLocked, match=f"pid {holder.pid}"):
            jshear.merge([tmp_path / "part.h5"], out, overwrite=True)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert os.path.exists(f"{out}.lock")  # left by the kill, with no lock held
    lock.acquire(os.fspath(out)).release()
    assert not os.path.exists(f"{out}.lock")


# -- the lock's rules ------------------------------------------------------------------
def test_release_removes_the_lock_file_and_a_stale_one_is_taken(tmp_path):
    path = os.fspath(tmp_path / "s.h5")
    with open(path + ".lock", "w") as f:
        f.write('{"pid": 999999, "host": "gone"}')  # left by a killed process
    held = lock.acquire(path)
    with open(path + ".lock") as f:
        assert f'"pid": {os.getpid()}' in f.read()
    held.release()
    assert not os.path.exists(path + ".lock")


def test_reentrant_for_its_thread_refused_to_another(tmp_path):
    path = os.fspath(tmp_path / "s.h5")
    outer = lock.acquire(path)
    inner = lock.acquire(path)  # the workers' driver merging into the out it holds
    assert inner is outer
    caught = []

    def other():
        try:
            lock.acquire(path)
        except lock.SweepLocked as err:
            caught.append(err)
    thread = threading.Thread(target=other)
    thread.start()
    thread.join()
    assert caught and "another thread of pid" in str(caught[0])
    inner.release()
    assert os.path.exists(path + ".lock")  # still held by the outer hold
    outer.release()
    assert not os.path.exists(path + ".lock")


def test_a_lock_file_removed_while_it_was_opened_is_opened_again(tmp_path, monkeypatch):
    """The race of unlink-after-unlock: the file opened is removed by its holder (and
    made anew by a third process) before the flock; the lock taken is the file now at
    the path, never the removed one."""
    path = os.fspath(tmp_path / "s.h5")
    real_open, opened = os.open, []

    def racing_open(name, *args, **kwargs):
        fd = real_open(name, *args, **kwargs)
        if name.endswith(".lock") and not opened:
            os.remove(name)
            open(name, "w").close()
        opened.append(fd)
        return fd
    monkeypatch.setattr(os, "open", racing_open)
    held = lock.acquire(path)
    monkeypatch.undo()
    assert len(opened) == 2
    assert os.fstat(held.fd).st_ino == os.stat(path + ".lock").st_ino
    held.release()


@pytest.mark.parametrize("code", [errno.ENOLCK, errno.EOPNOTSUPP])
def test_a_file_system_without_locks_warns_and_goes_on(tmp_path, monkeypatch, code):
    def no_locks(fd, op):
        raise OSError(code, os.strerror(code))
    monkeypatch.setattr(fcntl, "flock", no_locks)
    path = os.fspath(tmp_path / "nfs.h5")
    with pytest.warns(RuntimeWarning, match=r"doesn't support file locks.*one job per out"):
        held = lock.acquire(path)
    assert held.fd is None
    held.release()
    assert not os.path.exists(path + ".lock")


def test_sweep_locked_pickles(tmp_path):
    err = lock.SweepLocked("held", "/a.h5", "/a.h5.lock", {"pid": 1, "host": "h"})
    back = pickle.loads(pickle.dumps(err))  # from a worker to its driver
    assert str(back) == "held" and back.holder == {"pid": 1, "host": "h"}
    assert isinstance(back, RuntimeError) and back.path == "/a.h5"


def test_a_lock_that_fails_otherwise_is_a_write_error(tmp_path, monkeypatch):
    def broken(fd, op):
        raise OSError(errno.EIO, os.strerror(errno.EIO))
    monkeypatch.setattr(fcntl, "flock", broken)
    with pytest.raises(commits.WriteError, match=r"locking .*s\.h5\.lock.* \(EIO\)"):
        lock.acquire(os.fspath(tmp_path / "s.h5"))


# -- without fcntl (Windows) -----------------------------------------------------------
# Run first in a child process: fcntl made unimportable, and MSVCRT, a stand-in for
# Windows's msvcrt.locking made of POSIX record locks, which like Windows's lock a byte
# range of the file from its current position. (It is set as the lock module's msvcrt,
# not imported as msvcrt: the standard library would take this for Windows.)
NO_FCNTL = """
    import errno, fcntl as _fcntl, os, sys, types

    def locking(fd, mode, nbytes):
        op = _fcntl.LOCK_UN if mode == 0 else _fcntl.LOCK_EX | _fcntl.LOCK_NB
        try:
            _fcntl.lockf(fd, op, nbytes, os.lseek(fd, 0, os.SEEK_CUR))
        except BlockingIOError:
            raise OSError(errno.EACCES, os.strerror(errno.EACCES)) from None
    MSVCRT = types.SimpleNamespace(locking=locking, LK_UNLCK=0, LK_NBLCK=2)
    sys.modules["fcntl"] = None
"""


def _run_without_fcntl(tmp_path, body: str, name: str = "child.py", wait: bool = True):
    script = tmp_path / name
    script.write_text(textwrap.dedent(NO_FCNTL) + textwrap.dedent(body))
    proc = subprocess.Popen([sys.executable, os.fspath(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    if not wait:
        return proc
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return out


def test_without_fcntl_jshear_imports_and_goes_on_unlocked(tmp_path):
    """Neither fcntl nor msvcrt: jshear imports, and a lock is taken and released with a
    RuntimeWarning that nothing stops a second writer."""
    out = _run_without_fcntl(tmp_path, """
        import warnings
        import jshear
        from jshear.io import lock
        assert lock.fcntl is None and lock.msvcrt is None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            held = lock.acquire("s.h5")
        assert held.fd is None, held.fd
        assert any(w.category is RuntimeWarning and "doesn't support file locks"
                   in str(w.message) for w in caught), [str(w.message) for w in caught]
        held.release()
        assert not os.path.exists("s.h5.lock")
        print("unlocked ok")
    """)
    assert "unlocked ok" in out


@pytest.mark.heavy  # three child processes, each importing jshear
def test_the_msvcrt_path_refuses_a_second_holder_and_not_after_it_died(tmp_path):
    """Without fcntl, through msvcrt.locking: a second process is refused, naming the
    holder read from the lock file (the record lies before the locked byte); the holder
    killed, the next one takes the lock, and its release removes the lock file."""
    holder = _run_without_fcntl(tmp_path, """
        import time
        from jshear.io import lock
        lock.msvcrt = MSVCRT
        held = lock.acquire("s.h5")
        assert held.fd is not None
        open("ready", "w").close()
        time.sleep(600)
    """, name="holder.py", wait=False)
    try:
        _wait_for(tmp_path / "ready", holder)
        out = _run_without_fcntl(tmp_path, """
            from jshear.io import lock
            lock.msvcrt = MSVCRT
            try:
                lock.acquire("s.h5")
            except lock.SweepLocked as err:
                print("refused", err.holder["pid"], str(err))
        """)
        assert out.startswith(f"refused {holder.pid} ") and f"pid {holder.pid}" in out
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    out = _run_without_fcntl(tmp_path, """
        from jshear.io import lock
        lock.msvcrt = MSVCRT
        held = lock.acquire("s.h5")
        assert held.fd is not None and lock.acquire("s.h5") is held  # re-entrant
        held.release()
        held.release()
        print("taken", os.path.exists("s.h5.lock"))
    """)
    assert out.strip() == "taken False"
