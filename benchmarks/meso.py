"""Benchmark of the mesoscopic model: site-updates per second, jshear against numpy.

Runs, in one process on the same cores:
  * jshear: 1024 lattices of L = 128, one compiled vmapped lax.scan (compile excluded),
    and the same through `jshear.sweep` (its own timing, I/O included);
  * the plain batched-numpy reference (tests/reference/meso_numpy.py) with numpy's
    generator, on the same 1024 x 128 batch.
Then the error of the mean stress at Delta = 0.1 against wall time as seeds x steps grow.
Writes a markdown section to benchmarks/RESULTS.md (between markers) and prints it.

    python benchmarks/meso.py [--steps 2000] [--quick]
"""

import argparse
import os
import platform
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


def bench_jshear(M, L, steps, delta):
    model = meso.lattice_model(L)

    def run_one(key, d):
        state = model.init_fn(key)
        def body(s, _):
            s, rec = model.step_fn(s, d)
            return s, (rec.stress, rec.n_sb)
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
    res = jshear.sweep("meso", delta=[delta], seeds=M, L=L, steps=steps + 1, burn_in=1,
                       n_blocks=10, progress=False)
    t = res.timing
    return t["run_site_updates"] / t["run_s"], t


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
    M, L, delta = 1024, 128, 0.1
    j = bench_jshear(M, L, args.steps, delta)
    n = bench_numpy(M, L, max(100, args.steps // 4), delta)
    s, _ = bench_sweep(M, L, args.steps, delta)
    rows = error_vs_time(args.quick)
    lines = [
        "<!-- meso:start -->",
        "## Mesoscopic model (`python benchmarks/meso.py`)",
        "",
        f"Machine: {machine()}. Batch of {M} lattices, L = {L}, Delta = {delta}, float32.",
        "",
        "| implementation | site-updates / s | ratio to numpy |",
        "|---|---|---|",
        f"| jshear, compiled vmapped scan | {j:.3g} | {j / n:.2f} |",
        f"| jshear.sweep (I/O, records, checks included) | {s:.3g} | {s / n:.2f} |",
        f"| plain batched numpy (tests/reference/meso_numpy.py) | {n:.3g} | 1.00 |",
        "",
        "Goal: jshear >= 3x the batched numpy reference: "
        + ("**met**." if j >= 3 * n else f"**not met** ({j / n:.2f}x)."),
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


def publish(name, lines):
    """Print a section (a list of markdown lines, markers included) and write it into
    benchmarks/RESULTS.md between its markers."""
    text = "\n".join(lines)
    print(text)
    write_section(os.path.join(HERE, "RESULTS.md"), name, text)


def write_section(path, name, text):
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    old = open(path).read() if os.path.exists(path) else "# Benchmark results\n\n"
    if start in old and end in old:
        new = old[:old.index(start)] + text + old[old.index(end) + len(end):]
    else:
        new = old.rstrip() + "\n\n" + text + "\n"
    with open(path, "w") as f:
        f.write(new)


if __name__ == "__main__":
    main()
