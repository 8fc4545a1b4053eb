"""A sweep's members on several worker processes (or machines), merged into one result.

The sweep is split into parts (`part="K/N"`: its seeds in N groups, see `jshear.run.options`);
each part runs as an ordinary resumable sweep into a shard file of its own, on any
`concurrent.futures.Executor`: a `ProcessPoolExecutor` (spawn) made here by default,
Dask's `client.get_executor()`, `mpi4py.futures.MPIPoolExecutor`, ... The driver follows
the shards' progress, retries a part whose worker died (it resumes from its shard's
checkpoint), and merges the shards into `out` (`jshear.io.merge`), which equals the
single-process sweep bit for bit. Run the same call again after an interruption: the
finished parts are kept, the others resume.

On SIGTERM or SIGINT the driver writes a stop file into the shards' folder: each worker
commits the chunk it runs, stops, and the driver raises `SweepStopped` once they all
have. A worker that fails while it starts (importing the user's script, say) writes its
error to a report the driver raises with; a script that starts a sweep on workers
outside `if __name__ == "__main__":` is told so.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback

from jshear import _x64
from jshear.run import compilation
from jshear.run import devices as jdevices
from jshear import io as jio
from jshear.io import lock as jlock
from jshear.run import options as joptions
from jshear._checks import check_int
from jshear.run.driver import run_program
from jshear.status import SimulationError
from jshear.run.stopping import Signals, SweepStopped

# One XLA thread per worker process: N workers share N cores without oversubscription.
WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
POLL_S = 0.5
STOP_FILE = "STOP"  # in the shards' folder: the driver was asked to stop
REPORTS_ENV = "JSHEAR_WORKER_REPORTS"  # a folder for the errors of workers that fail to start

GUARD_ADVICE = (
    "jshear.sweep(..., workers=N) was called while a worker process was starting: a "
    "worker starts by importing the script that made it, so a script whose sweep is not "
    "inside an `if __name__ == \"__main__\":` block starts the sweep again in every "
    "worker. Put the script's sweep (and whatever else should run once) in that block:\n"
    "\n    if __name__ == \"__main__\":\n        jshear.sweep(...)\n")


def resolve_workers(workers) -> int:
    """`workers` as a count: "auto" (the cores this process may use) or an int >= 1."""
    return jdevices.count(workers, "workers")


_DRIVER_PID = None  # in a worker of our own pool: the driver that started it
_BUSY = threading.Event()  # set while the worker runs a part


def _watch_driver():
    # A killed driver leaves its pool's workers waiting for work forever (the task queue
    # never closes): an idle worker exits; a busy one stops at its next chunk (run_part).
    while True:
        time.sleep(1.0)
        if os.getppid() != _DRIVER_PID and not _BUSY.is_set():
            os._exit(0)


def _report(text: str) -> None:
    """Leave a worker's start-up error where the driver that started it reads it."""
    folder = os.environ.get(REPORTS_ENV)
    if folder and os.path.isdir(folder):
        with open(os.path.join(folder, f"worker-{os.getpid()}.txt"), "w") as f:
            f.write(text)


def _reports(folder: str) -> tuple[list[str], bool]:
    """The start-up errors the workers reported, and whether any worker started."""
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return [], False
    texts = []
    for name in names:
        if name.startswith("worker-"):
            with open(os.path.join(folder, name)) as f:
                texts.append(f.read().strip())
    return texts, any(name.startswith("started-") for name in names)


def _worker_init(cache_dir: str | None = None):
    try:
        global _DRIVER_PID
        _DRIVER_PID = os.getppid()
        # Ctrl-C reaches every process of the terminal: an idle worker leaves the stop
        # to its driver, a busy one commits its chunk first (run_program's handler).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        threading.Thread(target=_watch_driver, daemon=True).start()
        if "XLA_FLAGS" not in os.environ:
            os.environ["XLA_FLAGS"] = WORKER_XLA_FLAGS
        jdevices.use_cpu_devices(1)  # one core, one CPU device (whatever JSHEAR_CPU_DEVICES says)
        if cache_dir:  # the driver's persistent compilation cache, where it has one
            compilation.enable_compilation_cache(cache_dir)
        folder = os.environ.get(REPORTS_ENV)
        if folder and os.path.isdir(folder):
            open(os.path.join(folder, f"started-{os.getpid()}"), "w").close()
    except BaseException:
        _report(traceback.format_exc())
        raise


@_x64.scoped
def run_part(model: str, kwargs: dict, part: str, path: str, progress_path: str):
    """Run one part of a sweep into `path` (resuming what it holds); write the chunks
    done to `progress_path` after each. Runs in a worker. Where another process writes
    the part (a worker of a killed driver finishing its chunk, or an executor's second
    copy of this task), wait for it to let go, then resume what it left."""

    def stop_if_asked():
        if _DRIVER_PID is not None and os.getppid() != _DRIVER_PID:
            # The driver was killed: stop after the chunk just committed, so that the
            # rerun of the call (which resumes this shard) has the file to itself.
            raise SystemExit(f"jshear worker: driver {_DRIVER_PID} is gone, part {part} stops")
        if os.path.exists(os.path.join(os.path.dirname(path), STOP_FILE)):
            raise SweepStopped(f"part {part} stopped: its driver was asked to stop",
                               signal.SIGTERM)

    def on_chunk(done):
        with open(progress_path + ".tmp", "w") as f:
            f.write(str(done))
        os.replace(progress_path + ".tmp", progress_path)
        stop_if_asked()
    program = joptions.build(model, part=part, **kwargs)
    _BUSY.set()
    try:
        told = False
        while True:
            try:
                res = run_program(program, out=path, progress=False, on_chunk=on_chunk)
                break
            except jio.SweepLocked as locked:
                stop_if_asked()
                if not told:
                    print(f"jshear worker: part {part} waits: {locked}", file=sys.stderr,
                          flush=True)
                    told = True
                time.sleep(POLL_S)
        on_chunk(program.n_warmup_chunks + program.n_chunks)  # also for one finished before
    finally:
        _BUSY.clear()
    return res.complete


def _done(progress_path: str) -> int:
    try:
        with open(progress_path) as f:
            return int(f.read().strip() or 0)
    except (OSError, ValueError):
        return 0


def run(model: str, kwargs: dict, *, out, workers=None, executor=None, progress=True,
        overwrite=False, retries: int = 2):
    """Run a sweep's parts on workers and merge them (see `jshear.sweep`'s `workers`)."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        _report(GUARD_ADVICE)  # this process is a worker importing the user's script
        raise RuntimeError(GUARD_ADVICE)
    with Signals("the sweep on workers") as signals:
        return _run(model, kwargs, out=out, workers=workers, executor=executor,
                    progress=progress, overwrite=overwrite, retries=retries, signals=signals)


def _run(model: str, kwargs: dict, *, out, workers, executor, progress, overwrite, retries,
         signals: Signals):
    if executor is not None and not isinstance(executor, cf.Executor):
        raise ValueError(f"executor must be a concurrent.futures.Executor (e.g. "
                         f"ProcessPoolExecutor, dask's client.get_executor()), got "
                         f"{type(executor).__name__}")
    check_int("retries", retries, minimum=0)
    n_workers = resolve_workers("auto" if workers is None else workers)
    full = joptions.build(model, **kwargs)  # validates everything before anything runs
    n_parts = min(n_workers, len(full.seeds))
    temp = None
    if out is None:
        temp = tempfile.mkdtemp(prefix="jshear-parts-")
        out = os.path.join(temp, "sweep.h5")
    out = jio.check_out(out)
    with jlock.hold(out):  # one driver per out (its workers lock their own shards)
        result = _run_parts(model, kwargs, out=out, full=full, n_parts=n_parts,
                            executor=executor, progress=progress, overwrite=overwrite,
                            retries=retries, signals=signals)
    if temp is not None:
        shutil.rmtree(temp, ignore_errors=True)
    return result


def _run_parts(model: str, kwargs: dict, *, out: str, full, n_parts: int, executor, progress,
               overwrite, retries, signals: Signals):
    from tqdm import tqdm
    if os.path.exists(out):
        if overwrite:
            os.remove(out)
        else:
            if jio.holds_finished(out, full):
                return jio.load(out)
            raise ValueError(f"out={out!r} exists and is not this finished sweep; choose "
                             f"another path or pass overwrite=True")
    shard_dir = out + ".parts"
    if overwrite and os.path.isdir(shard_dir):
        shutil.rmtree(shard_dir)
    os.makedirs(shard_dir, exist_ok=True)
    stop_file = os.path.join(shard_dir, STOP_FILE)
    if os.path.exists(stop_file):  # of a stopped call before this one
        os.remove(stop_file)
    reports = tempfile.mkdtemp(prefix="jshear-worker-reports-")
    parts = [f"{k}/{n_parts}" for k in range(1, n_parts + 1)]
    shard = {p: os.path.join(shard_dir, f"part-{p.replace('/', '-of-')}.h5") for p in parts}
    prog_file = {p: shard[p] + ".progress" for p in parts}
    per_part = full.n_warmup_chunks + full.n_chunks
    bar = tqdm(total=per_part * n_parts, disable=not progress, unit="chunk",
               desc=f"{full.model} sweep on {n_parts} workers")
    own = executor is None
    env_before = os.environ.get(REPORTS_ENV)
    os.environ[REPORTS_ENV] = reports  # the workers inherit it
    pool = executor or _process_pool(n_parts)
    output = _Output(os.path.join(shard_dir, "workers.log")) if own else None

    def submit(p):
        with output.capture() if output is not None else contextlib.nullcontext():
            return pool.submit(run_part, model, kwargs, p, shard[p], prog_file[p])
    t0 = time.perf_counter()
    try:
        pending = {p: submit(p) for p in parts}
        tries = {p: 0 for p in parts}
        while pending:
            done, _ = cf.wait(list(pending.values()), timeout=POLL_S,
                              return_when=cf.FIRST_COMPLETED)
            bar.n = sum(_done(prog_file[p]) for p in parts)
            bar.refresh()
            if output is not None:
                output.forward()
            if signals.signum is not None and not os.path.exists(stop_file):
                with open(stop_file, "w") as f:  # each worker stops after its chunk
                    f.write(f"stopped by {signals.signum}\n")
            for p, fut in list(pending.items()):
                # (a part resubmitted after the pool broke has a new future: skip the old)
                if fut not in done or pending.get(p) is not fut:
                    continue
                del pending[p]
                err = fut.exception()
                if err is None or signals.signum is not None:
                    continue  # finished, or stopped as asked
                if isinstance(err, cf.process.BrokenProcessPool):
                    failed, started = _reports(reports)
                    if failed or not started:  # retrying would fail the same way
                        why = failed[0] if failed else (
                            "no worker got as far as jshear's start-up; their output:\n"
                            + (output.tail() if output is not None else "(not caught)"))
                        raise RuntimeError(f"a worker failed while it started: {why}") from err
                if isinstance(err, (ValueError, SimulationError)):
                    raise err  # deterministic: a retry would fail the same way
                tries[p] += 1
                if tries[p] > retries:
                    seeds = joptions.part_seeds(full.seeds, joptions.parse_part(p, len(full.seeds)))
                    last = "" if output is None else output.tail()
                    raise RuntimeError(
                        f"part {p} (seeds {list(seeds)}, every {full.param_name}) failed "
                        f"{tries[p]} times ({type(err).__name__}: {err}); its shard "
                        f"{shard[p]!r} keeps what it finished: the same call resumes it"
                        + (f". The workers' last output:\n{last}" if last else "")) from err
                if own and isinstance(err, cf.process.BrokenProcessPool):
                    pool.shutdown(wait=False, cancel_futures=True)
                    pool = _process_pool(n_parts)
                    for q in list(pending):  # the broken pool lost them too
                        pending[q] = submit(q)
                pending[p] = submit(p)
        if signals.signum is not None:
            done = sum(_done(prog_file[p]) for p in parts)
            raise signals.stopped(
                f"the sweep's parts have {done} of their {per_part * n_parts} chunks "
                f"committed in {shard_dir!r}; run the same call again to resume them")
        run_s = time.perf_counter() - t0
        jio.merge([shard[p] for p in parts], out, overwrite=True,
                  timing=dict(workers=n_parts, parts_wall_s=run_s,
                              part_retries=sum(tries.values())))
    finally:
        bar.close()
        if env_before is None:
            os.environ.pop(REPORTS_ENV, None)
        else:
            os.environ[REPORTS_ENV] = env_before
        if own:
            pool.shutdown(wait=True, cancel_futures=True)
        if output is not None:
            output.forward()
        shutil.rmtree(reports, ignore_errors=True)
    shutil.rmtree(shard_dir, ignore_errors=True)
    return jio.load(out)


class _Output:
    """The stderr of the pool's workers, caught in a file as they start (`capture`
    around the submits that spawn them) and passed on to this process's stderr
    (`forward`, e.g. into a notebook, where a worker's own stderr shows nowhere);
    `tail()` its last lines, for an error that says why workers died."""

    def __init__(self, path: str):
        # (a stopped call's output, already shown, stays in the file above the offset)
        self.path = path
        self.offset = os.path.getsize(path) if os.path.exists(path) else 0

    @contextlib.contextmanager
    def capture(self):
        sys.stderr.flush()
        saved = os.dup(2)
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 2)
        os.close(fd)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)

    def forward(self):
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                new = f.read()
        except OSError:
            return
        if new:
            self.offset += len(new)
            sys.stderr.write(new.decode(errors="replace"))
            sys.stderr.flush()

    def tail(self, lines: int = 25) -> str:
        try:
            with open(self.path, errors="replace") as f:
                return "".join(f.readlines()[-lines:]).rstrip()
        except OSError:
            return ""


def _process_pool(n: int) -> cf.ProcessPoolExecutor:
    return cf.ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_worker_init,
                                  initargs=(compilation.cache_folder(),))
