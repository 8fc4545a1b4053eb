"""A graceful stop on SIGTERM or SIGINT: a batch system's preemption, or Ctrl-C.

While a sweep runs, `Signals` catches the first SIGTERM or SIGINT and only notes it; the
driver finishes the chunk in flight, commits it, says on stderr how to resume and
raises `SweepStopped`. A second signal ends the process at once with one line on stderr
and the shell's exit code (130 for SIGINT, 143 for SIGTERM): what was committed is kept,
since only temporary files can be torn (see `jshear.io.commits`).

"At once" holds while the main thread is inside a compiled chunk, where Python's own
handlers would wait for it to return: the signal module writes each signal's number to
a wakeup pipe from its C-level handler, and a watcher thread reads it. That thread also
writes the messages, with `os.write`, so that nothing is printed from inside a Python
signal handler while tqdm writes to the same stream.
"""

from __future__ import annotations

import os
import signal
import threading

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class SweepStopped(KeyboardInterrupt):
    """The sweep was stopped by a signal after committing its finished chunks; the same
    call resumes it. A KeyboardInterrupt, so that an `except Exception` doesn't swallow
    a preemption. `exit_code` is the shell's for the signal (143 for SIGTERM, 130 for
    SIGINT)."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.signum = signum
        self.exit_code = 128 + signum

    def __reduce__(self):  # from a worker process to its driver
        return type(self), (str(self.args[0]), self.signum)


def name(signum: int) -> str:
    return signal.Signals(signum).name


def say(line: str) -> None:
    """`line` on stderr in one write(2): safe beside tqdm, and from any thread."""
    data = (line.rstrip("\n") + "\n").encode(errors="replace")
    while data:
        try:
            data = data[os.write(2, data):]
        except InterruptedError:
            continue
        except OSError:  # stderr closed: nothing to say it on
            return


class Signals:
    """Inside the block, the first SIGTERM or SIGINT sets `signum` and says on stderr
    that the sweep stops after the chunk in flight; a second one ends the process at
    once (`os._exit(128 + signum)`) with one line on stderr. Outside the main thread,
    where Python can't catch signals, it catches nothing.

    Args:
        what: what stops, in the messages (e.g. "the sweep on workers").
    """

    def __init__(self, what: str = "the sweep"):
        self.what = what
        self.signum: int | None = None
        self._before: dict = {}
        self._wakeup_before: int | None = None
        self._pipe: tuple[int, int] | None = None
        self._watcher: threading.Thread | None = None

    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)  # the C handler must never block on it
        self._pipe = (read_fd, write_fd)
        self._watcher = threading.Thread(target=self._watch, args=(read_fd,), daemon=True,
                                         name="jshear-signals")
        self._watcher.start()
        self._before = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        self._wakeup_before = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        return self

    def __exit__(self, *exc):
        self._restore()

    def _restore(self):
        if self._pipe is None:
            return
        signal.set_wakeup_fd(self._wakeup_before if self._wakeup_before is not None else -1)
        for s, handler in self._before.items():
            signal.signal(s, handler)
        self._before = {}
        read_fd, write_fd = self._pipe
        self._pipe = None
        os.close(write_fd)  # the watcher reads the end of the pipe and returns
        self._watcher.join(timeout=5)
        os.close(read_fd)

    def _handle(self, signum, frame):
        # No lock and no output here: the watcher thread counts and speaks.
        if self.signum is None:
            self.signum = signum

    def _watch(self, read_fd: int):
        """The watcher thread: counts the stop signals the wakeup pipe brings; the first
        is announced, the second ends the process."""
        seen = 0
        while True:
            try:
                data = os.read(read_fd, 64)
            except InterruptedError:
                continue
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum not in STOP_SIGNALS:
                    continue
                seen += 1
                if seen == 1:
                    if self.signum is None:
                        self.signum = signum
                    say(f"jshear: {name(signum)} received: {self.what} stops once the chunk "
                        f"in flight is committed (send it again to stop at once)")
                else:
                    say(f"jshear: {name(signum)} received again: stopped at once; the "
                        f"committed chunks are kept: run the same call again to resume")
                    os._exit(128 + signum)

    def stopped(self, where: str) -> SweepStopped:
        """The SweepStopped to raise (its message also said on stderr), `where` saying
        what is committed and how to resume."""
        message = f"jshear: stopped by {name(self.signum)}: {where}"
        say(message)
        return SweepStopped(message, self.signum)
