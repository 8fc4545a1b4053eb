"""The state of one DEM system, and the carry a sweep advances (state and contacts)."""

from __future__ import annotations

import jax
from jax_md import dataclasses


@dataclasses.dataclass
class DemState:
    """State of one system. Bulk grains come first in every particle index; wall grains
    (bottom, then top) follow, as `n + i` and `n + n_wall + i`.

    Attributes:
      pos: `[n, 2]` positions (x periodic in [0, lx), z).
      vel: `[n, 2]` velocities.
      omega: `[n]` angular velocities (about the normal of the x-z plane); `[0]` in a
        frictionless system (mu = 0: no torques, see `carries_friction`).
      force: `[n, 2]` contact forces of the last step. torque: `[n]` (`[0]`).
      radius, mass: `[n]`. inertia: `[n]` (`[0]`).
      wall_x0: `[2, n_wall]` x of the bottom and top wall grains at zero wall offset.
      wall_offset: `[2]` x displacement of the bottom and top walls.
      top_z, top_vz: height and z velocity of the top wall's grain centre line.
      wall_force: `[2, 2]` force of the grains on the bottom and top walls (last step).
      partner: `[max_neighbors, n]` int32 neighbour ids: column i lists grain i's
        neighbours, sorted (padding = n_total). Slot-major, so that each slot is a
        contiguous `[n]` vector.
      xi: `[2, P]` tangential history (x and z components, from the lower index's side)
        of each pair of the rows' pair list, P = `pair_capacity(max_neighbors, n)`: the
        pairs i < j (and grain-wall pairs) in the order of their slots s * n + i in
        `partner`, then zeros; `[0, P]` in a frictionless system.
      time: model time. status: int32 bit mask (`jshear.status`).
    """

    pos: jax.Array
    vel: jax.Array
    omega: jax.Array
    force: jax.Array
    torque: jax.Array
    radius: jax.Array
    mass: jax.Array
    inertia: jax.Array
    wall_x0: jax.Array
    wall_offset: jax.Array
    top_z: jax.Array
    top_vz: jax.Array
    wall_force: jax.Array
    partner: jax.Array
    xi: jax.Array
    time: jax.Array
    status: jax.Array


@dataclasses.dataclass
class DemCarry:
    """What a batch of DEM systems carries from step to step.

    Attributes:
      state: batched `DemState` (every leaf `[M, ...]`): what a checkpoint saves.
      contacts: batched `jshear.dem.pairs.Lists`: the neighbour and pair lists, rebuilt
        from the state (a resumed run makes them afresh).
    """

    state: DemState
    contacts: object
