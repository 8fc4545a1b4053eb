"""Where one DEM step's time goes: one member of the benchmark's sheared packing
(`benchmarks/dem.py`'s `prepare`), one core, float64, min of 7 runs of 500 steps each:

  * the whole step as the sweep runs it (`System.batched_steps`, rebuilds included);
  * the contact step alone (`force_kick`: law on the pair list, sums, walls, status);
  * kick and drift alone;
  * a rebuild (neighbour list, rows, history, pair lists) done at every step;
  * the contact law alone on the pair list (`contact.pair_force`, its inputs gathered
    once), and the law with its inputs gathered from the grains at every step.

Writes the "dem-step" section of benchmarks/RESULTS.md.

    python benchmarks/dem_step.py      # ~2 min with dem.py's cached packings
"""

from __future__ import annotations

import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA, SCENES  # noqa: E402

STEPS = 500


def measure(n_grains, lx):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem import prepare
    from jshear import dem
    from jshear.dem.contact import pair_force
    prog, carry, _ = prepare(n_grains, lx, "float64")
    # The pure-JAX step (benchmarks/dem_kernel.py times the compiled kernel against it)
    cfg = dem.DemParams(n_grains=n_grains, lx=lx, duration=1.0, dtype="float64",
                        contact_kernel="jax").system()
    sys_ = dem.system(cfg)
    states, lists = carry.state, carry.contacts
    vw, drag = jnp.ones((1,)), jnp.zeros(())

    # One member's pair list and the grains' tables (walls: still, for this timing).
    s, ls = (jax.tree_util.tree_map(lambda x: x[0], t) for t in (states, lists))
    i, j, meff = ls.pair_i, ls.pair_j, ls.pair_meff
    valid = ls.pair_slot < s.partner.shape[0] * n_grains
    n_w = 2 * cfg.n_wall
    pos = jax.vmap(sys_.positions)(states)[0]
    vel = jnp.concatenate([s.vel, jnp.zeros((n_w, 2))])
    omega = jnp.concatenate([s.omega, jnp.zeros(n_w)])
    radius = jnp.concatenate([s.radius, jnp.full(n_w, cfg.wall_radius)])

    def law_inputs(pos):
        dx = pos[i, 0] - pos[j, 0]
        return [dx - lx * jnp.round(dx / lx), pos[i, 1] - pos[j, 1], vel[i, 0] - vel[j, 0],
                vel[i, 1] - vel[j, 1], omega[i], omega[j], radius[i], radius[j], meff]
    fixed = law_inputs(pos)

    def law(c, inputs):  # carries the history and the outputs, so nothing is hoisted
        fx, fz, lever, xi_x, xi_z, _, _ = pair_force(cfg.law, *inputs, c[0], c[1], cfg.dt,
                                                     valid)
        return xi_x, xi_z, fx, fz, lever
    zero = jnp.zeros_like(meff)
    law_carry = (s.xi[0], s.xi[1], zero, zero, zero)

    def looped(body):
        return jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, length=STEPS)[0])

    cases = {
        "whole step (batched_steps)": (jax.jit(lambda c: sys_.batched_steps(
            c, vw, drag, STEPS, lambda s, obs: obs["stress"])[0]), carry),
        "contact step (force_kick)": (looped(lambda s: jax.vmap(
            sys_.force_kick, (0, 0, None, 0))(s, vw, drag, lists)[0]), states),
        "kick and drift": (looped(lambda s: jax.vmap(
            sys_.kick_drift, (0, 0, None))(s, vw, drag)), states),
        "rebuild": (looped(lambda c: sys_.rebuild(c)), carry),
        "law alone": (looped(lambda c: law(c, fixed)), law_carry),
        "law with its input gathers": (looped(  # pos depends on the carry: gathered each step
            lambda c: law(c, law_inputs(pos + 0.0 * c[2][0]))), law_carry),
    }
    out = {}
    for name, (f, c0) in cases.items():
        jax.block_until_ready(f(c0))
        best = np.inf
        for _ in range(7):
            t = time.perf_counter()
            jax.block_until_ready(f(c0))
            best = min(best, time.perf_counter() - t)
        out[name] = best / STEPS * 1e6
    return dict(n=n_grains, us=out)


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        print(json.dumps(measure(int(sys.argv[2]), float(sys.argv[3]))))
        return
    from meso import machine, publish, run_json
    results = []
    for n, lx in SCENES:
        env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
        results.append(run_json(["taskset", "-c", "0", sys.executable, os.path.abspath(__file__),
                                 "--worker", str(n), str(lx)], env=env))
        print(results[-1], flush=True)
    names = list(results[0]["us"])
    lines = ["<!-- dem-step:start -->", "## One DEM step (`python benchmarks/dem_step.py`)", "",
             f"Machine: {machine()}; one core, float64, one member of `benchmarks/dem.py`'s "
             f"sheared packing at v_w = 1, min of 7 runs of {STEPS} steps; microseconds per "
             "step (the whole step includes its few rebuilds; the rebuild row is one done "
             "at every step; the law rows run `contact.pair_force` on the member's pair "
             "list, alone and with its inputs gathered from the grains).", "",
             "| grains | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for r in results:
        lines.append(f"| {r['n']} | " + " | ".join(f"{r['us'][k]:.0f}" for k in names) + " |")
    lines += ["", "<!-- dem-step:end -->"]
    publish("dem-step", lines)


if __name__ == "__main__":
    import jshear
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
