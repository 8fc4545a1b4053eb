"""Error against run time: the DEM's time step and dtype, and the statistics of seeds x
duration (DEM and mesoscopic model). Writes the "accuracy" section of
benchmarks/RESULTS.md and benchmarks/work_precision.png.

    python benchmarks/accuracy.py            # ~10 min on 2 cores

Statistics: the standard error of the mean stress against wall time as seeds and
duration grow, for the DEM and the mesoscopic model.

Discretisation: one packing (100 grains, lx = 8), sheared at v_w = 1 for 20 time units at
dt = t_c/10 ... t_c/200 in float64 and float32 against dt = t_c/400 in float64. The short
trajectory error is the largest grain displacement difference after 0.25 time units
(frames at the first chunk's end); the steady-state errors are |mean - reference mean| of
the stress and E_kin over the last 15 time units, next to their standard errors (a chaotic
packing's means differ by their statistical error even at equal dt).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import jshear  # noqa: E402
from meso import error_vs_time, machine, publish  # noqa: E402

SCENE = dict(n_grains=100, lx=8.0)
DURATION, DISCARD, N_BLOCKS = 20.0, 5.0, 80   # chunks of 0.25 time units


def _pos_error(frame, ref, lx):
    d = frame - ref
    d[..., 0] -= lx * np.round(d[..., 0] / lx)
    return float(np.max(np.hypot(d[..., 0], d[..., 1])))


def discretisation(tmp):
    pack = os.path.join(tmp, "pack.h5")
    jshear.sweep("dem", vw=[1.0], seeds=[0], duration=0.2, n_blocks=2, out=pack,
                 observables=["gap"], progress=False, **SCENE)
    t_c = jshear.load(pack).params["t_c"]
    runs = {}
    for frac, dtype in [(400, "float64")] + [(f, d) for d in ("float64", "float32")
                                              for f in (10, 20, 50, 100, 200)]:
        t0 = time.perf_counter()
        # sample_every = 2.5 t_c is a whole number of steps at every dt, so the frames of
        # all runs are at the same times.
        res = jshear.sweep("dem", vw=[1.0], seeds=[0], dt=t_c / frac, duration=DURATION,
                           sample_every=2.5 * t_c,
                           n_blocks=N_BLOCKS, frames=True, packings=pack, dtype=dtype,
                           observables=["stress", "ekin", "gap"], series=["stress", "ekin"],
                           progress=False, **SCENE)
        runs[(frac, dtype)] = (res, time.perf_counter() - t0)
        print(f"dt = t_c/{frac} {dtype}: {runs[(frac, dtype)][1]:.1f} s", flush=True)
    ref, _ = runs[(400, "float64")]
    rows = []
    for (frac, dtype), (res, wall) in runs.items():
        if (frac, dtype) == (400, "float64"):
            continue
        traj = _pos_error(res.frames["pos"][0, 0, 1], ref.frames["pos"][0, 0, 1], SCENE["lx"])
        errs = {}
        for name in ("stress", "ekin"):
            errs[name] = (abs(res.mean(name, DISCARD)[0] - ref.mean(name, DISCARD)[0]),
                          res.sem(name, DISCARD)[0])
        rows.append((frac, dtype, wall, traj, errs))
    return rows, ref, runs[(400, "float64")][1]


def statistics_dem(tmp):
    pack = os.path.join(tmp, "pack4.h5")
    jshear.sweep("dem", vw=[1.0], seeds=4, duration=0.2, n_blocks=2, out=pack,
                 observables=["gap"], progress=False, **SCENE)
    rows = []
    for seeds, duration in [(2, 10.0), (2, 40.0), (4, 10.0), (4, 40.0)]:
        t0 = time.perf_counter()
        res = jshear.sweep("dem", vw=[1.0], seeds=seeds, duration=duration, n_blocks=10,
                           packings=pack, observables=["stress"], progress=False, **SCENE)
        wall = time.perf_counter() - t0
        d = duration / 4
        rows.append((seeds, duration, wall, res.mean("stress", d)[0], res.sem("stress", d)[0]))
        print(f"DEM seeds {seeds} duration {duration}: {wall:.1f} s", flush=True)
    return rows


def plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
    for dtype, marker in (("float64", "o"), ("float32", "s")):
        sel = [r for r in rows if r[1] == dtype]
        wall = [r[2] for r in sel]
        a.loglog(wall, [r[3] for r in sel], marker=marker, label=dtype)
        b.loglog(wall, [r[4]["stress"][0] for r in sel], marker=marker, label=f"{dtype}: |error|")
        for r in sel:
            a.annotate(f"t_c/{r[0]}", (r[2], r[3]), fontsize=7)
    b.loglog([r[2] for r in rows if r[1] == "float64"],
             [r[4]["stress"][1] for r in rows if r[1] == "float64"], "k:", label="standard error")
    a.set_xlabel("wall s")
    a.set_ylabel("trajectory error after 0.25 (d)")
    b.set_xlabel("wall s")
    b.set_ylabel("mean stress error")
    a.legend(fontsize="small")
    b.legend(fontsize="small")
    fig.savefig(path, dpi=110)


def main():
    with tempfile.TemporaryDirectory() as tmp:
        rows, ref, ref_wall = discretisation(tmp)
        dem_stats = statistics_dem(tmp)
    meso_stats = error_vs_time(quick=False)
    plot(rows, os.path.join(HERE, "work_precision.png"))
    lines = [
        "<!-- accuracy:start -->",
        "## Error against run time (`python benchmarks/accuracy.py`)",
        "",
        f"Machine: {machine()}. DEM: 100 grains, lx = 8, v_w = 1, one packing sheared for "
        f"{DURATION:g} time units; reference dt = t_c/400 float64 ({ref_wall:.0f} s; mean stress "
        f"{ref.mean('stress', DISCARD)[0]:.4f}, E_kin {ref.mean('ekin', DISCARD)[0]:.4g}). "
        "Trajectory: largest position difference after 0.25 time units. Steady state: "
        f"|mean - reference| over t > {DISCARD:g}, with the run's own standard error.",
        "",
        "![work-precision](work_precision.png)",
        "",
        "| dt | dtype | wall s | trajectory error (d) | stress error | stress sem | E_kin error | E_kin sem |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for frac, dtype, wall, traj, errs in rows:
        lines.append(f"| t_c/{frac} | {dtype} | {wall:.1f} | {traj:.2e} | {errs['stress'][0]:.2e} | "
                     f"{errs['stress'][1]:.2e} | {errs['ekin'][0]:.2e} | {errs['ekin'][1]:.2e} |")
    lines += ["", "Statistics: standard error of the DEM mean stress (v_w = 1, first quarter "
              "discarded) against seeds x duration and wall time (the mesoscopic model's is in "
              "its section above); `jshear.plan(pilot, target_sem=...)` turns a pilot run into "
              "the seeds x duration a target needs:", "",
              "| seeds | duration | wall s | mean stress | standard error |", "|---|---|---|---|---|"]
    for seeds, duration, wall, mean, sem in dem_stats:
        lines.append(f"| {seeds} | {duration:g} | {wall:.1f} | {mean:.4f} | {sem:.2e} |")
    lines += ["", "The mesoscopic model's mean stress at Delta = 0.1 (L = 80), burn-in 10 %:", "",
              "| seeds | steps | wall s | mean stress | standard error |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c:.2f} | {d:.5f} | {e:.2e} |" for a, b, c, d, e in meso_stats]
    lines += ["", "<!-- accuracy:end -->"]
    publish("accuracy", lines)


if __name__ == "__main__":
    main()
