"""`system(cfg)`: the functions of one DEM system bundled for a configuration, in the
manner of jax-md's `simulate.nve` (a builder fixing the static configuration and
returning pure functions). Each is a module-level function of `jshear.dem` with the
config bound."""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

from jshear.dem import geometry, pairs, step
from jshear.dem.config import SystemConfig


class System(NamedTuple):
    """The functions of one system, config bound (see `system`)."""

    kick_drift: Callable
    force_kick: Callable
    positions: Callable
    status: Callable
    batched_steps: Callable
    rebuild: Callable


def system(cfg: SystemConfig) -> System:
    """Build the functions of one DEM system (and its batch-level step).

    Returns:
      System: its functions are

      - `kick_drift(state, vw, drag) -> state`: half kick with the last forces, drift,
        walls moved (bottom +vw, top -vw in x; top in z by its velocity);
      - `force_kick(state, vw, drag, lists) -> (state, obs)`: contact forces at the new
        positions, second half kick, status (lists: one member's `Lists`);
      - `positions(state) -> [n_total, 2]`: bulk and wall grain positions;
      - `status(state) -> int32`;
      - `batched_steps(carry, vw [M], drag, n_steps, record) -> (carry, stacked
        record(states, obs) of each step)`, carry a `DemCarry`;
      - `rebuild(carry, width=None) -> carry`: rows of the contact candidates, sorted,
        pairs and wall pairs listed, history remapped.
    """
    bind = functools.partial
    return System(kick_drift=bind(step.kick_drift, cfg), force_kick=bind(step.force_kick, cfg),
                  positions=bind(geometry.positions, cfg), status=bind(step.status, cfg),
                  batched_steps=bind(step.batched_steps, cfg), rebuild=bind(pairs.rebuild, cfg))
