"""jshear's side of the LAMMPS comparison: a packing sheared by jshear from the start
LAMMPS runs from (the files of `jshear.lammps.scene.write_inputs`).

A data file can't carry the tangential history, so both sides start every contact at
zero (`start_state` zeroes the state's history); the forces before the first step are
those LAMMPS's setup computes (`jshear.dem.setup.setup_forces`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses

from jshear import _x64
from jshear import status as jstatus
from jshear.dem.geometry import positions
from jshear.dem.pairs import attach_list, regrow
from jshear.dem.setup import setup_forces
from jshear.dem.step import batched_steps
from jshear.lammps.packing import Packing


@_x64.scoped
def start_state(packing: Packing, vw: float):
    """The state jshear shears from to match LAMMPS: history zeroed (a data file can't
    carry it), the top wall's z velocity zeroed for walls="fixed", and the forces,
    torques and wall forces those of the initial positions and velocities with zero
    history and no drag, as LAMMPS's setup computes them (`setup_forces`; the
    preparation's last forces had its drag).

    Args:
      packing: `Packing`. vw: wall speed (bottom +vw, top -vw).

    Returns:
      (cfg, carry): the shear SystemConfig and a `DemCarry` of one member.
    """
    params = packing.params
    cfg = params.shear_system()
    state = jax.tree_util.tree_map(jnp.asarray, packing.state)
    state = dataclasses.replace(
        state, xi=jnp.zeros_like(state.xi), time=jnp.zeros((), state.time.dtype),
        top_vz=jnp.zeros_like(state.top_vz) if cfg.fixed_top else state.top_vz)
    states = jax.tree_util.tree_map(lambda x: x[None], state)
    carry = attach_list(cfg, states, max(params.max_neighbors, state.partner.shape[0]))
    return cfg, setup_forces(cfg, carry, jnp.full((1,), vw, jnp.dtype(params.dtype)))


@_x64.scoped
def jshear_trajectory(packing: Packing, vw: float, steps: int, every: int = 1) -> dict:
    """jshear's trajectory of a packing sheared at vw from `start_state` (what LAMMPS
    runs from the files of `write_inputs`), sampled every `every` steps.

    Returns:
      dict of numpy arrays: "step" `[F]` (0, every, ...), "pos" `[F, n_total, 2]` (bulk
      then wall grains), "vel" `[F, n, 2]`, "omega" `[F, n]`, "top_z" `[F]`.
    """
    if steps < 1 or every < 1 or steps % every:
        raise ValueError(f"steps must be a positive multiple of every, got {steps}, {every}")
    cfg, carry = start_state(packing, vw)
    vws = jnp.full((1,), vw, jnp.dtype(packing.params.dtype))

    def snap(states):
        s = jax.tree_util.tree_map(lambda x: x[0], states)
        return dict(pos=positions(cfg, s), vel=s.vel, omega=s.omega, top_z=s.top_z)

    run = jax.jit(lambda c: batched_steps(cfg, c, vws, 0.0, every,
                                          lambda states, obs: jnp.zeros(()))[0])
    out = [jax.device_get(snap(carry.state))]
    while len(out) <= steps // every:
        new = run(carry)
        code = int(new.state.status[0])
        if code & jstatus.NEIGHBOR_OVERFLOW:  # rerun the chunk with wider rows
            carry = regrow(cfg, carry)
            continue
        if code:
            raise jstatus.SimulationError(
                f"jshear_trajectory: {jstatus.describe(code)} within steps "
                f"{(len(out) - 1) * every}..{len(out) * every}", code=code)
        carry = new
        out.append(jax.device_get(snap(carry.state)))
    traj = {k: np.stack([o[k] for o in out]) for k in out[0]}
    traj["step"] = np.arange(len(out)) * every
    return traj
