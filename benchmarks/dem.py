"""Benchmark of the DEM engine: particle-steps per second in the shear scene, with LAMMPS.

For each scene (800 grains, lx = 20; 3200 grains, lx = 40) one packing is prepared
(relaxed under the pressure, then sheared for PRESHEAR time units, so that the timed
steps see a dense sheared packing's contacts), then sheared at v_w = 1:
  * jshear, one member and a batch of 8 (the same packing 8 times), on one core and on
    both, float64 (default) and float32, on the pure-JAX contact step and on the
    compiled kernel (`contact_kernel="jax"` / `"compiled"`); compile time excluded;
  * LAMMPS (`lammps[mpi]`, gran/hooke/history limit_damping, fix nve/sphere disc) on the
    same packing, same dt, one core: wall grains as two groups moved at -+v_w with fix
    move (the top wall at fixed height: pressure control costs nothing measurable); its
    own "Performance:" line is quoted, and its loop rate is the ratios' reference.
Each configuration runs in its own process (XLA's thread count is fixed at start), which
times both jshear paths and (on one core) LAMMPS in rounds, every case once a round, the
best round of each counting: a slow stretch of a shared machine hits them alike.
Writes a section of benchmarks/RESULTS.md and prints it.

    python benchmarks/dem.py [--steps 2000] [--quick] [--cores 1] [--section dem]

--cores 1: the one-core runs only; --section: the RESULTS.md section written (another name
keeps the "dem" section, e.g. for runs on a machine loaded by other jobs).
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

SCENES = [(800, 20.0), (3200, 40.0)]
ONE_CORE_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
# Timed runs per configuration, jshear and LAMMPS alike; the best counts. This VM's speed
# drifts by up to ~1.5x over seconds, so a best of 2 could catch a slow stretch.
REPEATS = 5


PRESHEAR = 2.0  # time units of shear before the timed steps


def prepare(n_grains, lx, dtype, contact_kernel="auto", skin=None, paths=None):
    """One packing, relaxed under the pressure and then sheared at v_w = 1 for PRESHEAR
    time units, so that the timed steps see a dense sheared packing's contacts (cached
    in the temp folder across the benchmark's processes). Prepared in float64; float32
    runs shear it rounded. skin: the program's (None: the default; a cached packing is
    given lists of that skin)."""
    import warnings

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jshear import dem
    from jshear.run.program import member_keys, member_params
    extra = {} if skin is None else {"skin": skin}
    walls = os.environ.get("DEM_BENCH_WALLS", "pressure")  # goal(): "fixed", as LAMMPS's
    if walls != "pressure":
        extra["walls"] = walls
    prog = dem.program(vw=[1.0], seeds=1, n_grains=n_grains, lx=lx, duration=1.0, n_blocks=1,
                       dtype=dtype, contact_kernel=contact_kernel, **extra, **(paths or {}))
    keys, params = member_keys(prog), member_params(prog, jnp.dtype(dtype))
    cache = os.path.join(tempfile.gettempdir(),
                         f"jshear-bench-sheared-{n_grains}-{lx:g}-float64.npz")
    if dtype != "float64" or paths:  # the float64 packing (rounded), on the sweep's paths
        prepare(n_grains, lx, "float64")
    if os.path.exists(cache) or skin is not None:
        if not os.path.exists(cache):
            prepare(n_grains, lx, "float64")
        with np.load(cache) as f:
            leaves = [f[f"arr_{i}"] for i in range(len(f.files))]
        leaves = [x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x for x in leaves]
        carry = prog.load_fn(leaves, keys, params)
        if walls == "fixed":  # the top wall held where the packing left it (as the sweep)
            from jax_md import dataclasses
            carry = dataclasses.replace(carry, state=dataclasses.replace(
                carry.state, top_vz=jnp.zeros_like(carry.state.top_vz)))
        return prog, carry, {}
    timing = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        carry = prog.init_fn(keys, params, timing)
    vw = jnp.ones((1,), jnp.dtype(dtype))
    n_rec = int(round(PRESHEAR / prog.time_per_record))
    carry, _ = jax.jit(lambda c: jax.lax.scan(lambda c, _: prog.record_fn(c, vw), c,
                                              length=n_rec))(carry)
    if int(np.asarray(carry.state.status).max()):
        carry = prog.hooks.grow_fn(carry)  # rows too narrow for the sheared packing: wider
    np.savez(cache, *[np.asarray(x) for x in jax.tree_util.tree_leaves(prog.save_fn(carry))])
    return prog, carry, timing


# The paths a worker can time: the pure-JAX step; the compiled kernel as a sweep runs it
# (the contact step, the rebuild and the steps between rebuilds compiled, the near list);
# the kernel with XLA's steps around it (a program made with `_compiled_steps=False`);
# and with the JAX rebuild as well (also `_compiled_rebuild=False`); the compiled steps
# testing every listed pair each step (no near list: `_near_margin=0`).
# "<path>@<skin>" runs a path with another neighbour-list skin.
PATH_KERNEL = {"jax": ("jax", {}),
               "compiled": ("compiled", {}),
               "compiled-xla-steps": ("compiled", {"_compiled_steps": False}),
               "compiled-jax-rebuild": ("compiled", {"_compiled_steps": False,
                                                     "_compiled_rebuild": False}),
               "compiled-whole-list": ("compiled", {"_near_margin": 0.0})}


def jshear_case(n_grains, lx, members, group, steps, dtype, path, vw=1.0):
    """A compiled chunk of `steps` steps as the sweep runs it, at wall speed `vw`: (run,
    finish), run() -> the seconds of one run (each run goes on from the last), finish()
    -> its facts."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jshear.run.devices import in_groups
    name, _, skin = path.partition("@")  # "compiled@0.2": the path at skin 0.2
    name, _, margin = name.partition("#")  # "compiled#0.02": at near-list margin 0.02
    contact_kernel, paths = PATH_KERNEL[name]
    if margin:
        paths = dict(paths, _near_margin=float(margin))
    prog, carry, _ = prepare(n_grains, lx, dtype, contact_kernel, float(skin) if skin else None,
                             paths)
    carry = jax.tree_util.tree_map(lambda x: jnp.repeat(x, members, axis=0), carry)
    vws = jnp.full((members,), vw, jnp.dtype(dtype))
    n_rec = max(1, steps // prog.steps_per_record)
    # As the sweep runs a chunk: members in groups (None: all vmapped together).
    chunk = in_groups(
        lambda c, v, _: jax.lax.scan(lambda c, _: prog.record_fn(c, v), c, length=n_rec),
        group, members, in_axes=(0, 0, None), out_axes=(0, 1))
    def compiled(carry):
        return jax.jit(lambda c: chunk(c, vws, None)).lower(carry).compile()
    f = compiled(carry)
    out = jax.block_until_ready(f(carry))[0]
    for _ in range(4):  # rows too narrow (a wider skin, a faster shear): wider, as the sweep
        if not int(np.asarray(out.state.status).max()):
            break
        carry = prog.hooks.grow_fn(carry)
        f = compiled(carry)
        out = jax.block_until_ready(f(carry))[0]
    state = {"carry": out}

    def run():
        t = time.perf_counter()
        state["carry"], _ = jax.block_until_ready(f(state["carry"]))
        return time.perf_counter() - t
    n_steps = n_rec * prog.steps_per_record

    def finish(best):
        c = state["carry"]
        return dict(rate=n_grains * members * n_steps / best,
                    status=int(np.asarray(c.state.status).max()), steps=n_steps,
                    width=int(c.state.partner.shape[-2]))
    return run, finish


def worker(n_grains, lx, members, group, steps, dtype, paths, with_lammps=(0.3,), vw=1.0):
    """The jshear paths (and LAMMPS) on one scene at wall speed `vw`, timed in rounds
    that run every case once (so that a slow stretch of a shared machine hits them
    alike); the best round of each counts."""
    import numpy as np
    cases = {path: jshear_case(n_grains, lx, members, group, steps, dtype, path, vw)
             for path in paths}
    for skin in with_lammps:  # LAMMPS at each of these neighbour skins
        lmp = lammps_case(n_grains, lx, steps, vw, skin)
        if lmp is not None:
            cases["lammps" if skin == 0.3 and len(with_lammps) == 1 else f"lammps@{skin:g}"] = lmp
    best = dict.fromkeys(cases, np.inf)
    for _ in range(REPEATS):
        for name, (run, _) in cases.items():
            best[name] = min(best[name], run())
    return {name: finish(best[name]) for name, (_, finish) in cases.items()}


def lammps_case(n_grains, lx, steps, vw=1.0, skin=0.3):
    """LAMMPS on the benchmark's packing, the walls moved at -+vw, neighbour skin `skin`
    (LAMMPS's default in lj units is 0.3): (run, finish) as `jshear_case`, or None
    without the lammps extra."""
    import jax
    import numpy as np

    from reference.lammps_ref import law_commands, open_lammps
    prog, carry, _ = prepare(n_grains, lx, "float64")
    state = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), carry.state)
    cfg = prog.config
    n_wall = cfg["n_wall"]
    walls = []
    for w, z in ((0, cfg["z_bottom"]), (1, float(state.top_z))):
        x = np.mod(state.wall_x0[w] + state.wall_offset[w], lx)
        walls += [(xi, z) for xi in x]
    log = tempfile.NamedTemporaryFile(suffix=".log", delete=False).name
    lmp = open_lammps(log)
    if lmp is None:
        return None
    box_z = cfg["z_bottom"] + float(state.top_z) + 10
    cmds = ["units lj", "dimension 2", "atom_style sphere", "boundary p p p",
            f"region box block 0 {lx!r} 0 {box_z!r} -0.5 0.5", "create_box 3 box",
            f"neighbor {skin!r} bin", "neigh_modify delay 0 every 1 check yes"]
    for cmd in cmds:
        lmp.command(cmd)
    for i in range(n_grains):
        lmp.command(f"create_atoms 1 single {float(state.pos[i, 0])!r} {float(state.pos[i, 1])!r} 0")
    for k, (x, z) in enumerate(walls):
        lmp.command(f"create_atoms {2 if k < n_wall else 3} single {float(x)!r} {float(z)!r} 0")
    for i in range(n_grains):
        lmp.command(f"set atom {i + 1} diameter {float(2 * state.radius[i])!r}")
        lmp.command(f"set atom {i + 1} mass {float(state.mass[i])!r}")
    lmp.command(f"set type 2*3 diameter {cfg['wall_grain_diameter']!r}")
    law = prog_law(prog)
    for cmd in law_commands(law, cfg["dt"]):
        lmp.command(cmd)
    for cmd in ["group bulk type 1", "group bottom type 2", "group top type 3",
                "fix 1 bulk nve/sphere disc", "fix 2 all enforce2d",
                f"fix 3 bottom move linear {vw!r} 0.0 0.0", f"fix 4 top move linear {-vw!r} 0.0 0.0",
                "thermo 1000000", "run 0"]:
        lmp.command(cmd)
    times = []

    def run():  # each run goes on from the last, as jshear's do
        t = time.perf_counter()
        lmp.command(f"run {steps}")
        times.append(time.perf_counter() - t)
        return times[-1]

    def finish(best):
        lmp.close()
        perf = re.findall(r"^Performance:.*$", open(log).read(), re.M)[-len(times):]
        k = int(np.argmin(times))
        line = perf[k] if len(perf) == len(times) else ""
        loop = re.search(r"([0-9.]+) timesteps/s", line)
        # LAMMPS's own loop rate (its Performance line: the run's loop, without setup)
        return dict(rate=n_grains * steps / best, performance=line,
                    loop_rate=n_grains * float(loop.group(1)) if loop else None)
    return run, finish


def prog_law(prog):
    from jshear.dem.contact import ContactLaw
    c = prog.config
    return ContactLaw(c["kn"], c["kt"], c["gamma_n"], c["gamma_t"], c["mu"], c["limit_damping"])


def spawn(args, one_core, script=None):
    """`script` (default this one) with `args` in a process of its own (on one core, with
    one-thread XLA, where `one_core`): the last line it prints, as JSON."""
    env = dict(os.environ)
    cmd = [sys.executable, os.path.abspath(script or __file__)] + args
    if one_core:
        env["XLA_FLAGS"] = ONE_CORE_XLA
        cmd = ["taskset", "-c", "0"] + cmd
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def machine():
    from meso import machine as m
    return m()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="800 grains only")
    ap.add_argument("--cores", default="1,2", help="comma-separated: 1, 2 or both")
    ap.add_argument("--section", default="dem", help="RESULTS.md section to write")
    ap.add_argument("--goal", action="store_true",
                    help="the four cases against LAMMPS only: measure (a) (section dem-goal: "
                         "float64, one core, 8 members at 800 grains and 2 at 3200, v_w = 1 "
                         "and 10), then measure (b) (section dem-sweep, benchmarks/dem_sweep.py)")
    ap.add_argument("--sweep", action="store_true",
                    help="measure (b) alone: the sweep as a user runs it against LAMMPS "
                         "(section dem-sweep, benchmarks/dem_sweep.py)")
    ap.add_argument("--skins", default=None,
                    help="comma-separated skins: the default skin's choice (section "
                         "dem-skin), the goal's cases on the kernel at each skin")
    ap.add_argument("--margins", default=None,
                    help="comma-separated near-list margins: the default margin's choice "
                         "(section dem-margin), the goal's cases at each, the wall fixed")
    ap.add_argument("--group", default="1", help="--skins, --margins: the member group "
                    "(1 or all)")
    ap.add_argument("--flat", action="store_true",
                    help="the cost per grain-step against size (section dem-flat): one "
                         "member at 800, 3200 and 12800 grains, v_w = 1, one core")
    ap.add_argument("--prepare", nargs=2, metavar=("N", "LX"),
                    help="(internal) prepare and cache the packing of N grains, lx LX")
    ap.add_argument("--flat-worker", action="store_true", help="(internal) --flat's rounds")
    ap.add_argument("--worker", nargs=8, metavar=("N", "LX", "MEMBERS", "GROUP", "DTYPE",
                                                  "PATHS", "LAMMPS", "VW"))
    args = ap.parse_args()
    if args.worker:
        n, lx, m, group, dtype, paths, with_lammps, vw = args.worker
        group = None if group == "all" else int(group)
        lammps_skins = ([0.3] if with_lammps == "1" else [] if with_lammps == "0"
                 else [float(x) for x in with_lammps.split(",")])
        print(json.dumps(worker(int(n), float(lx), int(m), group, args.steps, dtype,
                                paths.split(","), lammps_skins, float(vw))))
        return
    if args.prepare:
        prepare(int(args.prepare[0]), float(args.prepare[1]), "float64")
        return
    if args.flat_worker:
        print(json.dumps(flat_worker(args.steps)))
        return
    if args.flat:
        return flat(args.steps)
    if args.goal:
        goal(args.steps)
    if args.goal or args.sweep:
        return sweep_goal()
    if args.skins:
        return settings(args.steps, "skin", [float(x) for x in args.skins.split(",")],
                        args.group)
    if args.margins:
        return settings(args.steps, "margin", [float(x) for x in args.margins.split(",")],
                        args.group)

    load_before = f"{os.getloadavg()[0]:.2f}"
    scenes = SCENES[:1] if args.quick else SCENES
    cores = [c.strip() for c in args.cores.split(",")]
    from jshear.dem import kernel
    paths = ("jax", "compiled") if kernel.available() else ("jax",)
    rows = []
    for n, lx in scenes:
        for dtype in ("float64", "float32"):
            for members, group in ((1, "all"), (8, "1"), (8, "all")):
                for c in cores:
                    r = spawn(["--steps", str(args.steps), "--worker", str(n), str(lx),
                               str(members), group, dtype, ",".join(paths),
                               "1" if c == "1" else "0", "1.0"], c == "1")
                    rows.append((n, lx, dtype, members, group, c, r))
                    print(rows[-1], flush=True)

    command = " ".join(["python benchmarks/dem.py"] + sys.argv[1:])
    lines = ["<!-- dem:start -->", f"## DEM shear scene (`{command}`)", "",
             f"Machine: {machine()}. Shear at v_w = 1 of a relaxed packing already sheared "
             f"for {PRESHEAR:g} time units, dt = t_c/50, {args.steps} steps, compile excluded, "
             f"best of {REPEATS} runs (jshear and LAMMPS alike). "
             "Rates are bulk particle-steps per second; ratio = jshear / LAMMPS's own loop "
             "rate on one core (its Performance line's timesteps/s x bulk grains: the run's "
             "loop without its setup; the goal set for it is 1.5 at float64, 8 members, one "
             "core), same scene. A batch's members run one after another inside the compiled chunk "
             "(group 1, the sweep's default on a CPU) or all vmapped together (group all, "
             "its default on a GPU). JAX: the pure-JAX contact step; kernel: the compiled "
             "contact step (`contact_kernel=\"compiled\"`). Each one-core row is one process "
             "that times the JAX path, the kernel and LAMMPS in rounds (each round runs "
             "every case once, the best round of each counts), so that the machine's load "
             "hits them alike; its ratios are to that row's LAMMPS (two-core rows: to the "
             "scene's best one-core LAMMPS). "
             f"Load average (1 min, {os.cpu_count()} cores) before the runs: {load_before}, "
             f"after: {os.getloadavg()[0]:.2f}.", "",
             "| grains | lx | dtype | members | group | cores | JAX particle-steps/s | "
             "ratio to LAMMPS | kernel particle-steps/s | ratio to LAMMPS | kernel / JAX |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    lammps = {}
    for n, lx, *_, r in rows:
        if "lammps" in r:
            lammps.setdefault((n, lx), []).append(r["lammps"])

    def cell(r, ref):
        if r is None:
            return "n/a | n/a"
        flag = "" if r["status"] == 0 else f" (status {r['status']})"
        return f"{r['rate']:.3g}{flag} | " + (f"{r['rate'] / ref:.2f}" if ref else "n/a")
    for n, lx, dtype, m, group, cores, r in rows:
        scene_best = max((x["loop_rate"] or 0 for x in lammps.get((n, lx), [])), default=None)
        ref = r["lammps"]["loop_rate"] if "lammps" in r else scene_best
        ker = r.get("compiled")
        speedup = f"{ker['rate'] / r['jax']['rate']:.2f}" if ker else "n/a"
        lines.append(f"| {n} | {lx:g} | {dtype} | {m} | {group if m > 1 else '-'} | {cores} | "
                     f"{cell(r['jax'], ref)} | {cell(ker, ref)} | {speedup} |")
    lines += ["", "| grains | LAMMPS loop rate (1 core): best (range over the rows) | "
              "LAMMPS wall-clock rate, setup included: best | its Performance line (best) |",
              "|---|---|---|---|"]
    for n, lx in scenes:
        runs = lammps.get((n, lx))
        if runs:
            loops = [x["loop_rate"] or 0 for x in runs]
            top = runs[loops.index(max(loops))]
            lines.append(f"| {n} | {max(loops):.3g} ({min(loops):.3g} - {max(loops):.3g}) | "
                         f"{max(x['rate'] for x in runs):.3g} | `{top['performance']}` |")
        else:
            lines.append(f"| {n} | not run (lammps extra absent) | |")
    lines[0] = f"<!-- {args.section}:start -->"
    lines += ["", f"<!-- {args.section}:end -->"]
    from meso import publish
    publish(args.section, lines)


GOAL_CASES = [(800, 20.0, 8), (3200, 40.0, 2)]  # (grains, lx, members)
GOAL_PATHS = ("compiled", "compiled@0.6", "compiled-whole-list")
GOAL_LAMMPS_SKINS = (0.2, 0.3, 0.5)


def goal(steps):
    """The four cases against LAMMPS (800 and 3200 grains, v_w = 1 and 10): float64, one core, each row one process
    timing in rounds the kernel as the sweep runs it, two earlier states of the CPU path
    (GOAL_PATHS) and LAMMPS at each of GOAL_LAMMPS_SKINS, all at the same v_w on the same
    packing with the top wall at fixed height; members one at a time (group 1) and all
    vmapped. The ratios are to the best LAMMPS skin of the row. Writes dem-goal (measure
    (a) of the goal; `sweep_goal` is (b))."""
    load_before = os.getloadavg()[0]
    rows = []
    os.environ["DEM_BENCH_WALLS"] = "fixed"
    for n, lx, members in GOAL_CASES:
        for vw in (1.0, 10.0):
            for group in ("1", "all"):
                r = spawn(["--steps", str(steps), "--worker", str(n), str(lx), str(members),
                           group, "float64", ",".join(GOAL_PATHS),
                           ",".join(str(x) for x in GOAL_LAMMPS_SKINS), str(vw)], True)
                rows.append((n, members, vw, group, r))
                print(rows[-1], flush=True)
    command = " ".join(["python benchmarks/dem.py"] + sys.argv[1:])
    lines = ["<!-- dem-goal:start -->", f"## DEM against LAMMPS at v_w = 1 and 10 (`{command}`)",
             "", f"Machine: {machine()}; one core (`taskset -c 0`, one-thread XLA), float64, "
             f"{steps} steps a round, best of {REPEATS} rounds, compile excluded; each row is "
             "one process timing its cases in rounds (every case once a round). The packing "
             f"is `prepare`'s (relaxed, sheared {PRESHEAR:g} time units at v_w = 1), each "
             "round going on from the last, the top wall at fixed height in both codes "
             "(jshear `walls=\"fixed\"`, LAMMPS: fix move on both walls); both walls at "
             "-+v_w. LAMMPS (gran/hooke/history, nve/sphere disc, `neigh_modify delay 0 "
             "every 1 check yes`) runs at neighbour skins "
             + ", ".join(f"{x:g}" for x in GOAL_LAMMPS_SKINS) + " (0.3 is its lj default), "
             "and the ratios are to its best. Rates: bulk particle-steps per second. "
             "jshear: the kernel as a sweep runs it (contact step, rebuild and the steps "
             "between rebuilds compiled, with the near list), at the default skin and "
             "at skin 0.6; and at the default skin testing every listed pair each step "
             f"(no near list, `_near_margin=0`). Load average (1 min, {os.cpu_count()} cores): "
             f"{load_before:.2f} before, {os.getloadavg()[0]:.2f} after.", "",
             "| grains | members | v_w | group | jshear | ratio | skin 0.6 | ratio | "
             "no near list | ratio | LAMMPS best loop rate (skin) | LAMMPS at skin 0.3 | "
             "its Performance line (best) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, members, vw, group, r in rows:
        lmp = {k: v for k, v in r.items() if k.startswith("lammps")}
        best_key = max(lmp, key=lambda k: lmp[k]["loop_rate"] or 0)
        ref = lmp[best_key]["loop_rate"]
        flag = lambda x: "" if x["status"] == 0 else f" (status {x['status']})"  # noqa: E731
        cells = [f"{r[p]['rate']:.3g}{flag(r[p])} | {r[p]['rate'] / ref:.2f}" for p in GOAL_PATHS]
        lines.append(f"| {n} | {members} | {vw:g} | {group} | " + " | ".join(cells)
                     + f" | {ref:.3g} ({best_key.split('@')[1]}) | "
                     f"{lmp['lammps@0.3']['loop_rate']:.3g} | `{lmp[best_key]['performance']}` |")
    lines += ["", "<!-- dem-goal:end -->"]
    from meso import publish
    publish("dem-goal", lines)


FLAT_SIZES = [(800, 20.0), (3200, 40.0), (12800, 80.0)]


def flat_worker(steps):
    """--flat's rounds, in this (one-core) process: {grains: facts of jshear_case}."""
    import numpy as np
    cases = {n: jshear_case(n, lx, 1, 1, steps, "float64", "compiled", 1.0)
             for n, lx in FLAT_SIZES}
    best = dict.fromkeys(cases, np.inf)
    for _ in range(REPEATS):
        for n, (run, _) in cases.items():
            best[n] = min(best[n], run())
    return {n: finish(best[n]) for n, (_, finish) in cases.items()}


def flat(steps):
    """The cost per grain-step against size: one member, v_w = 1, the top wall fixed, the
    kernel as the sweep runs it, every size in one one-core process timed in rounds (the
    packings prepared first on every core). Writes the dem-flat section."""
    load_before = os.getloadavg()[0]
    os.environ["DEM_BENCH_WALLS"] = "fixed"
    for n, lx in FLAT_SIZES:  # the packings, on every core (cached)
        subprocess.run([sys.executable, os.path.abspath(__file__), "--prepare", str(n), str(lx)],
                       check=True, env=dict(os.environ))
    rows = spawn(["--steps", str(steps), "--flat-worker"], True)
    base = rows[str(FLAT_SIZES[0][0])]["rate"]
    command = " ".join(["python benchmarks/dem.py"] + sys.argv[1:])
    lines = ["<!-- dem-flat:start -->", f"## The cost per grain-step against size (`{command}`)",
             "", f"Machine: {machine()}; one core (`taskset -c 0`, one-thread XLA), float64, "
             "one member, v_w = 1, the top wall fixed (as `--goal`'s measure (a)), the "
             f"kernel as the sweep runs it; {steps} steps a round, best of {REPEATS} rounds, "
             "every size once a round; each packing `prepare`'s (relaxed, sheared "
             f"{PRESHEAR:g} time units). Load average (1 min, {os.cpu_count()} cores): "
             f"{load_before:.2f} before, {os.getloadavg()[0]:.2f} after.", "",
             "| grains | lx | bulk particle-steps/s | ns per grain-step | against 800 grains |",
             "|---|---|---|---|---|"]
    for n, lx in FLAT_SIZES:
        r = rows[str(n)]
        lines.append(f"| {n} | {lx:g} | {r['rate']:.3g} | {1e9 / r['rate']:.1f} | "
                     f"{base / r['rate']:.2f} |")
    lines += ["", "<!-- dem-flat:end -->"]
    from meso import publish
    publish("dem-flat", lines)


def sweep_goal():
    """Measure (b) of the goal (benchmarks/dem_sweep.py): each case in its own one-core
    process; writes the dem-sweep section."""
    import dem_sweep
    load_before = os.getloadavg()[0]
    script = os.path.join(HERE, "dem_sweep.py")
    rows = []
    for n, lx, seeds in dem_sweep.CASES:
        for vw in (1.0, 10.0):
            r = spawn([str(n), str(lx), str(seeds), str(vw)], True, script)
            rows.append((n, seeds, vw, r))
            print(rows[-1], flush=True)
    try:
        check = spawn(["--check"], True, script)
    except RuntimeError:
        check = None
    every = rows[0][3]["every"]
    d0, d1 = dem_sweep.DURATIONS
    lines = ["<!-- dem-sweep:start -->",
             "## The sweep as a user runs it, against LAMMPS (`python benchmarks/dem.py --sweep`)",
             "", f"Machine: {machine()}; one core (`taskset -c 0`, one-thread XLA), float64. "
             "Measure (b) of the DEM speed goal (benchmarks/dem_sweep.py): jshear's "
             "`jshear.sweep(\"dem\", ...)` from a packings file, pressure-controlled (the "
             f"default), its default records at sample_every = {dem_sweep.SAMPLE_EVERY:g} "
             "written to an HDF5 file; LAMMPS on the same packings, same law, dt and "
             "skins " + ", ".join(f"{x:g}" for x in dem_sweep.SKINS) + " (its best "
             "counts), the top wall by `fix aveforce` + `fix setforce` + `fix nve`, the "
             "same quantities by native computes and fix outputs sampled every "
             f"{every} steps (of a {rows[0][3]['n_sub']}-step window) into `fix ave/time` "
             "and `fix ave/chunk` window means. Rates (bulk particle-steps per second) "
             f"from the difference of {d0:g} and {d1:g} time units of shear (one "
             "compile, the packing's loading and LAMMPS's setup cancel), best of "
             f"{dem_sweep.ROUNDS} rounds, every case once a round. 800 grains: 8 seeds "
             "prepared by jshear; 3200: 2 seeds of the study's kept packings. Load average "
             f"(1 min, {os.cpu_count()} cores): {load_before:.2f} before, "
             f"{os.getloadavg()[0]:.2f} after.", "",
             "| grains | seeds | v_w | jshear | LAMMPS best (skin) | ratio | LAMMPS at "
             + ", ".join(f"{x:g}" for x in dem_sweep.SKINS) + " |", "|---|---|---|---|---|---|---|"]
    for n, seeds, vw, r in rows:
        lmp = {k: v for k, v in r["rates"].items() if k.startswith("lammps")}
        best = max(lmp, key=lmp.get)
        lines.append(f"| {n} | {seeds} | {vw:g} | {r['rates']['jshear']:.3g} | "
                     f"{lmp[best]:.3g} ({best.split('@')[1]}) | "
                     f"{r['rates']['jshear'] / lmp[best]:.2f} | "
                     + ", ".join(f"{lmp[f'lammps@{x:g}']:.3g}" for x in dem_sweep.SKINS) + " |")
    if check:
        worst = max(check["sampling"].values())
        lines += ["", f"Sampling every {check['every']} steps (LAMMPS, 800 grains, v_w = 10, "
                  f"{check['windows']} windows): the run's means of the wall forces, energies "
                  "and wall height differ from every-step sampling by at most "
                  f"{worst:.2f} standard errors of the mean ("
                  + ", ".join(f"{k} {v:.2f}" for k, v in check["sampling"].items())
                  + "). jshear's means of the same run (every step) against LAMMPS's, in "
                  "LAMMPS's standard errors: "
                  + ", ".join(f"{k} {v:+.2f}" for k, v in check["jshear_minus_lammps_in_sem"].items())
                  + " (E_kin " + f"{check['jshear']['ekin']:.4g} against {check['lammps']['ekin']:.4g}"
                  + "; the two runs start from the same packing and part as chaos grows; "
                  "LAMMPS's top wall takes m_eff = m_i m_w / (m_i + m_w) with its grains' "
                  "mass, jshear's m_i: jshear.lammps.scene's docstring).", ""]
    lines += ["", "<!-- dem-sweep:end -->"]
    from meso import publish
    publish("dem-sweep", lines)


# The settings --skins and --margins choose: (path of a value, RESULTS.md section, heading,
# a column's label, the top wall).
SETTINGS = {"skin": ("compiled@{:g}", "dem-skin", "The neighbour-list skin", "skin", "pressure"),
            "margin": ("compiled#{:g}", "dem-margin", "The near list's margin", "margin",
                       "fixed")}


def settings(steps, kind, values, group):
    """The goal's cases on the kernel at each value of a setting that doesn't change the
    trajectory (`SETTINGS`: the skin, the near list's margin), timed in rounds in one
    process per case; writes the setting's section."""
    fmt, section, heading, label, walls = SETTINGS[kind]
    load_before = os.getloadavg()[0]
    os.environ["DEM_BENCH_WALLS"] = walls
    paths = [fmt.format(v) for v in values]
    rows = []
    for n, lx, members in GOAL_CASES:
        for vw in (1.0, 10.0):
            r = spawn(["--steps", str(steps), "--worker", str(n), str(lx), str(members), group,
                       "float64", ",".join(paths), "0", str(vw)], True)
            rows.append((n, members, vw, r))
            print(rows[-1], flush=True)
    command = " ".join(["python benchmarks/dem.py"] + sys.argv[1:])
    lines = [f"<!-- {section}:start -->", f"## {heading} (`{command}`)", "",
             f"Machine: {machine()}; one core, float64, the kernel as the sweep runs it, "
             f"member group {group}, {steps} steps a round, best of {REPEATS} rounds "
             f"(each round runs every {label} once); the packing of `dem.py`'s goal cases, "
             f"the top wall {'fixed' if walls == 'fixed' else 'pressure-controlled'}, rows "
             "grown where a setting overflows them (width: slots per grain). Bulk "
             "particle-steps per second (width). Load average (1 min, "
             f"{os.cpu_count()} cores): {load_before:.2f} before, {os.getloadavg()[0]:.2f} after.",
             "", "| grains | members | v_w | " + " | ".join(f"{label} {v:g}" for v in values)
             + " | best |", "|---|---|---|" + "---|" * (len(values) + 1)]
    for n, members, vw, r in rows:
        rates = [r[p]["rate"] for p in paths]
        cells = [f"{r[p]['rate']:.3g} ({r[p]['width']})" for p in paths]
        lines.append(f"| {n} | {members} | {vw:g} | " + " | ".join(cells)
                     + f" | {values[rates.index(max(rates))]:g} |")
    lines += ["", f"<!-- {section}:end -->"]
    from meso import publish
    publish(section, lines)


if __name__ == "__main__":
    import jshear
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
