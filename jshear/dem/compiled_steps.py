"""The shear steps between two neighbour-list rebuilds as one compiled call on the CPU
(csrc/dem_steps.cc through XLA's FFI): `steps` is what `jshear.dem.step.batched_steps`
does for the sweep's records, with the records' per-step values (the walls' force, the
energies, the top wall's height, the velocity profile's binned sums) as its output.

Why: with the contact step and the rebuild compiled, what XLA ran around them (kicks,
drift, the rebuild test, energies, status, the records, the loop and its copies) was
21 % of a step at 800 grains and 31 % at 3200 on a CPU; with this call a step costs
0.85x and 0.82x (benchmarks/RESULTS.md, "The neighbour-list rebuild"). Here each member runs
in C++ from its step t until its list must be rebuilt or the chunk is done; the loop
around the calls rebuilds (`jshear.dem.pairs.rebuild`) and calls again. Each member has
its own rebuilds (a batch rebuilds all its members when any needs it; the forces' partner
order makes a trajectory independent of when that happens).

It runs where the contact step takes the compiled kernel (`kernel.uses_compiled`), the
handler is found (the kernel's shared object, built with csrc/dem_steps.cc) and the
system's `SystemConfig.compiled_steps` is True (the default; False, for comparisons,
keeps XLA's steps around the compiled contact step: `jshear.dem.program(
_compiled_steps=False)`). The choice is part of the static configuration, and so of every
compiled program's key. Under differentiation the reference (`reference_steps`, the
pure-JAX batched_steps) is differentiated.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses

from jshear import observables
from jshear import status as jstatus
from jshear.dem import kernel
from jshear.dem.config import SystemConfig, carries_friction
from jshear.dem.pairs import rebuild
from jshear.dem.state import DemCarry
from jshear.dem.step import batched_steps

TARGET = "jshear_dem_steps"
_SYMBOL = "JshearDemSteps"
N_ROW = 7  # per step: wall force (bottom x, z, top x, z), ekin, ekin_rot, top_z

# The state's leaves the handler updates in place, in its order (its outputs alias them).
UPDATED = ("pos", "vel", "omega", "force", "torque", "wall_offset", "top_z", "top_vz",
           "time", "wall_force", "xi", "status")


_HANDLER = kernel.Companion(TARGET, _SYMBOL, "csrc/dem_steps.cc")


def available() -> bool:
    """Whether the compiled steps loaded and are registered with XLA (CPU only)."""
    return _HANDLER.available()


def unavailable_reason() -> str | None:
    """Why `available()` is False (None where it is True)."""
    return _HANDLER.unavailable_reason()


def uses_compiled(cfg: SystemConfig) -> bool:
    """Whether a chunk's steps take the compiled call: the contact step does
    (`kernel.uses_compiled`), `cfg.compiled_steps` and the handler is available."""
    return (cfg.compiled_steps and kernel.uses_compiled(cfg.contact_kernel)
            and available())


def _call(cfg: SystemConfig, drag: float, n_steps: int, n_bins: int, with_profile: bool,
          states, lists, vw, t, need, rows, profile):
    if not available():
        raise RuntimeError(f"jshear compiled steps unavailable: {unavailable_reason()}")
    law, friction = cfg.law, carries_friction(cfg)
    updated = [getattr(states, name) for name in UPDATED] + [t, need, rows, profile]
    inputs = updated + [states.radius, states.mass, states.inertia, states.wall_x0,
                        lists.pair_i, lists.pair_j, lists.pair_slot, lists.pair_meff,
                        lists.candidates.reference_position, vw]
    out_types = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in updated]
    call = jax.ffi.ffi_call(TARGET, out_types, vmap_method="broadcast_all",
                            input_output_aliases={k: k for k in range(len(updated))})
    f64 = np.float64
    law_attrs = kernel.law_attributes(law, cfg.dt, (cfg.lx, cfg.box_z), cfg.max_overlap,
                                      cfg.n_wall, friction, states.partner.shape[-2])
    return call(*inputs, law=law_attrs, n_steps=np.int64(n_steps),
                n_bins=np.int64(n_bins), with_profile=bool(with_profile),
                pressure=f64(cfg.pressure), wall_mass=f64(cfg.wall_mass),
                z_bottom=f64(cfg.z_bottom), wall_radius=f64(cfg.wall_radius),
                skin=f64(cfg.skin), drag=f64(drag),
                moves_top=bool(cfg.n_wall) and not cfg.fixed_top,
                margin=f64(cfg.near_margin),
                bit_non_finite=np.int64(jstatus.NON_FINITE),
                bit_escaped=np.int64(jstatus.ESCAPED),
                bit_excess=np.int64(jstatus.EXCESS_OVERLAP))


def _run_compiled(cfg: SystemConfig, drag: float, n_steps: int, n_bins: int, carry: DemCarry,
                  vw):
    states = carry.state
    m, dtype = states.pos.shape[0], states.pos.dtype
    with_profile = n_bins > 0
    rows = jnp.zeros((m, n_steps, N_ROW), dtype)
    profile = jnp.zeros((m, n_steps, 2, max(n_bins, 1)), dtype)
    t = jnp.zeros((m,), jnp.int32)
    # A member that needs a list is drifted (its list is rebuilt before its next call);
    # one that does not is after a whole step (its next is a drift), or done.
    need = jnp.zeros((m,), jnp.bool_)
    vw = jnp.asarray(vw, dtype)

    def body(c):
        carry, t, need, rows, profile = c
        carry = jax.lax.cond(jnp.any(need), lambda c: rebuild(cfg, c), lambda c: c, carry)
        outs = _call(cfg, drag, n_steps, max(n_bins, 1), with_profile, carry.state,
                     carry.contacts, vw, t, need, rows, profile)
        k = len(UPDATED)
        states = dataclasses.replace(carry.state, **dict(zip(UPDATED, outs[:k])))
        t, need, rows, profile = outs[k:]
        return DemCarry(states, carry.contacts), t, need, rows, profile

    carry, _, _, rows, profile = jax.lax.while_loop(
        lambda c: jnp.any(c[1] < n_steps), body, (carry, t, need, rows, profile))
    rows = jnp.swapaxes(rows, 0, 1)
    return carry, rows, (jnp.swapaxes(profile, 0, 1) if with_profile else None)


def reference_steps(cfg: SystemConfig, drag: float, n_steps: int, n_bins: int,
                    carry: DemCarry, vw):
    """`steps` by `jshear.dem.step.batched_steps` (the reference, and the derivative
    path)."""
    def record(st, obs):
        wall = st.wall_force.reshape(st.wall_force.shape[:-2] + (4,))
        row = jnp.concatenate([wall, jnp.stack([obs["ekin"], obs["ekin_rot"], st.top_z],
                                               axis=-1)], axis=-1)
        if not n_bins:
            return row, None
        z_lo = cfg.z_bottom + cfg.wall_radius
        vx_sum, count = jax.vmap(observables.profile_sums, (0, 0, None, 0, None))(
            st.pos[..., 1], st.vel[..., 0], z_lo, st.top_z - cfg.wall_radius, n_bins)
        return row, jnp.stack([vx_sum, count], axis=-2)
    carry, (rows, profile) = batched_steps(cfg, carry, vw, drag, n_steps, record)
    return carry, rows, profile


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def _steps(cfg, drag, n_steps, n_bins, carry, vw):
    return _run_compiled(cfg, drag, n_steps, n_bins, carry, vw)


@_steps.defjvp
def _steps_jvp(cfg, drag, n_steps, n_bins, primals, tangents):
    # The handler has no derivative rules: differentiate the reference.
    return jax.jvp(functools.partial(reference_steps, cfg, drag, n_steps, n_bins), primals,
                   tangents)


def steps(cfg: SystemConfig, carry: DemCarry, vw, drag: float, n_steps: int, n_bins: int = 0):
    """n_steps steps of a batch and the per-step values of the sweep's records.

    Args:
      carry: DemCarry, after a whole step (batched, `[M, ...]`). vw: `[M]` wall speeds.
      drag: a Python float (static). n_steps: static, >= 1. n_bins: velocity-profile
        bins (static; 0: none).

    Returns:
      (carry after the n_steps, rows `[n_steps, M, 7]`: the walls' force (bottom x, z,
      top x, z), ekin, ekin_rot and top_z after each step, profile `[n_steps, M, 2,
      n_bins]`: sum of v_x and count per bin after each step (None where n_bins = 0)),
      by the compiled call where `uses_compiled(cfg)`, else by `reference_steps`.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"n_steps must be an int >= 1 (static), got {n_steps!r}")
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 0:
        raise ValueError(f"n_bins must be an int >= 0 (0: no profile), got {n_bins!r}")
    if isinstance(drag, jax.core.Tracer):
        raise TypeError("drag must be a Python float (static: the compiled steps take it "
                        "as an attribute), got a traced value")
    if uses_compiled(cfg):
        return _steps(cfg, float(drag), int(n_steps), int(n_bins), carry, vw)
    return reference_steps(cfg, float(drag), int(n_steps), int(n_bins), carry, vw)
