"""Each pair once: what a half list would save on the DEM contact step (a measurement, not
the engine).

The engine evaluates the contact law on every grain's full row (`[W, n]` slots, each
pair twice, once from each side). This script times, on the benchmark's sheared packing
(`benchmarks/dem.py`'s `prepare`, one member, one core):

  * rows: the engine's law on the full rows, summed per grain (`System.pair_terms` with
    i = None, the engine's `_row_sum`), history carried: the engine's contact pass
    without the wall reaction;
  * pairs: the same law once per pair i < j from a flat list (capacity 1.2 x the pairs
    within reach), its force, and torque term gathered back into each grain's sorted row
    (the reaction with the opposite sign), summed in the same order, history carried
    per pair;
  * the engine's whole `force_kick` (both passes, status, records), for scale.

The flat list is built once on the host from the packing's rows (no rebuild: a
prototype of the pass, not of the list's maintenance). Rounds are interleaved and the
minimum kept (this VM's timing noise is +-30 % run to run). Forces of the two variants
are compared (zero history). Writes the "pairs" section of benchmarks/RESULTS.md.

    python benchmarks/pairs_once.py     # ~2 min with dem.py's cached packings, 1 core
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from unittest import mock

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA, SCENES  # noqa: E402

STEPS = 400
ROUNDS = 7


def flat_pairs(partner, n, n_total, capacity):
    """Pairs i < j of the sorted rows `[W, n]`, in (i, j) order, and for every slot the
    pair it reads (padding: `capacity`, a zero row) and the sign of its reaction."""
    import numpy as np
    pair_i, pair_j, index = [], [], {}
    for i in range(n):
        for j in partner[:, i]:
            if i < j < n_total:
                index[(i, int(j))] = len(pair_i)
                pair_i.append(i)
                pair_j.append(int(j))
    count = len(pair_i)
    slot_pair = np.full(partner.shape, capacity, np.int32)
    slot_sign = np.zeros(partner.shape)
    for s, i in zip(*np.nonzero(partner < n_total)):
        j = int(partner[s, i])
        slot_pair[s, i] = index[(i, j)] if j > i else index[(j, i)]
        slot_sign[s, i] = 1.0 if j > i else -1.0
    pad = capacity - count
    return (np.pad(pair_i, (0, pad)).astype(np.int32), np.pad(pair_j, (0, pad)).astype(np.int32),
            np.arange(capacity) < count, slot_pair, slot_sign, count)


def measure(n_grains, lx):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem import prepare
    from jshear import dem
    with mock.patch.object(dem, "system", wraps=dem.system) as spy:
        prog, carry, _ = prepare(n_grains, lx, "float64")
    cfg = spy.call_args_list[0].args[0]
    sys_ = dem.system(cfg)
    states, lists = carry
    state = jax.tree_util.tree_map(lambda x: x[0], states)
    wall_slot = lists.wall_slot[0]
    n, n_total = cfg.n_grains, cfg.n_grains + 2 * cfg.n_wall
    partner = np.asarray(state.partner)
    width = partner.shape[0]
    pairs_in_reach = int(np.sum((partner < n_total) & (partner > np.arange(n))))
    capacity = int(np.ceil(1.2 * pairs_in_reach))
    pair_i, pair_j, pair_valid, slot_pair, slot_sign, count = map(
        jnp.asarray, flat_pairs(partner, n, n_total, capacity))
    vw, drag = jnp.ones(()), jnp.zeros(())

    def kick(state, force, torque):
        return dataclasses.replace(state, vel=state.vel + 1e-12 * force,
                                   omega=state.omega + 1e-12 * torque)

    def rows(c):
        state, xi = c
        valid = state.partner < n_total
        j = jnp.where(valid, state.partner, 0)
        tables = sys_.partner_tables(state, vw)
        fx, fz, tq, xi_x, xi_z, _, _ = sys_.pair_terms(state, None, j, valid, tables,
                                                       xi[0], xi[1])
        force = jnp.stack([dem._row_sum(fx), dem._row_sum(fz)], axis=-1)
        torque = dem._row_sum(tq)
        return (kick(state, force, torque), jnp.stack([xi_x, xi_z])), (force, torque)

    def pairs(c):
        state, xi = c
        tables = sys_.partner_tables(state, vw)
        fx, fz, tq, xi_x, xi_z, _, _ = sys_.pair_terms(state, pair_i, pair_j, pair_valid,
                                                       tables, xi[0], xi[1])
        lever = tq / -state.radius[pair_i]   # torque on grain k of the pair: -R_k lever
        fx, fz, lever = (jnp.concatenate([a, jnp.zeros((1,), a.dtype)]) for a in (fx, fz, lever))
        force = jnp.stack([dem._row_sum(slot_sign * fx[slot_pair]),
                           dem._row_sum(slot_sign * fz[slot_pair])], axis=-1)
        torque = -state.radius * dem._row_sum(lever[slot_pair])
        return (kick(state, force, torque), jnp.stack([xi_x, xi_z])), (force, torque)

    def engine(c):
        state, xi = c
        return (sys_.force_kick(state, vw, drag, wall_slot)[0], xi), None

    variants = {"rows": (rows, state.xi), "pairs": (pairs, jnp.zeros((2, capacity))),
                "engine force_kick": (engine, state.xi)}
    compiled = {}
    for name, (fn, xi0) in variants.items():
        f = jax.jit(lambda c, fn=fn: jax.lax.scan(lambda c, _: (fn(c)[0], None), c,
                                                  length=STEPS)[0])
        compiled[name] = (f, (state, xi0))
        jax.block_until_ready(f((state, xi0)))
    best = {name: np.inf for name in variants}
    for _ in range(ROUNDS):
        for name, (f, c0) in compiled.items():
            t = time.perf_counter()
            jax.block_until_ready(f(c0))
            best[name] = min(best[name], (time.perf_counter() - t) / STEPS)
    zero = dict(rows=jnp.zeros_like(state.xi), pairs=jnp.zeros((2, capacity)))
    (f_rows, t_rows), (f_pairs, t_pairs) = (jax.jit(variants[k][0])((state, zero[k]))[1]
                                            for k in ("rows", "pairs"))
    return dict(n=n_grains, lx=lx, width=width, slots=width * n,
                in_reach=int(np.sum(partner < n_total)), pairs=pairs_in_reach,
                capacity=capacity, us={k: v * 1e6 for k, v in best.items()},
                force_diff=float(jnp.max(jnp.abs(f_rows - f_pairs)) / jnp.max(jnp.abs(f_rows))),
                torque_diff=float(jnp.max(jnp.abs(t_rows - t_pairs)) / jnp.max(jnp.abs(t_rows))))


def main():
    import json
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        print(json.dumps(measure(int(sys.argv[2]), float(sys.argv[3]))))
        return
    from meso import machine, publish
    results = []
    for n, lx in SCENES:
        env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
        out = subprocess.run(["taskset", "-c", "0", sys.executable, os.path.abspath(__file__),
                              "--worker", str(n), str(lx)],
                             capture_output=True, text=True, env=env)
        if out.returncode != 0:
            raise RuntimeError(out.stderr[-3000:])
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(results[-1], flush=True)
    lines = ["<!-- pairs:start -->", "## Each pair once (`python benchmarks/pairs_once.py`)", "",
             f"Machine: {machine()}; one core, float64, one member, the sheared packing of "
             f"`benchmarks/dem.py`, {STEPS} steps, min of {ROUNDS} interleaved rounds. "
             "rows: the engine's law on full rows (each pair twice) and row sums; pairs: the "
             "law once per pair i < j from a flat list (1.2x capacity), results gathered "
             "back into the sorted rows (a prototype: the list is built once, not "
             "maintained); force_kick: the engine's whole contact step, for scale.", "",
             "| grains | slots (W x n) | in reach | pairs i < j | rows us/step | pairs us/step "
             "| rows / pairs | engine force_kick us/step | max force difference (relative) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        us = r["us"]
        lines.append(f"| {r['n']} | {r['slots']} | {r['in_reach']} | {r['pairs']} | "
                     f"{us['rows']:.0f} | {us['pairs']:.0f} | {us['rows'] / us['pairs']:.2f} | "
                     f"{us['engine force_kick']:.0f} | {r['force_diff']:.1e} |")
    lines += ["", "<!-- pairs:end -->"]
    publish("pairs", lines)


if __name__ == "__main__":
    main()
