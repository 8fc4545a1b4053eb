"""Free grains: the DEM engine without walls, for collision tests and LAMMPS checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jshear import _x64
from jshear._checks import check_dtype, check_int
from jshear.dem.contact import ContactLaw
from jshear.dem import kernel
from jshear.dem.config import MAX_NEIGHBORS, SKIN, SystemConfig, carries_friction
from jshear.dem.pairs import attach_list, pair_capacity, slot_history
from jshear.dem.setup import setup_forces
from jshear.dem.state import DemState
from jshear.dem.step import batched_steps


@_x64.scoped
def free_grains(pos, vel, radius, *, law: ContactLaw, dt: float, box, omega=None,
                density: float = 1.0, max_neighbors: int = MAX_NEIGHBORS, skin: float = SKIN,
                dtype: str = "float64", friction: bool | None = None,
                contact_kernel: str = "auto"):
    """Discs in a periodic box with the DEM engine's contact law and integrator, no walls.

    The forces before the first step are those of the initial positions and velocities
    with zero history, as LAMMPS's setup computes them (`jshear.dem.setup`). Both this
    call and `run_fn` run in jax's 64-bit mode within the call (`jshear._x64`).

    Args:
      pos: `[n, 2]` positions.
      vel: `[n, 2]` velocities.
      radius: `[n]` radii.
      law: the contact law (`jshear.dem.contact.ContactLaw`).
      dt: the time step.
      box: `(lx, lz)` of the periodic box.
      omega: `[n]` spins (default 0).
      density: mass per area of the discs (m = density pi r^2).
      max_neighbors: contact partners a grain may have (rows of the neighbour list).
      skin: the neighbour list's skin (d).
      dtype: "float64" or "float32".
      friction: carry history and rotation (None: where law.mu > 0; see SystemConfig).
      contact_kernel: "auto", "compiled" or "jax" (`DemParams.contact_kernel`).

    Returns:
      (run_fn, carry): `run_fn(carry, steps) -> (carry, trajectory)`, trajectory a dict of
      `[steps, n, ...]` arrays "pos", "vel", "omega", "force", "torque" after each step,
      and "xi" `[steps, 2, max_neighbors, n]` with "partner" `[steps, max_neighbors, n]`;
      carry a `DemCarry` of one member.
    """
    dtype = check_dtype(dtype).name
    pos = np.asarray(pos, dtype)
    n = pos.shape[0]
    radius = jnp.asarray(radius, dtype)
    mass = density * jnp.pi * radius**2
    cfg = SystemConfig(n_grains=n, n_wall=0, lx=float(box[0]), box_z=float(box[1]), law=law,
                       dt=dt, skin=skin, max_neighbors=max_neighbors,
                       max_radius=float(np.max(np.asarray(radius))), dtype=dtype,
                       max_overlap=1.0, friction=friction,
                       contact_kernel=kernel.check_choice(contact_kernel))
    n_rot = n if carries_friction(cfg) else 0
    if omega is not None and n_rot == 0 and np.any(np.asarray(omega) != 0):
        raise ValueError("omega: a frictionless system (mu = 0) carries no rotation; pass "
                         "friction=True to spin grains that can't exchange torque")
    state = DemState(
        pos=jnp.asarray(pos), vel=jnp.asarray(vel, dtype),
        omega=(jnp.zeros(n_rot, dtype) if omega is None or n_rot == 0
               else jnp.asarray(omega, dtype)),
        force=jnp.zeros((n, 2), dtype), torque=jnp.zeros(n_rot, dtype), radius=radius,
        mass=mass, inertia=(0.5 * mass * radius**2)[:n_rot], wall_x0=jnp.zeros((2, 0), dtype),
        wall_offset=jnp.zeros(2, dtype), top_z=jnp.zeros((), dtype),
        top_vz=jnp.zeros((), dtype), wall_force=jnp.zeros((2, 2), dtype),
        partner=jnp.full((max_neighbors, n), n, jnp.int32),
        xi=jnp.zeros((2 if n_rot else 0, pair_capacity(max_neighbors, n)), dtype),
        time=jnp.zeros((), dtype),
        status=jnp.zeros((), jnp.int32))
    states = jax.tree_util.tree_map(lambda x: x[None], state)
    carry = attach_list(cfg, states, max_neighbors)
    zero = jnp.zeros((1,), dtype)
    carry = setup_forces(cfg, carry, zero)

    def trajectory(states, _):
        s = jax.tree_util.tree_map(lambda x: x[0], states)
        return dict(pos=s.pos, vel=s.vel, omega=s.omega, force=s.force, torque=s.torque,
                    xi=slot_history(cfg, s), partner=s.partner)

    _run = jax.jit(lambda carry, steps: batched_steps(cfg, carry, zero, 0.0, steps, trajectory),
                   static_argnums=1)

    @_x64.scoped
    def run_fn(carry, steps: int):
        return _run(carry, check_int("steps", steps, minimum=1))

    return run_fn, carry
