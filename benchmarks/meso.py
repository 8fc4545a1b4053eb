"""Benchmark of the mesoscopic model: site-updates per second, jshear against numpy.

Runs on one core (the script re-runs itself under `taskset -c 0` with XLA's one-thread
flags), in one process:
  * jshear: 1024 lattices of L = 128, one compiled vmapped lax.scan (compile excluded);
    the same with the generator alone and without the cluster count (where the step's
    time goes); and `jshear.sweep` twice with the same static configuration: its run
    phase, and the whole call (compilation, I/O and checks included);
  * the speed reference: the fastest plain numpy we could write for the rule
    (`benchmarks/meso_lean.py`, how it was tuned is in its docstring), numpy's PCG64,
    the same batch and records (stress, n_failed, n_sb);
  * the plain reference of the tests (tests/reference/meso_numpy.py), for the record.
Then the error of the mean stress at Delta = 0.1 against wall time as seeds x steps grow.
Writes a markdown section to benchmarks/RESULTS.md (between markers) and prints it.

    python benchmarks/meso.py [--steps 2000] [--quick]
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jshear  # noqa: E402
from jshear import meso  # noqa: E402
from reference import meso_numpy  # noqa: E402


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__} on {jax.devices()[0].platform}"


ONE_CORE_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def bench_jshear(M, L, steps, delta, part="step"):
    """Site-updates/s of a compiled vmapped scan: the whole step ("step"), the step
    without the cluster count ("no_clusters"), or the generator alone ("rng")."""
    from jshear import random as jrandom
    model = meso.lattice_model(L)

    def run_one(key, d):
        state = model.init_fn(key)

        def body(s, _):
            if part == "rng":
                u = jrandom.uniform(s.key, s.step, L)  # every number used: none dropped
                return meso.MesoState(mu=s.mu, key=s.key, step=s.step + 1), jnp.max(u)
            s, rec = model.step_fn(s, d)
            if part == "no_clusters":
                return s, (rec.stress, rec.n_failed)
            return s, (rec.stress, rec.n_failed, rec.n_sb)
        return jax.lax.scan(body, state, length=steps)[1]

    keys = jax.random.split(jax.random.PRNGKey(0), M)
    deltas = jnp.full((M,), delta, jnp.float32)
    fn = jax.jit(jax.vmap(run_one)).lower(keys, deltas).compile()
    jax.block_until_ready(fn(keys, deltas))  # warm
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(fn(keys, deltas))
        best = min(best, time.perf_counter() - t)
    return M * L * steps / best


def bench_numpy_lean(M, L, steps, delta):
    from meso_lean import LeanMeso
    rng = np.random.default_rng(0)
    best = np.inf
    for _ in range(3):
        lean = LeanMeso(rng.random((M, L), dtype=np.float32), np.full(M, delta), rng)
        stress = np.empty((steps, M), np.float32)
        n_failed = np.empty((steps, M), np.int64)
        n_sb = np.empty((steps, M), np.int64)
        t = time.perf_counter()
        for i in range(steps):
            stress[i], n_failed[i], n_sb[i] = lean.step()
        best = min(best, time.perf_counter() - t)
    return M * L * steps / best


def bench_numpy(M, L, steps, delta):
    rng = np.random.default_rng(0)
    mu = rng.random((M, L), dtype=np.float32)
    d = np.full(M, delta, np.float32)
    best = np.inf
    for _ in range(2):
        t = time.perf_counter()
        for _ in range(steps):
            fresh = rng.random((M, L), dtype=np.float32)
            mu, stress, n_failed, n_sb = meso_numpy.step(mu, d, fresh)
        best = min(best, time.perf_counter() - t)
    return M * L * steps / best


def bench_sweep(M, L, steps, delta):
    """(run-phase rate, whole-call rate) of a first and a second identical sweep call."""
    out = []
    for seed in (0, 1):  # the second: other seeds' numbers, the same configuration
        t0 = time.perf_counter()
        res = jshear.sweep("meso", delta=[delta], seeds=M, seed=seed, L=L, steps=steps + 1,
                           burn_in=1, n_blocks=10, progress=False)
        wall = time.perf_counter() - t0
        t = res.timing
        out.append((t["run_site_updates"] / t["run_s"], M * L * steps / wall, t))
    return out


def error_vs_time(quick):
    rows = []
    grid = [(4, 5000), (8, 20000), (16, 50000), (32, 100000)]
    if quick:
        grid = grid[:2]
    for seeds, steps in grid:
        res = jshear.sweep("meso", delta=[0.1], seeds=seeds, L=80, steps=steps,
                           burn_in=steps // 10, progress=False)
        t = res.timing
        wall = t["run_s"] + t.get("burn_in_s", 0) + t["compile_s"] + t["io_s"]
        rows.append((seeds, steps, wall, float(res.mean("stress")[0]),
                     float(res.sem("stress")[0])))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if os.environ.get("JSHEAR_BENCH_PINNED") != "1":  # one core, as the reference
        env = dict(os.environ, JSHEAR_BENCH_PINNED="1", XLA_FLAGS=ONE_CORE_XLA)
        sys.exit(subprocess.call(["taskset", "-c", "0", sys.executable,
                                  os.path.abspath(__file__)] + sys.argv[1:], env=env))
    M, L, delta = 1024, 128, 0.1
    j = bench_jshear(M, L, args.steps, delta)
    j_rng = bench_jshear(M, L, args.steps, delta, part="rng")
    j_nc = bench_jshear(M, L, args.steps, delta, part="no_clusters")
    n = bench_numpy_lean(M, L, args.steps, delta)
    n_test = bench_numpy(M, L, max(100, args.steps // 4), delta)
    (s_run1, s_call1, t1), (s_run2, s_call2, t2) = bench_sweep(M, L, args.steps, delta)
    rows = error_vs_time(args.quick)
    lines = [
        "<!-- meso:start -->",
        "## Mesoscopic model (`python benchmarks/meso.py`)",
        "",
        f"Machine: {machine()}; one core (`taskset -c 0`, XLA one-thread flags) for every "
        f"row. Batch of {M} lattices, L = {L}, Delta = {delta}, float32, {args.steps} steps, "
        "records stress, n_failed, n_sb.",
        "",
        "| implementation | site-updates / s | ratio to the lean numpy |",
        "|---|---|---|",
        f"| jshear, compiled vmapped scan | {j:.3g} | {j / n:.2f} |",
        f"| ... without the cluster count (n_sb) | {j_nc:.3g} | {j_nc / n:.2f} |",
        f"| ... the generator alone (Philox, L numbers a lattice a step) | {j_rng:.3g} | "
        f"{j_rng / n:.2f} |",
        f"| jshear.sweep, first call: run phase | {s_run1:.3g} | {s_run1 / n:.2f} |",
        f"| jshear.sweep, first call: whole call (compile {t1['compile_s']:.2f} s, "
        f"{t1['compilations']} compilations) | {s_call1:.3g} | {s_call1 / n:.2f} |",
        f"| jshear.sweep, second call: run phase | {s_run2:.3g} | {s_run2 / n:.2f} |",
        f"| jshear.sweep, second call: whole call (compile {t2['compile_s']:.2f} s, "
        f"{t2['compilations']} compilations) | {s_call2:.3g} | {s_call2 / n:.2f} |",
        f"| lean batched numpy, PCG64 (`benchmarks/meso_lean.py`) | {n:.3g} | 1.00 |",
        f"| plain numpy of the tests (tests/reference/meso_numpy.py) | {n_test:.3g} | "
        f"{n_test / n:.2f} |",
        "",
        "Goal: the compiled run phase >= 3x the lean numpy, the whole sweep call "
        "(second call) >= 2x: "
        + ("**met**." if j >= 3 * n and s_call2 >= 2 * n
           else f"**not met** ({j / n:.2f}x and {s_call2 / n:.2f}x)."),
        "",
        "Error of the mean stress at Delta = 0.1 (L = 80) against wall time "
        "(compile + run + I/O, burn-in 10 %):",
        "",
        "| seeds | steps | wall s | mean stress | standard error |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c:.2f} | {d:.5f} | {e:.2e} |" for a, b, c, d, e in rows]
    lines += ["", "<!-- meso:end -->"]
    publish("meso", lines)


def run_json(cmd, env=None) -> dict:
    """Run a benchmark worker process; its last line of output, parsed as JSON."""
    run = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if run.returncode != 0:
        raise RuntimeError(run.stderr[-3000:])
    return json.loads(run.stdout.strip().splitlines()[-1])


def _git(*args) -> str:
    out = subprocess.run(["git", *args], cwd=HERE, capture_output=True, text=True)
    return out.stdout.strip() if out.returncode == 0 else ""


def uncommitted() -> list:
    """The tree's changes not committed (git status lines), RESULTS.md itself aside: the
    sections a run writes before this one are not the code that ran."""
    return [line for line in _git("status", "--porcelain", "--", "..").splitlines()
            if not line.endswith("benchmarks/RESULTS.md")]


def stamp() -> str:
    """The line that dates a section: today, the commit of the code that ran (and whether
    it had changes not committed) and the machine."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = " with uncommitted changes" if uncommitted() else ""
    return (f"Run {time.strftime('%Y-%m-%d')}, jshear at commit {commit}{dirty}, on "
            f"{machine()}.")


def stamped(lines) -> list:
    """`lines` with the `stamp()` line after the section's heading (the first "## ")."""
    at = next((i for i, line in enumerate(lines) if line.startswith("## ")), 0)
    return lines[:at + 1] + ["", stamp()] + lines[at + 1:]


def unpublishable() -> str | None:
    """Why a result may not go into RESULTS.md (None where it may): the tree has changes
    not committed (RESULTS.md itself aside), so no commit names the code that ran; or the
    package's compiled kernel was built from other sources than csrc/ holds (it is then
    refused, and the run measured the pure-JAX fallback)."""
    dirty = uncommitted()
    if dirty:
        return f"uncommitted changes ({dirty[0].strip()}, ...): commit first"
    from jshear.dem import kernel
    reason = kernel.unavailable_reason()
    if reason and "stale kernel" in reason:
        return reason
    return None


def publish(name, lines):
    """Print a section (a list of markdown lines, markers included), stamped with its
    date, commit and machine, and write it into benchmarks/RESULTS.md between its
    markers, unless `unpublishable()` says why not (then it is only printed, and the
    environment variable JSHEAR_BENCH_DRAFT=1 is what asked for that)."""
    text = "\n".join(stamped(lines))
    print(text)
    problem = unpublishable()
    if problem and os.environ.get("JSHEAR_BENCH_DRAFT") != "1":
        raise SystemExit(f"not written into RESULTS.md: {problem} (JSHEAR_BENCH_DRAFT=1 "
                         "prints a draft without writing it)")
    if problem:
        print(f"(a draft, not written into RESULTS.md: {problem})")
        return
    write_section(os.path.join(HERE, "RESULTS.md"), name, text)


def write_section(path, name, text):
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    old = open(path).read() if os.path.exists(path) else "# Benchmark results\n\n"
    found = (old.count(start), old.count(end))
    if found == (1, 1) and old.index(start) < old.index(end):
        new = old[:old.index(start)] + text + old[old.index(end) + len(end):]
    elif found == (0, 0):
        print(f"{path}: no section {name!r} yet, appended at the end")
        new = old.rstrip() + "\n\n" + text + "\n"
    else:
        raise ValueError(f"{path}: the markers of section {name!r} are broken ({found[0]} "
                         f"start and {found[1]} end markers); fix them by hand")
    with open(path, "w") as f:
        f.write(new)


if __name__ == "__main__":
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
