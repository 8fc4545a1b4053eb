"""Where a DEM step's time goes with the compiled contact kernel, against the pure-JAX
path: `benchmarks/dem.py`'s sheared packing (800 and 3200 grains), one core (`taskset`,
one-thread XLA), float64 and float32, batches of 1 and 8 members (one vmap), the cases
interleaved (each round times every case once, so that they see the same load on a
shared machine), best of REPEATS rounds of STEPS steps; microseconds per step:

  * the contact step alone (`step.jax_contact_step` / `step.compiled_contact_step`, the
    history and forces carried so that nothing is hoisted); the kernel under vmap
    "broadcast_all" (the members looped over in C++) and "sequential" (XLA's loop);
  * `force_kick` (contact step, drag, second half kick, energies, status, top wall);
  * the whole step (`batched_steps`, rebuilds included, recording the stress only), and
    the sweep's record interval (`record_fn`: the default records, velocity profile and
    shear bands included, per step);
  * kick and drift, and a rebuild done at every step (the JAX rebuild and the compiled
    one, the positions nudged so that XLA can't hoist the rebuild out of the loop);
  * how close the kernel's forces come to XLA's on the packing.

    python benchmarks/dem_kernel.py                        # all; writes RESULTS.md
                                                           # (between its markers)
    python benchmarks/dem_kernel.py --worker N LX DTYPE M  # one configuration (JSON)

JSHEAR_KERNEL_LIB picks another build of the kernel (e.g. built with JSHEAR_MARCH_NATIVE=1) to compare.
"""

from __future__ import annotations

import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA, SCENES  # noqa: E402

STEPS = int(os.environ.get("DEM_KERNEL_STEPS", 100))
REPEATS = int(os.environ.get("DEM_KERNEL_REPEATS", 15))
CORE = os.environ.get("DEM_KERNEL_CORE", "0")  # the core the workers are pinned to


def measure(n_grains, lx, dtype, members):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax_md import dataclasses

    from dem import prepare
    from jshear import dem
    from jshear.dem import kernel, step
    assert kernel.available(), kernel.unavailable_reason()
    _, carry, _ = prepare(n_grains, lx, dtype)
    progs = {name: prepare(n_grains, lx, dtype, path)[0]
             for name, path in (("JAX", "jax"), ("kernel", "compiled"))}
    cfg = dem.DemParams(n_grains=n_grains, lx=lx, duration=1.0, dtype=dtype).system()
    carry = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * members), carry)
    states, lists = carry.state, carry.contacts
    vw, drag = jnp.ones((members,), dtype), jnp.zeros((), dtype)
    paths = {"JAX": cfg._replace(contact_kernel="jax"),
             "kernel": cfg._replace(contact_kernel="compiled")}

    def looped(body):
        return jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, length=STEPS)[0])

    def contact(fn):  # carries the history and the forces: each step depends on the last
        def body(s):
            force, torque, wall_force, xi, _ = jax.vmap(fn)(s, vw, lists)
            return dataclasses.replace(s, pos=s.pos + 0.0 * force, xi=xi)
        return looped(body)
    cases = {
        "contact step, JAX": (contact(lambda s, v, ls: step.jax_contact_step(cfg, s, v, ls)),
                              states),
        "contact step, kernel (broadcast_all)": (contact(
            lambda s, v, ls: step.compiled_contact_step(cfg, s, v, ls)), states),
        "contact step, kernel (sequential)": (contact(
            lambda s, v, ls: step.compiled_contact_step(cfg, s, v, ls, "sequential")), states),
    }
    for name, c in paths.items():
        fk = jax.vmap(lambda s, v, ls, c=c: step.force_kick(c, s, v, drag, ls))
        cases[f"force_kick, {name}"] = (looped(lambda s, fk=fk: fk(s, vw, lists)[0]), states)
    for name, c in paths.items():
        cases[f"whole step, {name}"] = (jax.jit(lambda carry, c=c: step.batched_steps(
            c, carry, vw, drag, STEPS, lambda s, obs: obs["stress"])[0]), carry)
    n_sub = progs["JAX"].steps_per_record
    for name, prog in progs.items():  # one record interval of the sweep: every record
        cases[f"sweep's records, {name}"] = (
            jax.jit(lambda c, prog=prog: prog.record_fn(c, vw)[0]), carry)
    cases["kick and drift"] = (looped(lambda s: jax.vmap(
        lambda s, v: step.kick_drift(cfg, s, v, drag))(s, vw)), states)

    def nudged(rebuild):  # positions moved by a value XLA can't prove zero (it is): else
        def body(c):      # XLA hoists jax-md's update, which reads only them, out of the loop
            s = c.state
            bump = jnp.where(s.status[:, None, None] > 12345, 1e-3, 0.0)
            return rebuild(dataclasses.replace(c, state=dataclasses.replace(s, pos=s.pos + bump)))
        return looped(body)
    cases["rebuild (every step), JAX"] = (nudged(lambda c: dem.pairs.jax_rebuild(cfg, c)), carry)
    cases["rebuild (every step), compiled"] = (
        nudged(lambda c: dem.pairs.rebuild(paths["kernel"], c)), carry)
    for f, c in cases.values():
        jax.block_until_ready(f(c))
    best = dict.fromkeys(cases, np.inf)
    for _ in range(REPEATS):
        for name, (f, c) in cases.items():
            t = time.perf_counter()
            jax.block_until_ready(f(c))
            best[name] = min(best[name], time.perf_counter() - t)
    out = {name: t / (n_sub if name.startswith("sweep's") else STEPS) * 1e6
           for name, t in best.items()}

    ref = jax.jit(jax.vmap(lambda s, v, ls: step.jax_contact_step(cfg, s, v, ls)))(
        states, vw, lists)
    got = jax.jit(jax.vmap(lambda s, v, ls: step.compiled_contact_step(cfg, s, v, ls)))(
        states, vw, lists)
    agree = {}
    for k, name in ((0, "force"), (1, "torque"), (3, "xi")):
        a, b = np.asarray(got[k], np.float64), np.asarray(ref[k], np.float64)
        agree[name] = dict(rel=float(np.max(np.abs(a - b)) / np.max(np.abs(b))),
                           bitwise=float(np.mean(np.asarray(got[k]) == np.asarray(ref[k]))))
    pairs = int(np.sum(np.asarray(lists.pair_slot[0]) < states.partner.shape[-2] * n_grains))
    return dict(n=n_grains, dtype=dtype, members=members, pairs=pairs, us=out, agreement=agree)


SECTION = "dem-kernel"  # its markers in benchmarks/RESULTS.md: <!-- dem-kernel:start/end -->


def section(results, machine, load_before, load_after, cores):
    """The RESULTS.md section (markdown lines, markers included) of the workers' results
    (`measure`'s dicts, in run order)."""
    names = list(results[0]["us"])
    lines = [f"<!-- {SECTION}:start -->",
             "**The step's parts** (`python benchmarks/dem_kernel.py`)", "",
             f"Machine: {machine}; one core (`taskset -c {CORE}`, one-thread XLA), one vmap "
             f"over the members, cases interleaved, best of {REPEATS} rounds of {STEPS} steps; "
             "microseconds per step **per member**. Load average (1 min, "
             f"{cores} cores) {load_before:.2f} before, "
             f"{load_after:.2f} after: other jobs shared the machine.", "",
             "| grains | dtype | members | " + " | ".join(names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    for r in results:
        m = r["members"]
        lines.append(f"| {r['n']} | {r['dtype']} | {m} | "
                     + " | ".join(f"{r['us'][k] / m:.1f}" for k in names) + " |")
    lines += ["", "Agreement of the kernel's contact step with XLA's on the packing (max |diff| "
              "/ max |value|; fraction bitwise equal):", ""]
    for r in results:
        if r["members"] == 1:
            lines.append(f"- {r['n']} grains, {r['dtype']}, {r['pairs']} pairs: " + "; ".join(
                f"{k} {v['rel']:.1e} ({100 * v['bitwise']:.0f} % equal)"
                for k, v in r["agreement"].items()))
    lines += ["", f"<!-- {SECTION}:end -->"]
    return lines


def main():
    if len(sys.argv) == 6 and sys.argv[1] == "--worker":
        n, lx, dtype, m = sys.argv[2:]
        print(json.dumps(measure(int(n), float(lx), dtype, int(m))))
        return
    from meso import machine, publish, run_json
    env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
    load_before = os.getloadavg()[0]
    results = []
    for n, lx in SCENES:
        for dtype in ("float64", "float32"):
            for members in (1, 8):
                results.append(run_json(["taskset", "-c", CORE, sys.executable,
                                         os.path.abspath(__file__), "--worker", str(n), str(lx),
                                         dtype, str(members)], env=env))
                print(results[-1], flush=True)
    # Between its markers, in place of the last run's (the section "The compiled contact
    # kernel" of CHANGELOG.md's performance notes holds them).
    publish(SECTION, section(results, machine(), load_before, os.getloadavg()[0],
                             os.cpu_count()))


if __name__ == "__main__":
    main()
