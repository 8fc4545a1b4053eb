"""The compiled contact kernel (jshear.kernel) against the pure-JAX contact step, on
`benchmarks/dem.py`'s sheared packing (800 grains), one core, best of REPEATS rounds (each
timing every case once, interleaved) of STEPS steps each, microseconds per step:

  * the contact part alone, its inputs fixed (the history carried): the JAX law with its
    gathers, slot-order row sums and wall sums, against the kernel call;
  * the contact step (`force_kick`: contact forces, drag, second half kick, energies,
    status, the wall's kick) in JAX against the same step with the kernel's forces;
  * the other parts of a step in JAX, for what else might pay in C++: kick and drift,
    a rebuild at every step, the whole step (batched_steps, its few rebuilds included);
  * batches of 1 and 8 members, vmap_method "broadcast_all" (a loop over the members in
    the C++ call) and "sequential" (XLA loops, one call per member);
  * how close the kernel's forces come to XLA's on the packing (largest difference
    relative to the largest force, and the fraction of bitwise-equal values).

    python benchmarks/dem_kernel.py [float64|float32] [members]   # one worker
    python benchmarks/dem_kernel.py                               # all, on core 1

JSHEAR_KERNEL_LIB picks another build of the kernel (e.g. -march=native) to compare.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from unittest import mock

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA  # noqa: E402

STEPS = int(os.environ.get("DEM_KERNEL_STEPS", 100))
REPEATS = int(os.environ.get("DEM_KERNEL_REPEATS", 25))
N_GRAINS, LX = 800, 20.0


def kernel_force_kick(sys_, cfg, vmap_method):
    """dem.system's force_kick with the contact part from the kernel (drag, kicks,
    energies and status as in JAX)."""
    import jax.numpy as jnp

    from jshear import dem, kernel
    n, nw, dt = cfg.n_grains, cfg.n_wall, cfg.dt
    friction = dem.carries_friction(cfg)
    dtype = jnp.dtype(cfg.dtype)

    def force_kick(state, vw, drag, lists):
        pos_all = sys_.positions(state)
        vb = jnp.stack([jnp.full((nw,), vw, dtype), jnp.zeros((nw,), dtype)], -1)
        vt = jnp.stack([jnp.full((nw,), -vw, dtype), jnp.full((nw,), state.top_vz, dtype)], -1)
        vel_all = jnp.concatenate([state.vel, vb, vt])
        zeros_w = jnp.zeros((2 * nw,), dtype)
        omega_all = jnp.concatenate([state.omega, zeros_w]) if friction else None
        radius_all = jnp.concatenate([state.radius, zeros_w + cfg.wall_radius])
        f, torque, xi, wall_force, excess = kernel.contact_forces(
            cfg.law, dt, (cfg.lx, cfg.box_z), n, nw, cfg.max_overlap, friction,
            pos_all[:, 0], pos_all[:, 1], vel_all[:, 0], vel_all[:, 1], radius_all,
            omega_all, lists.pair_i, lists.pair_j, lists.pair_meff, lists.pair_slot,
            state.xi if friction else None, state.partner, lists.slot_pair,
            vmap_method=vmap_method)
        force = f - (state.mass * drag)[:, None] * state.vel
        if not friction:
            torque, xi = state.torque, state.xi
        vel = state.vel + (0.5 * dt) * force / state.mass[:, None]
        omega = state.omega + (0.5 * dt) * torque / state.inertia
        state = dataclasses.replace(state, force=force, torque=torque, wall_force=wall_force,
                                    xi=xi, vel=vel, omega=omega, time=state.time + dt)
        if not cfg.fixed_top:
            fz = state.wall_force[1, 1] - cfg.pressure * cfg.lx - cfg.wall_mass * drag * state.top_vz
            state = dataclasses.replace(state, top_vz=state.top_vz + 0.5 * dt * fz / cfg.wall_mass)
        ekin = 0.5 * jnp.sum(state.mass * jnp.sum(state.vel * state.vel, axis=-1))
        ekin_rot = 0.5 * jnp.sum(state.inertia * state.omega * state.omega)
        state = dataclasses.replace(state, status=sys_.status(state, excess, ekin + ekin_rot))
        return state, dict(ekin=ekin, ekin_rot=ekin_rot, stress_top=wall_force[1, 0])
    return force_kick


def jax_contact(cfg):
    """The contact part of dem.forces() in JAX (as tests/test_kernel.py's reference): law
    with its gathers, row sums, wall sums (per grain, then over the grains)."""
    import jax
    import jax.numpy as jnp

    from jshear.contact import pair_force
    from jshear.dem import _padded, _row_sum
    n, nw = cfg.n_grains, cfg.n_wall
    box = (cfg.lx, cfg.box_z)

    def contact(tables, pairs, rows):
        x, z, vx, vz, radius, omega = tables
        pair_i, pair_j, meff, pair_slot, xi = pairs
        partner, slot_pair = rows
        valid = pair_slot < partner.shape[0] * n
        i, j = pair_i, pair_j
        dx, dz = x[i] - x[j], z[i] - z[j]
        dx = dx - box[0] * jnp.round(dx / box[0])
        dz = dz - box[1] * jnp.round(dz / box[1])
        fx, fz, lever, xi_x, xi_z, overlap, _ = pair_force(
            cfg.law, dx, dz, vx[i] - vx[j], vz[i] - vz[j], omega[i], omega[j], radius[i],
            radius[j], meff, xi[0], xi[1], cfg.dt, valid)
        sign = jnp.where(partner > jnp.arange(n), 1.0, -1.0).astype(x.dtype)
        sfx, sfz = sign * _padded(fx)[slot_pair], sign * _padded(fz)[slot_pair]
        force = jnp.stack([_row_sum(sfx), _row_sum(sfz)], axis=-1)
        torque = -radius[:n] * _row_sum(_padded(lever)[slot_pair])
        walls = []
        for lo, hi in ((n, n + nw), (n + nw, n + 2 * nw)):
            on = (partner >= lo) & (partner < hi)
            g = jnp.stack([_row_sum(jnp.where(on, sfx, 0.0)), _row_sum(jnp.where(on, sfz, 0.0))])
            walls.append(-jnp.sum(g, axis=1))  # (timing: XLA's sum; the kernel's is in order)
        return force, torque, jnp.stack([xi_x, xi_z]), jnp.stack(walls), jnp.any(overlap > cfg.max_overlap)
    return contact


def measure(dtype, members):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem import prepare
    from jshear import dem, kernel
    assert kernel.available(), kernel.unavailable_reason()
    with mock.patch.object(dem, "system", wraps=dem.system) as spy:
        prog, carry, _ = prepare(N_GRAINS, LX, dtype)
    cfg = spy.call_args_list[0].args[0]
    sys_ = dem.system(cfg)
    carry = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * members), carry)
    states, lists = carry
    vw, drag = jnp.ones((members,), dtype), jnp.zeros((), dtype)

    def looped(body):
        return jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, length=STEPS)[0])

    # Fixed inputs of the contact part (the history carried so that nothing is hoisted).
    n, nw = cfg.n_grains, cfg.n_wall

    def member_inputs(state, ls):
        pos_all = sys_.positions(state)
        vel_all = jnp.concatenate([state.vel, jnp.zeros((2 * nw, 2), dtype)])
        omega_all = jnp.concatenate([state.omega, jnp.zeros((2 * nw,), dtype)])
        radius_all = jnp.concatenate([state.radius, jnp.full((2 * nw,), cfg.wall_radius, dtype)])
        tables = (pos_all[:, 0], pos_all[:, 1], vel_all[:, 0], vel_all[:, 1], radius_all,
                  omega_all)
        return tables, (ls.pair_i, ls.pair_j, ls.pair_meff, ls.pair_slot), (state.partner, ls.slot_pair)
    tables, pairs4, rows = jax.vmap(member_inputs)(states, lists)
    contact_jax = jax.vmap(jax_contact(cfg))

    def contact_kernel(method):
        def one(t, p, r):
            return kernel.contact_forces(cfg.law, cfg.dt, (cfg.lx, cfg.box_z), n, nw,
                                         cfg.max_overlap, True, *t, *p, *r,
                                         vmap_method=method)
        return jax.vmap(one)

    def carried(fn):  # carry xi and the forces: each step depends on the last
        def body(c):
            xi, f = c
            out = fn((tables[0] + 0.0 * f[..., :1, 0],) + tables[1:], pairs4 + (xi,), rows)
            return out[2], out[0]
        return body
    c0 = (states.xi, states.force)
    fk_jax = jax.vmap(sys_.force_kick, (0, 0, None, 0))
    cases = {
        "contact part, JAX": (looped(carried(contact_jax)), c0),
        "contact part, kernel (broadcast_all)": (looped(carried(contact_kernel("broadcast_all"))), c0),
        "contact part, kernel (sequential)": (looped(carried(contact_kernel("sequential"))), c0),
        "force_kick, JAX": (looped(lambda s: fk_jax(s, vw, drag, lists)[0]), states),
    }
    for method in ("broadcast_all", "sequential"):
        fk = jax.vmap(kernel_force_kick(sys_, cfg, method), (0, 0, None, 0))
        cases[f"force_kick, kernel ({method})"] = (
            looped(lambda s, fk=fk: fk(s, vw, drag, lists)[0]), states)
    cases.update({
        "kick and drift": (looped(lambda s: jax.vmap(sys_.kick_drift, (0, 0, None))(s, vw, drag)), states),
        "rebuild (every step)": (looped(lambda c: sys_.rebuild(*c)), carry),
        "whole step, JAX (batched_steps)": (jax.jit(lambda c: sys_.batched_steps(
            c, vw, drag, STEPS, lambda s, obs: obs["stress"])[0]), carry),
    })
    # Interleaved (a round times every case once), best of the rounds: the cases see the
    # same load on a shared machine.
    for f, c in cases.values():
        jax.block_until_ready(f(c))
    best = dict.fromkeys(cases, np.inf)
    for _ in range(REPEATS):
        for name, (f, c) in cases.items():
            t = time.perf_counter()
            jax.block_until_ready(f(c))
            best[name] = min(best[name], time.perf_counter() - t)
    out = {name: t / STEPS * 1e6 for name, t in best.items()}

    # Agreement on the packing: one contact step, kernel against JAX.
    ref = jax.jit(contact_jax)(tables, pairs4 + (states.xi,), rows)
    got = jax.jit(contact_kernel("broadcast_all"))(tables, pairs4 + (states.xi,), rows)
    agree = {}
    for k, name in enumerate(("force", "torque", "xi")):
        a, b = np.asarray(got[k], np.float64), np.asarray(ref[k], np.float64)
        agree[name] = dict(rel=float(np.max(np.abs(a - b)) / np.max(np.abs(b))),
                           bitwise=float(np.mean(np.asarray(got[k]) == np.asarray(ref[k]))))
    pairs_valid = int(np.sum(np.asarray(lists.pair_slot[0]) < states.partner.shape[-2] * n))
    return dict(dtype=dtype, members=members, pairs=pairs_valid, us=out, agreement=agree,
                library=kernel.library_path())


def main():
    if len(sys.argv) >= 2 and sys.argv[1] == "--worker":
        print(json.dumps(measure(sys.argv[2], int(sys.argv[3]))))
        return
    configs = [(d, m) for d in ("float64", "float32") for m in (1, 8)]
    if len(sys.argv) >= 3:
        configs = [(sys.argv[1], int(sys.argv[2]))]
    env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
    for dtype, members in configs:
        run = subprocess.run(["taskset", "-c", "1", sys.executable, os.path.abspath(__file__),
                              "--worker", dtype, str(members)], capture_output=True, text=True,
                             env=env)
        if run.returncode != 0:
            raise RuntimeError(run.stderr[-3000:])
        r = json.loads(run.stdout.strip().splitlines()[-1])
        print(f"\n{dtype}, {members} member(s), {r['pairs']} pairs, {r['library']}")
        for k, v in r["us"].items():
            print(f"  {k:40s} {v:8.1f} us/step" + (f"  ({v / members:.1f} per member)"
                                                   if members > 1 else ""))
        for k, v in r["agreement"].items():
            print(f"  agreement {k:8s} max |diff|/max = {v['rel']:.2e}, bitwise equal "
                  f"{100 * v['bitwise']:.1f} %")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
