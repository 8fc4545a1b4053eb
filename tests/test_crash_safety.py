"""Crash safety of sweep files: a kill at every point of a commit, random kills of a
running sweep, a graceful stop on SIGTERM / SIGINT, and writes that fail (full disk)."""

import copy
import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from helpers import assert_same_result

import jshear
from jshear.io import commits
from jshear import io as jio

KW = dict(delta=[0.05, 0.3, 0.7], seeds=3, L=24, steps=1200, burn_in=150, n_blocks=8,
          series=("stress", "n_sb"), progress=False)
W = 2  # warm-up chunks of KW: commits 0 (initial state), 1-2 (warm-up), 3-10 (chunks)


@pytest.fixture(scope="module")
def full():
    return jshear.sweep("meso", out=None, **KW)


# The forked children only write files (numpy and h5py): no jax runs in them.
FORK_OK = pytest.mark.filterwarnings("ignore:os.fork\\(\\) was called:RuntimeWarning")


class _Stop(BaseException):
    pass


MESO = ("meso", KW)


def _before(tmp_path, monkeypatch, method: str, nth: int = 1, sweep=MESO):
    """The sweep file just before the `nth` call of `SweepStore.<method>` (its files in
    tmp_path/"before"), and that call: (program, args)."""
    real = getattr(jio.SweepStore, method)
    seen = []

    def stop(self, *args):
        seen.append((self.program, copy.deepcopy(args)))
        if len(seen) == nth:
            raise _Stop
        return real(self, *args)
    monkeypatch.setattr(jio.SweepStore, method, stop)
    folder = tmp_path / "before"
    folder.mkdir()
    with pytest.raises(_Stop):
        jshear.sweep(sweep[0], out=folder / "sweep.h5", **sweep[1])
    monkeypatch.undo()
    return folder, seen[-1]


def _points(folder, tmp_path, program, method, args) -> list:
    """The named points of that call, in order (run on a copy)."""
    names = []
    trial = tmp_path / "trial"
    shutil.copytree(folder, trial)
    with jio.SweepStore.open(os.fspath(trial / "sweep.h5"), program) as store, \
            commits.fault_hook(names.append):
        getattr(store, method)(*copy.deepcopy(args))
    return names


def _killed_at(i: int, folder, program, method, args) -> int:
    """Run the call in a forked child (it only writes files: no jax runs there) that
    SIGKILLs itself at point i; the child's exit status."""
    pid = os.fork()
    if pid == 0:  # the child
        try:
            count = [0]

            def kill(name):
                if count[0] == i:
                    os.kill(os.getpid(), signal.SIGKILL)
                count[0] += 1
            store = jio.SweepStore.open(os.fspath(folder / "sweep.h5"), program)
            with commits.fault_hook(kill):
                getattr(store, method)(*args)
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    return status


def _kill_everywhere(full, tmp_path, monkeypatch, method, nth, done_before, sweep=MESO):
    folder, (program, args) = _before(tmp_path, monkeypatch, method, nth, sweep)
    names = _points(folder, tmp_path, program, method, args)
    assert len(names) >= 8 and len(set(names)) == len(names), names
    print(f"{method}: {len(names)} points: {names}")
    inits = []
    real_init = jio.SweepStore.commit_init
    for i, name in enumerate(names):
        here = tmp_path / f"kill-{i}"
        shutil.copytree(folder, here)
        status = _killed_at(i, here, program, method, args)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, name
        path = here / "sweep.h5"
        left = jshear.load(path)  # readable after a kill anywhere
        assert left.chunks_done in (done_before, done_before + 1), name
        monkeypatch.setattr(jio.SweepStore, "commit_init",
                            lambda self, *a, **k: inits.append(name) or real_init(self, *a, **k))
        assert_same_result(full, jshear.sweep(sweep[0], out=path, **sweep[1]))
        monkeypatch.undo()
        assert not os.path.exists(f"{path}.commits"), name
    return names, inits


@pytest.mark.heavy
@FORK_OK
def test_sigkill_at_every_point_of_a_chunk_commit(full, tmp_path, monkeypatch):
    """The commit of recorded chunk 2 (commit 4): a SIGKILL before each of its steps
    (each dataset written, the attributes, each close, fsync, rename and removal)
    leaves a readable file that resumes from the chunk before or after, and the
    finished result is the uninterrupted one, bit for bit."""
    names, inits = _kill_everywhere(full, tmp_path, monkeypatch, "commit_chunk", 2, 1)
    assert any("write series/stress" in n for n in names)
    assert any("state-000004.h5: rename" in n for n in names)
    assert any("state-000003.h5: remove" in n for n in names)
    assert not inits  # never from zero


@FORK_OK
def test_sigkill_at_every_point_of_the_final_write(full, tmp_path, monkeypatch):
    """The last step, `out` written anew as one file over the commits: a SIGKILL at any
    of its points loses nothing."""
    names, inits = _kill_everywhere(full, tmp_path, monkeypatch, "finish", 1, 8)
    assert any(n == "sweep.h5: rename" for n in names)
    assert not inits


@pytest.mark.heavy
@FORK_OK
@pytest.mark.parametrize("method, nth, done", [("commit_init", 1, 0), ("commit_warmup", 1, 0)])
def test_sigkill_at_every_point_of_the_first_commits(full, tmp_path, monkeypatch, method,
                                                     nth, done):
    _kill_everywhere(full, tmp_path, monkeypatch, method, nth, done)


@pytest.mark.heavy
@FORK_OK
@pytest.mark.parametrize("method, nth, done", [
    ("commit_chunk", 2, 1), pytest.param("commit_init", 1, 0, marks=pytest.mark.slow),
    pytest.param("finish", 1, 3, marks=pytest.mark.slow)])
def test_sigkill_at_every_point_of_a_dem_commit(dem_small_file, tmp_path, monkeypatch, method,
                                                nth, done):
    """The DEM's commits also hold frames (and, the initial one, the packings): every
    killed copy resumes to the uninterrupted frames too (`assert_same_result`)."""
    from conftest import DEM_SMALL
    kw = dict(DEM_SMALL, vw=[0.1, 1.0], seeds=2, frames=True, packings=dem_small_file,
              duration=0.6)
    full = jshear.sweep("dem", **kw)
    names, inits = _kill_everywhere(full, tmp_path, monkeypatch, method, nth, done, ("dem", kw))
    assert any("write frames/pos" in n for n in names) or method == "finish"
    assert "pos" in full.frames and full.frames["time"].shape == (1 + full.chunks_done,)
    assert not inits or method == "commit_init"


# -- writes that fail ------------------------------------------------------------------
@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS])
def test_a_failed_write_stops_with_the_file_named_and_resumes(full, tmp_path, code):
    path = tmp_path / "full.h5"
    where = "commit-000005.h5: write series/stress"

    def fail(name):
        if name == where:
            raise OSError(code, os.strerror(code))
    with commits.fault_hook(fail), pytest.raises(commits.WriteError) as caught:
        jshear.sweep("meso", out=path, **KW)
    text = str(caught.value)
    assert caught.value.errno == code and errno.errorcode[code] in text
    assert "commit-000005.h5" in text and os.strerror(code) in text
    assert "2 of its 8 chunks committed" in text and "run the same call again" in text
    assert not [n for n in os.listdir(f"{path}.commits") if n.endswith(commits.TEMP_SUFFIX)]
    assert jshear.load(path).chunks_done == 2
    assert_same_result(full, jshear.sweep("meso", out=path, **KW))


def test_a_failed_final_write_keeps_the_commits(full, tmp_path):
    path = tmp_path / "full.h5"

    def fail(name):
        if name == "full.h5: write checkpoint":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    with commits.fault_hook(fail), pytest.raises(commits.WriteError, match="finished sweep"):
        jshear.sweep("meso", out=path, **KW)
    left = jshear.load(path)
    assert not left.complete and left.chunks_done == 8
    assert_same_result(full, jshear.sweep("meso", out=path, **KW))


# -- a graceful stop -------------------------------------------------------------------
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_after_the_chunk_in_flight(full, tmp_path, signum, capfd):
    """The signal arrives inside chunk 3's commit: that chunk is committed, the sweep
    stops with SweepStopped saying how to resume, and the same call finishes it."""
    path = tmp_path / "stopped.h5"
    before = signal.getsignal(signum)

    def signal_once(name):
        if name == "commit-000005.h5: write series/n_sb":
            os.kill(os.getpid(), signum)
    with commits.fault_hook(signal_once), pytest.raises(jshear.SweepStopped) as caught:
        jshear.sweep("meso", out=path, **KW)
    assert caught.value.exit_code == 128 + signum
    err = capfd.readouterr().err
    assert signal.Signals(signum).name in err and "run the same call again" in err
    assert jshear.load(path).chunks_done == 3
    assert signal.getsignal(signum) is before  # the handler restored
    assert_same_result(full, jshear.sweep("meso", out=path, **KW))


def _script(tmp_path, body: str) -> str:
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(body))
    return os.fspath(script)


def _started(proc, folder, at_least: int, timeout: float = 120):
    """Wait until the sweep's commit folder holds a state of index >= at_least."""
    end = time.time() + timeout
    while time.time() < end:
        states, _ = jio._listing(folder)
        if states and max(states) >= at_least:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("the sweep did not start")


LONG = dict(KW, steps=6000, burn_in=100, n_blocks=12, L=64)


@pytest.mark.heavy
def test_sigterm_of_the_command_line_exits_143_and_resumes(tmp_path):
    path = tmp_path / "term.h5"
    cmd = [sys.executable, "-m", "jshear", "sweep", "meso", "--out", os.fspath(path),
           "--no-progress", "--delta", "0.05", "0.3", "0.7", "--seeds", "3", "--L", "64",
           "--steps", "6000", "--burn-in", "100", "--n-blocks", "12", "--series", "stress",
           "n_sb"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _started(proc, f"{path}.commits", 2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "stopped by SIGTERM" in err and "run the same call again" in err
    left = jshear.load(path)
    assert not left.complete and left.chunks_done < 12
    full = jshear.sweep("meso", out=None, **LONG)
    assert_same_result(full, jshear.sweep("meso", out=path, **LONG))


# -- random kills ----------------------------------------------------------------------
def _random_kills(tmp_path, n_kills: int, seed: int):
    """SIGKILL a sweep with large records at random instants, run it again after each;
    every file left is readable, never restarted from zero once a chunk was
    committed, and the finished result is the uninterrupted one. While the first runs,
    a second sweep into its file is refused at once, naming it (its lock); the lock
    left by each kill blocks no resume, and the finished sweep leaves no lock file."""
    kw = dict(KW, L=256, steps=4000, burn_in=50, n_blocks=40, series=("stress", "n_failed", "n_sb"))
    path = tmp_path / "kills.h5"
    script = _script(tmp_path, f"""
        import jshear
        jshear.sweep("meso", out={os.fspath(path)!r}, **{kw!r})
    """)
    rng = np.random.default_rng(seed)
    env = dict(os.environ, JSHEAR_COMPILATION_CACHE=os.fspath(tmp_path / "cache"))
    done = 0
    for i in range(n_kills):
        proc = subprocess.Popen([sys.executable, script], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _started(proc, f"{path}.commits", 0)  # its initial state committed
        if i == 0:
            with pytest.raises(jshear.io.SweepLocked, match=rf"{path.name}.*pid {proc.pid} on "
                                                            rf"host {socket.gethostname()}"):
                jshear.sweep("meso", out=path, **kw)
        time.sleep(rng.uniform(0.0, 1.5))
        proc.kill()
        proc.wait()
        left = jshear.load(path)
        assert left.chunks_done >= done  # nothing committed is lost
        done = left.chunks_done
        if left.complete:
            break
    subprocess.run([sys.executable, script], env=env, check=True, capture_output=True)
    assert_same_result(jshear.sweep("meso", out=None, **kw), jshear.load(path))
    assert not os.path.exists(f"{path}.lock")


@pytest.mark.heavy
def test_random_kills(tmp_path):
    _random_kills(tmp_path, 4, seed=1)


@pytest.mark.slow
def test_twenty_random_kills(tmp_path):
    _random_kills(tmp_path, 20, seed=2)


def test_an_unwritable_folder_is_refused_before_anything_runs(tmp_path, monkeypatch):
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if os.fspath(p) == os.fspath(
        tmp_path) else real(p, mode, **k))
    with pytest.raises(ValueError, match=r"the folder .* is not writable"):
        jshear.sweep("meso", out=tmp_path / "x.h5", **KW)
    assert not os.listdir(tmp_path)
