"""A graceful stop on SIGTERM or SIGINT: a batch system's preemption, or Ctrl-C.

While a sweep runs, `Signals` catches the first SIGTERM or SIGINT and only notes it; the
driver finishes the chunk in flight, commits it, says on stderr how to resume and
raises `SweepStopped`. A second signal stops at once (what was committed is kept: see
`jshear.commits`).
"""

from __future__ import annotations

import os
import signal
import sys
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


class Signals:
    """Inside the block, the first SIGTERM or SIGINT sets `signum` (and says so on
    stderr); a second one restores the handlers before and stops at once (SIGINT raises
    KeyboardInterrupt, SIGTERM kills as it would have). Outside the main thread, where
    Python can't catch signals, it catches nothing."""

    def __init__(self, what: str = "the sweep"):
        self.what = what
        self.signum: int | None = None
        self._before: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._before = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc):
        self._restore()

    def _restore(self):
        for s, handler in self._before.items():
            signal.signal(s, handler)
        self._before = {}

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            print(f"jshear: {name(signum)} received: {self.what} stops once the chunk in "
                  f"flight is committed (send it again to stop at once)", file=sys.stderr,
                  flush=True)
            return
        before = self._before.get(signum)
        self._restore()
        if signum == signal.SIGINT or callable(before):
            raise KeyboardInterrupt(f"{name(signum)} received twice: stopped at once")
        signal.signal(signum, signal.SIG_DFL if before in (None, signal.SIG_DFL) else before)
        os.kill(os.getpid(), signum)

    def stopped(self, where: str) -> SweepStopped:
        """The SweepStopped to raise (its message also said on stderr), `where` saying
        what is committed and how to resume."""
        message = f"jshear: stopped by {name(self.signum)}: {where}"
        print(message, file=sys.stderr, flush=True)
        return SweepStopped(message, self.signum)
