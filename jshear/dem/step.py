"""One DEM step: half kick and drift, the contact step, second half kick, status; and
`batched_steps`, the steps of a batch with the neighbour-list rebuilds between them.

Velocity Verlet as LAMMPS's nve/sphere (discs: I = m r^2 / 2): `kick_drift` (half kick
with the last forces, drift, walls moved), then at the new positions `contact_step`
(the contact forces from the pair list, `jshear.dem.contact`) and `force_kick` (second half
kick, top wall, status, the step's observables). `contact_step` is the seam where the
compiled kernel (`jshear.dem.kernel`, XLA FFI, CPU) stands in for the pure-JAX pair pass
(`jax_contact_step`, the reference), as `cfg.contact_kernel` asks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax_md import dataclasses

from jshear import status as jstatus
from jshear.dem.contact import pair_force
from jshear.dem import kernel
from jshear.dem.config import SystemConfig, carries_friction
from jshear.dem.geometry import box, min_image, positions, wall_velocity, wrap
from jshear.dem.pairs import padded, rebuild, row_sign
from jshear.dem.state import DemCarry


def row_sum(a):
    """Sum over the leading (neighbour-slot) axis, in slot order.

    Empty slots hold exact zeros, so the result depends only on the order of the real
    contacts, which sorted rows fix: the same whatever the slot positions, i.e. whenever
    the list was rebuilt and whatever else is in the batch. (A tree reduction would round
    differently when a rebuild shifts the slots, and granular packings amplify that.)
    """
    total = a[0]
    for s in range(1, a.shape[0]):
        total = total + a[s]
    return total


def top_accel(cfg: SystemConfig, state, drag):
    """The top wall's z acceleration: the grains' force, the load, the drag."""
    f = state.wall_force[1, 1] - cfg.pressure * cfg.lx - cfg.wall_mass * drag * state.top_vz
    return f / cfg.wall_mass


def moves_top(cfg: SystemConfig) -> bool:
    return bool(cfg.n_wall) and not cfg.fixed_top


def kick_drift(cfg: SystemConfig, state, vw, drag):
    """Half kick with the last forces, drift, walls moved (bottom +vw, top -vw in x; top
    in z by its velocity)."""
    dt, dtype = cfg.dt, jnp.dtype(cfg.dtype)
    vel = state.vel + (0.5 * dt) * state.force / state.mass[:, None]
    omega = state.omega + (0.5 * dt) * state.torque / state.inertia
    pos = wrap(state.pos + dt * vel, box(cfg))
    if moves_top(cfg):
        top_vz = state.top_vz + 0.5 * dt * top_accel(cfg, state, drag)
    else:
        top_vz = state.top_vz
    top_z = state.top_z + dt * top_vz
    offset = state.wall_offset + dt * jnp.stack([vw, -vw]).astype(dtype)
    return dataclasses.replace(state, pos=pos, vel=vel, omega=omega, top_z=top_z,
                               top_vz=top_vz, wall_offset=offset)


def partner_tables(cfg: SystemConfig, state, vw):
    """x, z, v_x, v_z, spin (None without friction) and radius of every bulk and
    wall grain `[n_total]` (walls: moving, not spinning)."""
    friction, nw, dtype = carries_friction(cfg), cfg.n_wall, jnp.dtype(cfg.dtype)
    pos_all = positions(cfg, state)
    if nw:
        vel_all = jnp.concatenate([state.vel, wall_velocity(cfg, state, vw)])
        zeros_w = jnp.zeros((2 * nw,), dtype)
        omega_all = jnp.concatenate([state.omega, zeros_w]) if friction else None
        radius_all = jnp.concatenate([state.radius, zeros_w + cfg.wall_radius])
    else:
        vel_all, omega_all, radius_all = state.vel, state.omega, state.radius
    return (pos_all[:, 0], pos_all[:, 1], vel_all[:, 0], vel_all[:, 1],
            omega_all if friction else None, radius_all)


def pair_terms(cfg: SystemConfig, state, i, j, valid, tables, xi_x, xi_z, meff):
    """The contact law between bulk grains i and partners j (index arrays of the same
    shape, effective masses meff), the partners read from `partner_tables`."""
    friction, side = carries_friction(cfg), box(cfg)
    xj, zj, vxj, vzj, omj, rj = (None if t is None else t[j] for t in tables)
    dx = min_image(state.pos[i, 0] - xj, side[0])
    dz = min_image(state.pos[i, 1] - zj, side[1])
    return pair_force(cfg.law, dx, dz, state.vel[i, 0] - vxj, state.vel[i, 1] - vzj,
                      state.omega[i] if friction else None, omj, state.radius[i],
                      rj, meff, xi_x, xi_z, cfg.dt, valid, friction=friction)


def contact_step(cfg: SystemConfig, state, vw, lists):
    """The contact forces of one member at its current positions: the compiled kernel
    or the pure-JAX step, as `cfg.contact_kernel` chooses (`kernel.uses_compiled`,
    decided at trace time). Both give the same results to rounding (1e-13 relative in
    float64); derivatives are always those of the pure-JAX step (a custom JVP).

    Returns: as `jax_contact_step`.
    """
    if kernel.uses_compiled(cfg.contact_kernel):
        return _compiled_contact_step(cfg, state, vw, lists)
    return jax_contact_step(cfg, state, vw, lists)


def compiled_contact_step(cfg: SystemConfig, state, vw, lists,
                          vmap_method: str = "broadcast_all"):
    """`jax_contact_step` by the compiled kernel (`kernel.contact_forces`): one call per
    step, the members of a vmapped batch looped over in C++ (vmap_method
    "broadcast_all", the default; why: docs/performance-work.md)."""
    friction, side = carries_friction(cfg), box(cfg)
    x, z, vx, vz, omega, radius = partner_tables(cfg, state, vw)
    force, torque, xi, wall_force, excess = kernel.contact_forces(
        cfg.law, cfg.dt, (side[0], side[1]), cfg.n_grains, cfg.n_wall, cfg.max_overlap,
        friction, x, z, vx, vz, radius, omega, lists.pair_i, lists.pair_j, lists.pair_meff,
        lists.pair_slot, state.xi if friction else None, state.partner.shape[-2],
        vmap_method=vmap_method)
    if not friction:
        torque, xi = state.torque, state.xi
    if not cfg.n_wall:
        wall_force = state.wall_force
    return force, torque, wall_force, xi, excess


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _compiled_contact_step(cfg, state, vw, lists):
    return compiled_contact_step(cfg, state, vw, lists)


@_compiled_contact_step.defjvp
def _compiled_contact_step_jvp(cfg, primals, tangents):
    # The kernel has no derivative rules: differentiate the pure-JAX step (the values
    # under differentiation are then its own).
    return jax.jvp(functools.partial(jax_contact_step, cfg), primals, tangents)


def jax_contact_step(cfg: SystemConfig, state, vw, lists):
    """The contact forces of one member at its current positions (pure JAX).

    The law runs once per pair, on the pair's own slot (the row of its lower index);
    each slot then reads its pair's results, with the reaction's sign from the higher
    index's side, and every row sums in partner order.

    Returns:
      (force `[n, 2]` contact force on each bulk grain, torque `[n]` (or the state's
      `[0]`), wall_force `[2, 2]` the grains' force on the bottom and top walls, xi the
      new history, excess_overlap: whether an overlap exceeds cfg.max_overlap).
    """
    friction, n = carries_friction(cfg), cfg.n_grains
    partner = state.partner
    valid = lists.pair_slot < partner.shape[0] * n
    tables = partner_tables(cfg, state, vw)
    xi_x, xi_z = (state.xi[0], state.xi[1]) if friction else (None, None)
    fx, fz, lever, xi_x, xi_z, overlap, _ = pair_terms(
        cfg, state, lists.pair_i, lists.pair_j, valid, tables, xi_x, xi_z, lists.pair_meff)

    # (padded's copy also keeps XLA from fusing the law into the gathers below,
    # which would run it once per slot, and several times)
    def per_slot(a):
        return padded(a)[lists.slot_pair]
    sign = row_sign(cfg, partner)
    if friction:
        xi = jnp.stack([xi_x, xi_z])
        torque = -state.radius * row_sum(per_slot(lever))
    else:
        xi, torque = state.xi, state.torque
    slot_fx, slot_fz = sign * per_slot(fx), sign * per_slot(fz)
    force = jnp.stack([row_sum(slot_fx), row_sum(slot_fz)], axis=-1)
    if cfg.n_wall:
        # The walls' reaction: minus the force on the bulk grains from each wall's
        # grains, summed per grain over its row in partner order (exact zeros in the
        # other slots), then over the grains: every term keeps its position whenever the
        # list was rebuilt. (A sum over a list of the wall pairs grouped the terms by
        # their place in it, which a rebuild shifts: a resumed run, whose list is fresh,
        # drifted from the uninterrupted one by rounding, then by chaos.)
        wall_force = -jnp.stack([wall_sums(cfg, partner, slot_fx),
                                 wall_sums(cfg, partner, slot_fz)], axis=-1)
    else:
        wall_force = state.wall_force
    return force, torque, wall_force, xi, jnp.any(overlap > cfg.max_overlap)


def wall_sums(cfg: SystemConfig, partner, slot_values):
    """`[2]` the sums of a per-slot quantity `[W, n]` over the slots whose partner is a
    grain of the bottom and of the top wall: per grain in slot order, then over grains
    (positions fixed by grain index, so the sum does not depend on the list's slots)."""
    n, nw = cfg.n_grains, cfg.n_wall
    on_bottom = (partner >= n) & (partner < n + nw)
    on_top = (partner >= n + nw) & (partner < n + 2 * nw)
    return jnp.stack([jnp.sum(row_sum(jnp.where(on, slot_values, 0.0)))
                      for on in (on_bottom, on_top)])


def kinetic_energy(state):
    """Translational and rotational kinetic energy of the bulk grains."""
    return (0.5 * jnp.sum(state.mass * jnp.sum(state.vel * state.vel, axis=-1)),
            0.5 * jnp.sum(state.inertia * state.omega * state.omega))


def status(cfg: SystemConfig, state, excess_overlap=None, energy=None):
    """The state's status code with this step's flags added. The finiteness test is
    that of the kinetic energy (`energy`: translational plus rotational, passed where
    it is computed anyway): it is finite where every velocity and spin is (a speed
    beyond ~1e150 counts as a blow-up too), and positions only move by velocities
    (one reduction instead of scans of pos, vel and omega)."""
    code = state.status
    if energy is None:
        energy = sum(kinetic_energy(state))
    finite = jnp.isfinite(energy) & jnp.isfinite(state.top_z)
    code = code | jnp.where(finite, 0, jstatus.NON_FINITE)
    if cfg.n_wall:
        z = state.pos[:, 1]
        escaped = jnp.any((z < cfg.z_bottom) | (z > state.top_z))
        code = code | jnp.where(escaped, jstatus.ESCAPED, 0)
    if excess_overlap is not None:
        code = code | jnp.where(excess_overlap, jstatus.EXCESS_OVERLAP, 0)
    return code.astype(jnp.int32)


def force_kick(cfg: SystemConfig, state, vw, drag, lists):
    """Contact forces at the new positions (velocities at the half step, as LAMMPS),
    drag, second half kick, top wall, status and the step's observables.

    Returns:
      (state, obs): obs the wall stresses, normal stress, kinetic energies and gap.
    """
    dt = cfg.dt
    force, torque, wall_force, xi, excess_overlap = contact_step(cfg, state, vw, lists)
    force = force - (state.mass * drag)[:, None] * state.vel
    vel = state.vel + (0.5 * dt) * force / state.mass[:, None]
    omega = state.omega + (0.5 * dt) * torque / state.inertia
    state = dataclasses.replace(state, force=force, torque=torque, wall_force=wall_force,
                                xi=xi, vel=vel, omega=omega, time=state.time + dt)
    if moves_top(cfg):
        state = dataclasses.replace(state, top_vz=state.top_vz + 0.5 * dt * top_accel(cfg, state, drag))
    ekin, ekin_rot = kinetic_energy(state)
    state = dataclasses.replace(state, status=status(cfg, state, excess_overlap,
                                                     ekin + ekin_rot))
    return state, observables(cfg, wall_force, ekin, ekin_rot, state.top_z)


def observables(cfg: SystemConfig, wall_force, ekin, ekin_rot, top_z) -> dict:
    """A step's observables from the walls' force `[..., 2, 2]`, the kinetic energies and
    the top wall's height (any leading shape): the wall stresses (shear force / (lx P)),
    their mean, the normal stress, the energies and the gap."""
    scale = 1.0 / (cfg.lx * cfg.pressure)
    obs = dict(
        stress_top=wall_force[..., 1, 0] * scale,
        stress_bottom=-wall_force[..., 0, 0] * scale,
        normal_stress=0.5 * (wall_force[..., 1, 1] - wall_force[..., 0, 1]) / cfg.lx,
        ekin=ekin, ekin_rot=ekin_rot, gap=top_z - cfg.z_bottom,
    )
    obs["stress"] = 0.5 * (obs["stress_top"] + obs["stress_bottom"])
    return obs


def drift(cfg: SystemConfig, carry: DemCarry, vw, drag):
    """The first half of a batch's step, and whether its list must be rebuilt (one
    decision for the batch: any particle moved more than skin/2)."""
    side = box(cfg)
    states = jax.vmap(lambda s, v: kick_drift(cfg, s, v, drag))(carry.state, vw)
    moved = (jax.vmap(lambda s: positions(cfg, s))(states)
             - carry.contacts.candidates.reference_position)
    moved_x, moved_z = min_image(moved[..., 0], side[0]), min_image(moved[..., 1], side[1])
    return (DemCarry(states, carry.contacts),
            jnp.any(moved_x * moved_x + moved_z * moved_z > (cfg.skin / 2) ** 2))


def batched_steps(cfg: SystemConfig, carry: DemCarry, vw, drag, n_steps: int, record):
    """n_steps steps of a batch: kick and drift, a rebuild where needed, forces and
    kick. The steps between two rebuilds run in an inner loop with no branch in it
    and the rebuild between two such loops: a `lax.cond` in every step, though
    rarely taken, costs on a CPU (its outputs get buffers of their own). The rebuild decision is
    taken once for the batch given, outside vmap (under vmap jax-md's per-member
    "rebuild if moved" would become "rebuild every step").

    Args:
      carry: DemCarry, after a whole step. vw: `[M]`. drag: scalar.
      n_steps: static, >= 1. record: `(states, obs) -> pytree`, each step's output.

    Returns:
      (carry, record's outputs stacked `[n_steps, ...]`).
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    carry, need = drift(cfg, carry, vw, drag)
    kick = jax.vmap(lambda s, v, ls: force_kick(cfg, s, v, drag, ls))
    shapes = jax.eval_shape(lambda c: record(*kick(c.state, vw, c.contacts)), carry)
    out = jax.tree_util.tree_map(lambda x: jnp.zeros((n_steps,) + x.shape, x.dtype), shapes)

    def finish(carry, t, out):
        """Forces and second half kick of step t; its record."""
        states, obs = kick(carry.state, vw, carry.contacts)
        out = jax.tree_util.tree_map(
            lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, t, 0), out,
            record(states, obs))
        return DemCarry(states, carry.contacts), out

    def steps_without_rebuild(c):
        carry, t, _, out = c
        carry, out = finish(carry, t, out)
        carry, need = drift(cfg, carry, vw, drag)
        return carry, t + 1, need, out

    def rebuild_then_steps(c):
        carry, t, need, out = c
        carry = jax.lax.cond(need, lambda c: rebuild(cfg, c), lambda c: c, carry)
        return jax.lax.while_loop(lambda c: (c[1] < n_steps - 1) & ~c[2],
                                  steps_without_rebuild, (carry, t, jnp.array(False), out))

    # Steps 0 .. n-2 finish in loops between rebuilds, and the last one after them
    # (with its rebuild, if it needs one, done by the outer loop), so that the carry
    # ends after a whole step: its next drift is the next call's first.
    carry, _, _, out = jax.lax.while_loop(
        lambda c: (c[1] < n_steps - 1) | c[2], rebuild_then_steps,
        (carry, jnp.int32(0), need, out))
    return finish(carry, n_steps - 1, out)
