"""The forces before the first step, as LAMMPS's setup computes them.

Velocity Verlet's first half kick needs the forces of the initial state. LAMMPS computes
them in its setup (`Verlet::setup`, before the first step) with the same pair style as
every step, but while `update->setupflag` is set pair gran/hooke/history does not
advance the tangential history (`shearupdate = 0`): the tangential force of a contact is
-(kt xi + m_eff gamma_t v_t) with xi as it stands, with no v_t dt increment, and the
history is neither advanced nor rotated. jshear's law advances the history by
`cfg.dt`, so the setup's forces are the law's with dt = 0: from a zero history (where
every start from a data file or from free grains begins) that is exactly LAMMPS's
setup. tests/test_lammps.py checks it against LAMMPS with grains that touch at the start.
"""

from __future__ import annotations

import functools

import jax
from jax_md import dataclasses

from jshear.dem.config import SystemConfig
from jshear.dem.state import DemCarry
from jshear.dem.step import force_kick


@functools.partial(jax.jit, static_argnums=0)
def setup_forces(cfg: SystemConfig, carry: DemCarry, vw) -> DemCarry:
    """The carry with the forces of its own positions and velocities, as LAMMPS's setup.

    Args:
      cfg: SystemConfig (static).
      carry: `DemCarry` of a batch of M members whose tangential history is zero (a
        LAMMPS run starts every contact at zero).
      vw: `[M]` wall speeds (bottom +vw, top -vw in x).

    Returns:
      The carry with force `[M, n, 2]`, torque `[M, n]` (`[M, 0]` without friction) and
      wall_force `[M, 2, 2]` of the contacts at the current positions and velocities:
      the history not advanced (dt = 0 in the law), no drag. Positions, velocities,
      history and time are unchanged.
    """
    setup = cfg._replace(dt=0.0)
    first, _ = jax.vmap(lambda s, v, ls: force_kick(setup, s, v, 0.0, ls))(
        carry.state, vw, carry.contacts)
    return dataclasses.replace(carry, state=dataclasses.replace(
        carry.state, force=first.force, torque=first.torque, wall_force=first.wall_force))
