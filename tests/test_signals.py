"""A second SIGINT or SIGTERM ends a sweep at once, even inside a long compiled chunk,
with one line on stderr and no traceback; the first is announced without printing from
inside a Python signal handler."""

import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading

import pytest

import jshear
from jshear.run import stopping

# A small sweep whose first recording chunk is held in flight by the driver's test hook
# (`jshear.run.driver._chunk_started`) until the process ends: the chunk lasts as long as
# the test needs, whatever the machine's speed. The hook waits in C (a mutex it holds
# itself, locked again through ctypes), where Python's signal handlers can't run, as
# they can't inside a compiled chunk; its deadline only ends a sweep that the signals
# failed to stop, long after the test has stopped waiting (WAIT_S) and failed.
HELD = dict(delta=[0.3], seeds=1, L=32, steps=400, burn_in=100, n_blocks=2)
HOLD_S = 600
WAIT_S = 120.0

SCRIPT = """
import ctypes, time
import jshear
from jshear.run import driver

libc = ctypes.CDLL(None)

class Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

def hold(kind):
    if kind != "run":
        return
    mutex = ctypes.create_string_buffer(128)
    libc.pthread_mutex_init(mutex, None)
    libc.pthread_mutex_lock(mutex)
    print("chunk held", flush=True)
    # Locked again by its owner: it waits, through signals (no EINTR), until the deadline.
    libc.pthread_mutex_timedlock(mutex, ctypes.byref(Timespec(int(time.time()) + {hold_s}, 0)))

driver._chunk_started = hold
jshear.sweep("meso", out={out!r}, progress=False, **{kw!r})
"""


def _lines(stream) -> queue.Queue:
    """The lines of `stream` as they come, then None at its end (a reader thread)."""
    lines = queue.Queue()

    def read():
        for line in stream:
            lines.put(line)
        lines.put(None)
    threading.Thread(target=read, daemon=True).start()
    return lines


def _wait_for_line(lines: queue.Queue, text: str, seen: list, timeout=WAIT_S) -> None:
    while True:
        try:
            line = lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no {text!r} within {timeout} s: {''.join(seen)}") from None
        if line is None:
            raise AssertionError(f"the sweep ended before {text!r}: {''.join(seen)}")
        seen.append(line)
        if text in line:
            return


@pytest.mark.heavy
@pytest.mark.parametrize("signum", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)],
                         ids=["SIGINT", "SIGTERM"])
def test_a_second_signal_stops_a_long_chunk_at_once(tmp_path, signum):
    path = tmp_path / "held.h5"
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(SCRIPT.format(hold_s=HOLD_S, out=os.fspath(path), kw=HELD)))
    proc = subprocess.Popen([sys.executable, os.fspath(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    out, err = _lines(proc.stdout), _lines(proc.stderr)
    said = []
    try:
        _wait_for_line(out, "chunk held", [])  # the first recording chunk is in flight
        proc.send_signal(signum)
        name = signal.Signals(signum).name
        _wait_for_line(err, f"{name} received:", said)  # announced: the sweep goes on
        proc.send_signal(signum)
        proc.wait(timeout=WAIT_S)
    finally:
        proc.kill()
    said += iter(lambda: err.get(timeout=10), None)
    err = "".join(said)
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert f"jshear: {name} received: the sweep stops once the chunk in flight" in lines[-2]
    assert lines[-1].startswith(f"jshear: {name} received again: stopped at once"), err
    # It did not wait for the chunk: the held chunk was not committed.
    left = jshear.load(path)
    assert left.chunks_done == 0 and not left.complete


def test_say_writes_one_line_with_os_write(capfd):
    stopping.say("jshear: a message")
    assert capfd.readouterr().err == "jshear: a message\n"


def test_the_handlers_and_wakeup_fd_are_restored():
    before = {s: signal.getsignal(s) for s in stopping.STOP_SIGNALS}
    wakeup = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(wakeup)
    with stopping.Signals() as signals:
        assert signal.getsignal(signal.SIGINT) == signals._handle
    assert {s: signal.getsignal(s) for s in stopping.STOP_SIGNALS} == before
    assert signal.set_wakeup_fd(wakeup) == wakeup
