"""Sweeps on worker processes: the parts run on an executor and merged are the
single-process sweep, bit for bit; a killed worker's part is retried from its shard."""

import concurrent.futures as cf
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from helpers import MESO, assert_same_result

import jshear
from jshear.io import lock

# Real processes throughout: the whole module is heavy.
pytestmark = pytest.mark.heavy

LONG = dict(MESO, steps=6000, burn_in=100, n_blocks=30)


def test_two_workers_equal_one_process(tmp_path, capfd):
    """Two workers give the single-process sweep bit for bit, also where another process
    still writes a shard when they start (a worker of a killed driver finishing its
    chunk): that part's worker waits for the shard's lock, saying so, then runs it."""
    single = jshear.sweep("meso", out=tmp_path / "one.h5", **MESO)
    shards = tmp_path / "two.h5.parts"
    shards.mkdir()
    held = lock.acquire(os.fspath(shards / "part-1-of-2.h5"))  # not the workers' process

    def release():  # once its worker waits (the workers' stderr: workers.log)
        log, end = shards / "workers.log", time.time() + 120
        while time.time() < end and not (log.exists() and "waits" in log.read_text()):
            time.sleep(0.05)
        held.release()
    releaser = threading.Thread(target=release)
    releaser.start()
    res = jshear.sweep("meso", workers=2, out=tmp_path / "two.h5", progress=False, **{
        k: v for k, v in MESO.items() if k != "progress"})
    releaser.join()
    err = capfd.readouterr().err
    assert "part 1/2 waits" in err and f"pid {os.getpid()}" in err, err
    assert_same_result(res, single)
    assert res.timing["workers"] == 2 and res.timing["merge_s"] >= 0
    assert not os.path.exists(str(tmp_path / "two.h5") + ".parts")  # shards merged, removed
    # Rerun: the finished file loads.
    again = jshear.sweep("meso", workers=2, out=tmp_path / "two.h5", **MESO)
    assert_same_result(again, single)


def test_any_executor_and_in_memory(dem_small_file):
    from conftest import DEM_SMALL
    kw = dict(DEM_SMALL, vw=[1.0], seeds=2, packings=dem_small_file, duration=0.6, n_blocks=2)
    single = jshear.sweep("dem", **kw)
    with cf.ThreadPoolExecutor(2) as pool:  # any concurrent.futures.Executor
        res = jshear.sweep("dem", executor=pool, workers=2, **kw)
    assert_same_result(res, single)


@pytest.mark.parametrize("kwargs,match", [
    (dict(workers=0), r"workers must be 'auto' or an int >= 1, got 0"),
    (dict(workers="many"), r"workers must be 'auto' or an int >= 1"),
    (dict(executor=object()), r"executor must be a concurrent.futures.Executor"),
    (dict(workers=2, max_chunks=1), r"max_chunks and resume=False apply to one process"),
])
def test_bad_worker_options(kwargs, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        jshear.sweep("meso", out=tmp_path / "x.h5", **kwargs, **MESO)


def test_a_killed_worker_is_retried_and_nothing_is_lost(tmp_path):
    psutil = pytest.importorskip("psutil")
    single = jshear.sweep("meso", **LONG)
    out = tmp_path / "killed.h5"
    killed = []

    def kill_one():
        me = psutil.Process()
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            progress = [f for f in os.listdir(str(out) + ".parts")] if os.path.isdir(
                str(out) + ".parts") else []
            started = [f for f in progress if f.endswith(".progress")]
            workers = []  # the pool's worker processes (not multiprocessing's helpers)
            for c in me.children(recursive=True):
                try:
                    if "spawn_main" in " ".join(c.cmdline()):
                        workers.append(c)
                except psutil.Error:
                    pass
            if started and len(workers) >= 2:
                os.kill(workers[-1].pid, signal.SIGKILL)
                killed.append(workers[-1].pid)
            time.sleep(0.05)
    killer = threading.Thread(target=kill_one)
    killer.start()
    res = jshear.sweep("meso", workers=2, out=out, **LONG)
    killer.join()
    assert killed, "no worker was killed: the test did not test the fault"
    assert res.timing["part_retries"] >= 1  # the pool broke and the parts were run again
    assert_same_result(res, single)


def test_dask_local_cluster(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    single = jshear.sweep("meso", **MESO)
    # A real scheduler and two worker processes of one thread each.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        res = jshear.sweep("meso", executor=client.get_executor(), workers=2,
                           out=tmp_path / "dask.h5", **MESO)
        ran_on = client.run(lambda: os.getpid())  # the worker processes are alive
    assert len(ran_on) == 2 and os.getpid() not in ran_on.values()
    assert res.timing["workers"] == 2
    assert_same_result(res, single)


def test_a_killed_driver_resumes_every_part(tmp_path):
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "driver.h5"
    code = (f"import jshear; jshear.sweep('meso', workers=2, out={str(out)!r}, "
            f"**{dict(LONG, progress=False)!r})")
    driver = subprocess.Popen([sys.executable, "-c", code])
    shards = str(out) + ".parts"
    deadline = time.time() + 300
    while time.time() < deadline:  # until both parts have committed chunks
        done = [jshear.run.workers._done(os.path.join(shards, f)) for f in
                (os.listdir(shards) if os.path.isdir(shards) else []) if f.endswith(".progress")]
        if len(done) == 2 and min(done) >= 2:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the parts did not start")
    workers = psutil.Process(driver.pid).children(recursive=True)
    driver.kill()  # SIGKILL: no cleanup in the driver
    driver.wait()
    # Its workers notice and stop after their chunk in flight.
    gone, alive = psutil.wait_procs(workers, timeout=120)
    assert not alive, f"orphaned workers still running: {alive}"
    assert not os.path.exists(out)
    kept = [f for f in os.listdir(shards) if f.endswith(".h5")]
    assert len(kept) == 2 and all(jshear.io.is_sweep_file(os.path.join(shards, f)) for f in kept)
    res = jshear.sweep("meso", workers=2, out=out, **LONG)  # the same call resumes
    assert_same_result(res, jshear.sweep("meso", **LONG))


def _both_parts_started(shards: str, chunks: int = 2, timeout: float = 300):
    deadline = time.time() + timeout
    while time.time() < deadline:  # until both parts have committed chunks
        done = [jshear.run.workers._done(os.path.join(shards, f)) for f in
                (os.listdir(shards) if os.path.isdir(shards) else []) if f.endswith(".progress")]
        if len(done) == 2 and min(done) >= chunks:
            return
        time.sleep(0.05)
    pytest.fail("the parts did not start")


def test_sigterm_to_the_driver_stops_its_workers(tmp_path):
    """A preempted driver (SIGTERM) has each worker commit its chunk and stop, exits 143
    saying how to resume, leaves no worker running, and the same call finishes the
    sweep as one process would."""
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "term.h5"
    kw = dict(LONG, L=64, steps=600_000)  # ~0.1 s a chunk: the stop lands mid-sweep
    cmd = [sys.executable, "-m", "jshear", "sweep", "meso", "--out", str(out), "--workers",
           "2", "--no-progress", "--delta", *map(str, kw["delta"]), "--seeds",
           str(kw["seeds"]), "--L", str(kw["L"]), "--steps", str(kw["steps"]),
           "--burn-in", str(kw["burn_in"]), "--n-blocks", str(kw["n_blocks"])]
    driver = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    shards = str(out) + ".parts"
    _both_parts_started(shards)
    workers = psutil.Process(driver.pid).children(recursive=True)
    driver.send_signal(signal.SIGTERM)
    _, err = driver.communicate(timeout=120)
    assert driver.returncode == 143, err
    assert "stopped by SIGTERM" in err and "run the same call again" in err
    gone, alive = psutil.wait_procs(workers, timeout=30)
    assert not alive, f"workers still running: {alive}"
    assert not os.path.exists(out)
    stopped = [jshear.load(os.path.join(shards, f)) for f in sorted(os.listdir(shards))
               if f.endswith(".h5")]
    assert len(stopped) == 2 and all(r.chunks_done > 0 for r in stopped)
    assert any(r.chunks_done < kw["n_blocks"] for r in stopped)  # stopped before the end
    res = jshear.sweep("meso", workers=2, out=out, **kw)
    assert_same_result(res, jshear.sweep("meso", **kw))


def test_a_script_without_the_main_guard_is_told_to_add_it(tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text(f"import jshear\njshear.sweep('meso', workers=2, out="
                      f"{str(tmp_path / 'x.h5')!r}, **{MESO!r})\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode != 0
    assert "a worker failed while it started" in run.stderr
    assert 'if __name__ == "__main__":' in run.stderr
    assert "BrokenProcessPool" not in run.stderr.splitlines()[-1]


def test_a_worker_that_fails_to_start_shows_its_own_error(tmp_path):
    """A script that fails in the workers only (here on purpose, as an import missing
    from their environment would): the pool breaks before any worker started, and the
    error says so with the workers' own traceback, not just the pool's message."""
    script = tmp_path / "fails_in_workers.py"
    script.write_text(
        "import os\nimport jshear\n"
        "if os.environ.get('JSHEAR_WORKER_REPORTS'):  # set only for the workers\n"
        "    raise ImportError('no module named lab_tools (in the worker)')\n"
        "if __name__ == '__main__':\n"
        f"    jshear.sweep('meso', workers=2, out={str(tmp_path / 'x.h5')!r}, **{MESO!r})\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode != 0
    last = run.stderr[run.stderr.rindex("RuntimeError: a worker failed while it started"):]
    assert "no worker got as far as jshear's start-up; their output" in last
    assert "ImportError: no module named lab_tools (in the worker)" in last
