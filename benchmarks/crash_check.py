"""The crash check of the sweep files: SIGKILLs that land inside a write, and a SIGTERM,
during a meso sweep with large records (~100 MB of series), each followed by a rerun of
the same call; after each kill the file must load and keep every chunk committed
before, and the finished file must equal the uninterrupted sweep's, bit for bit. A kill
is "inside a write" when the bytes the process passed to write() (`wchar` of
/proc/<pid>/io) moved in the poll just before it (polled every ~0.2 ms).

Also the cost of the commits: the finished sweep's io seconds per chunk against its
compute seconds per chunk.

    python benchmarks/crash_check.py [--kills 15] [--against FOLDER] [--publish]

--against: a checkout of another jshear (e.g. `git worktree add /tmp/old aa3e6d5`, the
in-place layout) whose commits' cost is measured beside this one's, on the same sweep
(each the median of 5 uninterrupted runs in a fresh process).

--publish writes the "crash-check" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
SECTION = "crash-check"
# 3 x 4 members, 700 000 records of 12 bytes each: 101 MB of series in 40 chunks.
KW = dict(delta=[0.05, 0.3, 0.7], seeds=4, L=64, steps=701_000, burn_in=1_000, n_blocks=40,
          series=("stress", "n_failed", "n_sb"), progress=False)


def written(pid: int) -> int | None:
    """The bytes a process has passed to write() so far (`wchar`), or None once gone."""
    try:
        with open(f"/proc/{pid}/io") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("wchar"))
    except (OSError, StopIteration):
        return None


def start(path: str) -> subprocess.Popen:
    code = f"import jshear; jshear.sweep('meso', out={path!r}, **{KW!r})"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def committed(path: str) -> int:
    """Chunks committed (warm-up and recorded) of a sweep file, loaded as a user would."""
    import jshear
    res = jshear.load(path)
    return -1 if res.complete else res.chunks_done


def latest_state(path: str) -> int:
    """The index of the sweep's last committed state (-1 for none)."""
    from jshear import io as jio
    states, _ = jio._listing(path + ".commits")
    return max(states, default=-1)


def running(proc: subprocess.Popen, path: str, before: int) -> None:
    """Wait until this run has committed a state of its own: it is past its start-up
    and its handlers are in place, so its writes are the sweep's."""
    while proc.poll() is None and latest_state(path) <= before:
        time.sleep(0.005)


def same(a, b) -> bool:
    """Two finished Results hold the same records, bit for bit."""
    def equal(x, y):
        if isinstance(x, list):
            return len(x) == len(y) and all(map(equal, x, y))
        return np.array_equal(x, y, equal_nan=np.asarray(x).dtype.kind == "f")
    return (sorted(a.blocks) == sorted(b.blocks) and sorted(a.data) == sorted(b.data)
            and all(equal(a.blocks[n], b.blocks[n]) for n in b.blocks)
            and all(equal(a.data[n], b.data[n]) for n in b.data))


def hit_inside_a_write(proc: subprocess.Popen, signum: int, after_s: float) -> bool:
    """Wait `after_s`, then send `signum` the moment the written-bytes counter moves;
    whether it moved in the poll just before the signal."""
    time.sleep(after_s)
    last = written(proc.pid)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        now = written(proc.pid)
        if now is not None and last is not None and now > last:
            proc.send_signal(signum)
            return True
        last = now
        time.sleep(0.0002)
    proc.send_signal(signum)
    return False


def io_cost(pythonpath: str | None) -> dict:
    """Median io and run seconds of 5 uninterrupted sweeps of KW, in a fresh process
    importing jshear from `pythonpath` (this checkout when None)."""
    code = (f"import json, os, tempfile, jshear\nrows = []\nfor _ in range(5):\n"
            f"    d = tempfile.mkdtemp()\n"
            f"    t = jshear.sweep('meso', out=os.path.join(d, 's.h5'), **{KW!r}).timing\n"
            f"    rows.append((t['io_s'], t['run_s'], t['total_s']))\n"
            f"    os.system('rm -rf ' + d)\nprint(json.dumps(rows))")
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True).stdout
    io, run, total = np.median(np.asarray(json.loads(out.strip().splitlines()[-1])), axis=0)
    return dict(io=io, run=run, total=total)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=15)
    ap.add_argument("--against", default=None)
    ap.add_argument("--publish", action="store_true")
    args = ap.parse_args()
    import jshear
    from meso import machine, publish
    folder = tempfile.mkdtemp(prefix="jshear-crash-")
    path = os.path.join(folder, "sweep.h5")
    rng = np.random.default_rng(0)
    rows, done = [], 0
    for i in range(args.kills + 1):
        signum = signal.SIGTERM if i == args.kills else signal.SIGKILL
        before = latest_state(path)
        proc = start(path)
        running(proc, path, before)
        inside = hit_inside_a_write(proc, signum, rng.uniform(0.0, 0.4))
        _, err = proc.communicate()
        now = committed(path)  # raises if the file can't be read
        lost = now != -1 and now < done
        rows.append(dict(signal=signal.Signals(signum).name, inside=inside,
                         code=proc.returncode, before=done, after=now, lost=lost,
                         said="run the same call again" in err))
        print(rows[-1], flush=True)
        done = now if now != -1 else done
        if now == -1:
            break
    t0 = time.time()
    subprocess.run([sys.executable, "-c", f"import jshear; jshear.sweep('meso', out={path!r}, "
                    f"**{KW!r})"], check=True)
    finish_s = time.time() - t0
    killed = jshear.load(path)
    whole_path = os.path.join(folder, "whole.h5")
    whole = jshear.sweep("meso", out=whole_path, **KW)
    bitwise = same(killed, whole)
    mb = os.path.getsize(whole_path) / 1e6
    t = whole.timing
    n_chunks = KW["n_blocks"] + 1  # and the warm-up chunk
    lines = [f"<!-- {SECTION}:start -->",
             "## Crash check of the sweep files (`python benchmarks/crash_check.py`)", "",
             f"{machine()}, {time.strftime('%Y-%m-%d')}. A meso sweep of 3 x 4 members with "
             f"{mb:.0f} MB of series in {KW['n_blocks']} chunks; each run of the same call is "
             f"stopped by the signal the moment its written-bytes counter moves (a kill "
             f"inside a write), then run again.", "",
             "| # | signal | inside a write | exit | chunks committed before | after | lost |",
             "|---|---|---|---|---|---|---|"]
    for k, r in enumerate(rows, 1):
        after = "finished" if r["after"] == -1 else r["after"]
        lines.append(f"| {k} | {r['signal']} | {'yes' if r['inside'] else 'no'} | {r['code']} "
                     f"| {r['before']} | {after} | {'LOST' if r['lost'] else 'no'} |")
    inside = sum(r["inside"] for r in rows if r["signal"] == "SIGKILL")
    term = [r for r in rows if r["signal"] == "SIGTERM"]
    lines += ["", f"- {inside} of {sum(r['signal'] == 'SIGKILL' for r in rows)} SIGKILLs "
              f"landed inside a write; every file left loaded, none lost a committed chunk "
              f"({sum(r['lost'] for r in rows)} lost).",
              f"- The SIGTERM: exit {term[0]['code'] if term else '-'}, the resume advice "
              f"said: {'yes' if term and term[0]['said'] else 'no'}.",
              f"- The finished file equals the uninterrupted sweep's bit for bit: "
              f"{'yes' if bitwise else 'NO'} (the last run took {finish_s:.0f} s).",
              f"- The commits' cost in the uninterrupted sweep: io {t['io_s']:.2f} s for "
              f"{n_chunks} chunk commits and the final file ({t['io_s'] / n_chunks * 1e3:.0f} ms "
              f"a chunk), against {t.get('run_s', 0):.1f} s of compute "
              f"({t['io_s'] / max(t.get('run_s', 1e-9), 1e-9):.1%}).",
              f"<!-- {SECTION}:end -->"]
    if args.against:
        mine, theirs = io_cost(None), io_cost(args.against)
        lines[-1:] = [
            f"- Against the in-place layout (`--against`, jshear of {args.against}; medians "
            f"of 5 runs each, fresh processes): io {theirs['io'] / n_chunks * 1e3:.1f} ms a "
            f"chunk there, {mine['io'] / n_chunks * 1e3:.1f} ms here (the commits' files, "
            f"fsyncs and the final file); the whole call {theirs['total']:.2f} s there, "
            f"{mine['total']:.2f} s here ({mine['total'] / theirs['total'] - 1:+.1%}).",
            lines[-1]]
    if args.publish:
        publish(SECTION, lines)
    else:
        print("\n".join(lines))
    if not bitwise or any(r["lost"] for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
