"""The goal's measure (b): the DEM sweep as a user runs it, against LAMMPS running the same
scene from the same packing as a good LAMMPS user would write it (`python
benchmarks/dem.py --goal` runs it after measure (a); `--sweep` runs it alone).

jshear: `jshear.sweep("dem", ...)` from a packings file, the pressure-controlled top wall
(the default), the default records (stress, energies, gap, inertial number, velocity
profile) at sample_every = 0.1, written to an HDF5 file. LAMMPS: the same packing, the
same contact law, dt and neighbour skin (its best of SKINS), the top wall's grains
integrated by `fix nve` under `fix aveforce` (each gets the wall's mean z force plus its
share of the load -P lx) and `fix setforce` (x force zero: the wall keeps -v_w), the
bottom wall moved by `fix move`; the same quantities through native computes and fix
outputs (`reduce sum fx fy` on the bottom wall, setforce's and aveforce's totals on the
top one, `ke`, `erotate/sphere`, `reduce min y`, a `chunk/atom bin/1d` velocity profile),
sampled every EVERY steps into window means by `fix ave/time` and `fix ave/chunk`.

Each code's rate is taken from the difference of two run lengths (DURATIONS): whatever a
run costs once (compilation, loading the packing, LAMMPS's setup) cancels. Both run in
one process on one core, in rounds (every case once a round, the best of each counting).

The packings: 800 grains (lx = 20), 8 seeds prepared by jshear (cached in the temp
folder); 3200 grains (lx = 40), 2 seeds from the study's kept packings
(studies/packings, 4 seeds of the same scene at mu = 0.3).
"""

import json
import math
import os
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = [(800, 20.0, 8), (3200, 40.0, 2)]  # (grains, lx, seeds)
SAMPLE_EVERY = 0.1
DURATIONS = (2.0, 8.0)  # time units; the rate from their difference (the later 6 past the start)
CHUNK = 0.5             # time units per chunk (the same program for both durations)
EVERY_TARGET = 20       # LAMMPS samples about every this many steps (a divisor of a window)
SKINS = (0.2, 0.3, 0.5)
ROUNDS = 5


def packings(n_grains, lx, seeds):
    """A packings file of the case (made once, cached in the temp folder)."""
    import jshear
    if n_grains == 3200:
        return os.path.join(ROOT, "studies", "packings", "dem40_packings.h5")
    path = os.path.join(tempfile.gettempdir(), f"jshear-bench-packings-{n_grains}-{seeds}.h5")
    if not os.path.exists(path):
        jshear.sweep("dem", vw=[1.0], seeds=seeds, n_grains=n_grains, lx=lx, duration=0.1,
                     sample_every=SAMPLE_EVERY, n_blocks=1, out=path + ".part",
                     progress=False)
        os.replace(path + ".part", path)
    return path


def every_of(n_sub):
    """LAMMPS's sampling interval: the divisor of the window's n_sub steps nearest to
    EVERY_TARGET (fix ave/time needs Nfreq a multiple of Nevery)."""
    divisors = [k for k in range(1, n_sub + 1) if n_sub % k == 0]
    return min(divisors, key=lambda k: (abs(k - EVERY_TARGET), k))


def jshear_case(n_grains, lx, seeds, vw, **extra):
    """(run(duration) -> seconds, steps(duration)) for the jshear sweep of the case
    (`extra`: more sweep keyword arguments)."""
    import jshear
    from jshear.dem import DemParams
    path = packings(n_grains, lx, seeds)
    out = os.path.join(tempfile.gettempdir(), f"jshear-bench-sweep-{os.getpid()}.h5")
    kw = dict(vw=[vw], seeds=seeds, n_grains=n_grains, lx=lx, sample_every=SAMPLE_EVERY,
              packings=path, **extra)

    def run(duration):
        t = time.perf_counter()
        jshear.sweep("dem", duration=duration, n_blocks=int(round(duration / CHUNK)),
                     out=out, overwrite=True, resume=False, progress=False, **kw)
        return time.perf_counter() - t

    def steps(duration):
        n_sub, n_rec = DemParams(n_grains=n_grains, lx=lx).record_counts(duration, SAMPLE_EVERY)
        return n_sub * n_rec
    return run, steps


def lammps_script(packing, vw, skin, every, n_sub, averages="series.txt",
                  profile="profile.txt", check_every=None):
    """The LAMMPS input of measure (b) for one packing: its commands up to `run` (the
    data file `packing.data` and `masses.txt` in the working folder)."""
    p = packing.params
    law = p.law()
    nw, load = p.n_wall, p.pressure * p.lx
    damping = " limit_damping" if p.limit_damping else ""
    num = repr
    lines = [
        "units lj", "dimension 2", "atom_style sphere", "boundary p f p", "atom_modify map array",
        "comm_modify vel yes", "read_data packing.data",
        "variable mass atomfile masses.txt", "set group all mass v_mass",
        "group bulk type 1", "group bottom type 2", "group top type 3",
        f"neighbor {num(float(skin))} bin",
        "neigh_modify delay 0 every 1 check yes exclude type 2 2 exclude type 3 3 "
        "exclude type 2 3",
        f"pair_style gran/hooke/history {num(float(law.kn))} {num(float(law.kt))} "
        f"{num(float(law.gamma_n))} {num(float(law.gamma_t))} {num(float(law.mu))} 1{damping}",
        "pair_coeff * *", f"timestep {num(float(p.dt))}",
        "fix bulk_nve bulk nve/sphere disc",
        f"fix bottom_move bottom move linear {num(float(vw))} 0 0",
        "fix top_nve top nve",
        f"fix top_load top aveforce NULL {num(-load / nw)} NULL",
        "fix top_x top setforce 0.0 NULL 0.0",
        "fix plane all enforce2d",
        "compute bottom_f bottom reduce sum fx fy",
        "compute ekin bulk ke",
        "compute ekin_rot bulk erotate/sphere",
        "compute top_y top reduce min y",
        f"compute layers bulk chunk/atom bin/1d y lower {num(float(p.profile_bin))} units box",
        "thermo 0", "thermo_style custom step"]
    values = "c_bottom_f[1] c_bottom_f[2] f_top_x[1] f_top_load[2] c_ekin c_ekin_rot c_top_y"
    for k, (ev, name) in enumerate([(every, averages)] + ([(check_every, "check.txt")]
                                                          if check_every else [])):
        lines.append(f"fix series{k} all ave/time {ev} {n_sub // ev} {n_sub} {values} "
                     f"file {name}")
    lines.append(f"fix profile bulk ave/chunk {every} {n_sub // every} {n_sub} layers vx "
                 f"file {profile}")
    return lines


def lammps_in(folder, packing, vw, script, *more):
    """A LAMMPS instance that ran `script` and `more` commands in `folder` (made, with the
    packing's data file and masses; LAMMPS's files are written there)."""
    from jshear.lammps import open_lammps
    from jshear.lammps.scene import write_data, write_masses
    os.makedirs(folder, exist_ok=True)
    write_data(os.path.join(folder, "packing.data"), packing, vw)
    write_masses(os.path.join(folder, "masses.txt"), packing)
    old = os.getcwd()
    os.chdir(folder)
    try:
        lmp = open_lammps()
        for cmd in list(script) + list(more):
            lmp.command(cmd)
    finally:
        os.chdir(old)
    return lmp


def lammps_cases(n_grains, lx, seeds, vw, skin, every, n_sub):
    """One LAMMPS instance per seed, set up; run(steps) -> seconds of `run steps` on all."""
    from jshear.lammps import read_packing
    path = packings(n_grains, lx, seeds)
    folder = tempfile.mkdtemp(prefix="jshear-bench-lammps-")
    instances = []
    for seed in range(seeds):
        packing = read_packing(path, seed)
        sub = os.path.join(folder, str(seed))
        lmp = lammps_in(sub, packing, vw, lammps_script(packing, vw, skin, every, n_sub),
                        "run 0")
        instances.append((sub, lmp))

    def run(steps):
        t = time.perf_counter()
        for sub, lmp in instances:
            old = os.getcwd()
            os.chdir(sub)
            try:
                lmp.command(f"run {steps}")
            finally:
                os.chdir(old)
        return time.perf_counter() - t
    return run


def worker(n_grains, lx, seeds, vw):
    """The case's rates: jshear's sweep and LAMMPS at each of SKINS, timed in ROUNDS
    rounds (each runs every case at both durations); the best time of each counts."""
    import jshear
    from jshear.dem import DemParams
    run_j, steps_of = jshear_case(n_grains, lx, seeds, vw)
    run_j(CHUNK)  # compiles the chunk's program (and prepares the packings file once)
    n_sub = DemParams(n_grains=n_grains, lx=lx).record_counts(1.0, SAMPLE_EVERY)[0]
    every = every_of(n_sub)
    steps = [steps_of(d) for d in DURATIONS]
    cases = {"jshear": lambda k: run_j(DURATIONS[k])}
    with jshear.x64():
        for skin in SKINS:
            run_l = lammps_cases(n_grains, lx, seeds, vw, skin, every, n_sub)
            cases[f"lammps@{skin:g}"] = lambda k, run_l=run_l: run_l(steps[k])
    best = {name: [math.inf, math.inf] for name in cases}
    for _ in range(ROUNDS):
        for name, run in cases.items():
            for k in range(2):
                best[name][k] = min(best[name][k], run(k))
    extra = n_grains * seeds * (steps[1] - steps[0])
    rates = {name: extra / (b[1] - b[0]) for name, b in best.items()}
    return dict(rates=rates, every=every, n_sub=n_sub, steps=steps,
                seconds={name: b for name, b in best.items()})


def check_every(n_grains=800, lx=20.0, vw=10.0, duration=20.0, skin=0.3):
    """Whether sampling every EVERY steps changes LAMMPS's window means: one run of the
    800-grain packing recording both every step and every EVERY steps; per quantity the
    largest |difference of the run's means| in units of the means' standard error (from
    the windows, taken as independent), and the same for jshear's sweep of that length
    against LAMMPS's every-step means."""
    import jshear
    from jshear.dem import DemParams
    from jshear.lammps import read_packing
    p = DemParams(n_grains=n_grains, lx=lx)
    n_sub, n_rec = p.record_counts(duration, SAMPLE_EVERY)
    every = every_of(n_sub)
    path = packings(n_grains, lx, 8)
    folder = tempfile.mkdtemp(prefix="jshear-bench-check-")
    with jshear.x64():
        packing = read_packing(path, 0)
        lmp = lammps_in(folder, packing, vw,
                        lammps_script(packing, vw, skin, every, n_sub, check_every=1),
                        f"run {n_sub * n_rec}")
    lmp.close()
    sampled = np.loadtxt(os.path.join(folder, "series.txt"))[:, 1:]
    full = np.loadtxt(os.path.join(folder, "check.txt"))[:, 1:]
    names = ["F_bottom_x", "F_bottom_z", "F_top_x", "F_top_z", "ekin", "ekin_rot", "top_y"]
    sem = full.std(axis=0, ddof=1) / math.sqrt(len(full))
    diff = np.abs(sampled.mean(axis=0) - full.mean(axis=0)) / np.where(sem > 0, sem, np.inf)
    res = jshear.sweep("dem", vw=[vw], seeds=1, n_grains=n_grains, lx=lx, duration=duration,
                       sample_every=SAMPLE_EVERY, n_blocks=10, packings=path, progress=False)
    jmean = {"ekin": float(np.asarray(res.data["ekin"]).mean()),
             "ekin_rot": float(np.asarray(res.data["ekin_rot"]).mean())}
    lam = {"ekin": full[:, 4], "ekin_rot": 1.25 * full[:, 5]}  # sphere inertia 2/5 -> disc 1/2
    vs_jshear = {k: (jmean[k] - v.mean()) / (v.std(ddof=1) / math.sqrt(len(v)))
                 for k, v in lam.items()}
    return dict(every=every, n_sub=n_sub, windows=int(len(full)),
                sampling={k: float(d) for k, d in zip(names, diff)},
                jshear_minus_lammps_in_sem={k: float(v) for k, v in vs_jshear.items()},
                jshear=jmean, lammps={k: float(v.mean()) for k, v in lam.items()})


if __name__ == "__main__":
    import sys
    if sys.argv[1] == "--check":
        print(json.dumps(check_every()))
    else:
        n, lx, seeds, vw = sys.argv[1:5]
        print(json.dumps(worker(int(n), float(lx), int(seeds), float(vw))))
