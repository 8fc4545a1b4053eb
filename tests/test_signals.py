"""A second SIGINT or SIGTERM ends a sweep at once, even inside a long compiled chunk,
with one line on stderr and no traceback; the first is announced without printing from
inside a Python signal handler."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import jshear
from jshear import stopping

# One member whose chunks each take many seconds of one compiled call: 1M steps at L = 2048
# (~10 s alone on the 2-core AMD EPYC VM, measured at 1.0 s per 100 000 steps; 100 000-step
# chunks ended before the second signal came when the machine was quiet). The process is
# ended inside its second chunk, so this costs about one chunk.
LONG_CHUNKS = dict(delta=[0.3], seeds=1, L=2048, steps=6_000_000, burn_in=4_000_000,
                   n_blocks=2)


def _wait_for(predicate, proc, timeout=120.0):
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("timed out")


@pytest.mark.parametrize("signum", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)],
                         ids=["SIGINT", "SIGTERM"])
def test_a_second_signal_stops_a_long_chunk_at_once(tmp_path, signum):
    path = tmp_path / "long.h5"
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import jshear
        jshear.sweep("meso", out={os.fspath(path)!r}, progress=False, **{LONG_CHUNKS!r})
    """))
    proc = subprocess.Popen([sys.executable, os.fspath(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    folder = f"{path}.commits"
    _wait_for(lambda: os.path.isdir(folder) and any(
        n.startswith("state-") for n in os.listdir(folder)), proc)  # inside chunk 1
    time.sleep(0.5)
    proc.send_signal(signum)
    time.sleep(1.0)
    proc.send_signal(signum)
    sent = time.time()
    _, err = proc.communicate(timeout=60)
    took = time.time() - sent
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    name = signal.Signals(signum).name
    assert f"jshear: {name} received: the sweep stops once the chunk in flight" in lines[-2]
    assert lines[-1].startswith(f"jshear: {name} received again: stopped at once"), err
    # It did not wait for the chunk: none of the chunks was committed, and the exit came
    # well before a chunk's end (each takes several seconds).
    left = jshear.load(path)
    assert left.chunks_done == 0
    assert took < 3.0, took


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
