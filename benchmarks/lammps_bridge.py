"""The same prepared packings sheared in jshear and in LAMMPS (`jshear.lammps`):
the largest position difference of any grain over the first time units (from the same
start, every 0.16 time units), the first-window kinetic energies, and the means with
errors of a longer run of several packings. Writes the "LAMMPS bridge" section of
benchmarks/RESULTS.md. Needs the optional extra `lammps`.

    python benchmarks/lammps_bridge.py [--seeds 4] [--duration 40] [--discard 10]
"""

import argparse
import math
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def trajectory_rows(pk, vw, t_max, every=400):
    """(time, max |dx| over every grain and wall grain) from the same start."""
    from jshear import lammps as jl
    steps = every * int(math.ceil(t_max / pk.params.dt / every))
    with tempfile.TemporaryDirectory() as folder:
        jl.run(pk, vw, steps * pk.params.dt + pk.params.sample_every, folder=folder,
               dump_every=every, n_blocks=1)
        theirs = jl.read_dump(os.path.join(folder, jl.FILES["dump"]))
    ours = jl.jshear_trajectory(pk, vw, steps, every)
    F = len(ours["step"])
    d = theirs["pos"][:F] - ours["pos"]
    d[..., 0] -= pk.params.lx * np.round(d[..., 0] / pk.params.lx)
    err = np.abs(d).max(axis=(1, 2))
    mass = np.asarray(pk.state.mass)
    ekin = [(0.5 * np.sum(mass[:, None] * ours["vel"][k] ** 2),
             0.5 * np.sum(mass[:, None] * theirs["vel"][k] ** 2)) for k in range(F)]
    return ours["step"] * pk.params.dt, err, ekin


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--n-grains", type=int, default=150)
    ap.add_argument("--lx", type=float, default=10.0)
    ap.add_argument("--vw", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--discard", type=float, default=10.0)
    ap.add_argument("--t-trajectory", type=float, default=2.5)
    args = ap.parse_args()

    import jshear
    from jshear import lammps as jl
    from meso import machine, publish

    path = os.path.join(tempfile.mkdtemp(), "packings.h5")
    t0 = time.perf_counter()
    ours = jshear.sweep("dem", vw=[args.vw], seeds=args.seeds, n_grains=args.n_grains,
                        lx=args.lx, duration=args.duration, n_blocks=8, progress=False,
                        out=path)
    wall_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    theirs = jl.sweep(path, [args.vw], args.duration, n_blocks=8)
    wall_theirs = time.perf_counter() - t0
    pk = jl.read_packing(path, seed=0)
    times, err, ekin = trajectory_rows(pk, args.vw, args.t_trajectory)
    lmp = jl.open_lammps()
    version = lmp.version()
    lmp.close()

    p = pk.params
    gamma_n, t_c = p.collision()
    textbook, _ = jshear.dem.contact.collision(p.kn, math.pi / 8, p.restitution,
                                           limit_damping=False)
    within = times[err < 1e-8]
    lines = [
        "<!-- lammps:start -->",
        "## LAMMPS bridge (`python benchmarks/lammps_bridge.py`)",
        "",
        f"Machine: {machine()}; LAMMPS {version} (PyPI `lammps`, one MPI rank). "
        f"{args.seeds} packings of {p.n_grains} grains (lx = {p.lx}, {p.n_wall} grains "
        f"per wall, dt = {p.dt:.4g} = t_c / 50) prepared by jshear, sheared at v_w = "
        f"{args.vw} in both codes from the same packing. gamma_n = {gamma_n:.4f} "
        f"(jshear's: e = {p.restitution} exactly with limit_damping; the textbook formula "
        f"gives {textbook:.4f}). Wall contacts: m_eff = m_i in both (LAMMPS: the top wall "
        "is the `fix freeze` group, the bottom wall's grains weigh 2^66).",
        "",
        f"Trajectories from the same start (history zeroed, LAMMPS's setup forces), seed 0: "
        f"the largest difference of any grain's or wall grain's position (d):",
        "",
        "| time | max position difference | E_kin jshear (bulk, at that time) | E_kin LAMMPS |",
        "|---|---|---|---|",
    ]
    lines += [f"| {t:.3f} | {e:.2e} | {a:.6f} | {b:.6f} |"
              for t, e, (a, b) in zip(times, err, ekin)]
    lines += [
        "",
        f"Within 1e-8 d up to t = {within.max():.2f}; over the first 0.5 time units at most "
        f"{err[times <= 0.5 + 1e-9].max():.1e}. Beyond, the difference grows by chaos "
        f"(~10x per 0.2 time unit) from rounding (the two codes sum the contact forces in "
        f"different orders), with no jump.",
        "",
        f"Means over t in ({args.discard:g}, {args.duration:g}] of {args.seeds} packings "
        "(jshear's sweep shears them with their prepared history; the LAMMPS runs start "
        "it at zero), +- the combined standard error (seeds and 8 time blocks):",
        "",
        "| record | jshear | LAMMPS | difference / combined error |",
        "|---|---|---|---|",
    ]
    for name in ("stress", "ekin", "ekin_rot", "gap"):
        a, ea = ours.mean(name, args.discard)[0], ours.sem(name, args.discard)[0]
        b, eb = theirs.mean(name, args.discard)[0], theirs.sem(name, args.discard)[0]
        lines.append(f"| {name} | {a:.4f} +- {ea:.4f} | {b:.4f} +- {eb:.4f} | "
                     f"{(a - b) / math.hypot(ea, eb):+.2f} |")
    lines += [
        "",
        f"Wall time (whole calls, this machine shared with other work): jshear "
        f"{wall_ours:.0f} s (preparation included), LAMMPS {wall_theirs:.0f} s.",
        "",
        "<!-- lammps:end -->",
    ]
    publish("lammps", lines)


if __name__ == "__main__":
    main()
