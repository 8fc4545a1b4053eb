"""Prepared packings kept in a sweep file (/packings) and saved states read back: the
history layout of older files converted, friction state adapted, identity checked."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses

from jshear import io as jio
from jshear.dem.config import WALL_SPACING, SystemConfig, carries_friction
from jshear.dem.pairs import pair_capacity, pair_history
from jshear.run.program import tree_from_saved


def states_from_saved(cfg: SystemConfig, template, saved):
    """Batched DemState from a saved state's leaves (`tree_from_saved`; shapes come from
    the leaves). A history kept per row slot `[S, 2, W, n]` (files written before jshear
    kept it per pair) is converted to the per-pair layout.

    Args:
      template: a DemState of the structure (e.g. `jax.eval_shape` of the scene).
    """
    states = tree_from_saved(template, saved)
    n = cfg.n_grains
    width = states.partner.shape[-2]
    per_pair = states.xi.ndim == 3 and states.xi.shape[-1] == pair_capacity(width, n)
    per_slot = states.xi.ndim == 4 and states.xi.shape[-2:] == states.partner.shape[-2:]
    if not (per_pair or per_slot):
        raise ValueError(
            f"saved DEM state: the tangential history xi has shape {states.xi.shape}, "
            f"which fits neither the per-pair layout [S, 2, {pair_capacity(width, n)}]"
            f" nor the per-slot one [S, 2, {width}, {n}] of rows "
            f"{tuple(states.partner.shape)}: the file is damaged or not a jshear file")
    if per_slot:
        states = dataclasses.replace(states, xi=jax.jit(jax.vmap(
            lambda p, x: pair_history(cfg, p, x)))(states.partner, states.xi))
    return states


# Packing parameters added after files were written without them: {name: value then}.
PACKING_SINCE = {"wall_spacing": WALL_SPACING}


def adapt_friction(cfg: SystemConfig, states):
    """A packing from a sweep with (without) friction state, for one without (with):
    with mu = 0 the history and spins are irrelevant, so they start at zero."""
    has = states.omega.shape[-1] > 0
    if has == carries_friction(cfg):
        return states
    S_, n_ = states.radius.shape
    n_rot = n_ if carries_friction(cfg) else 0
    dt_ = states.radius.dtype
    return dataclasses.replace(
        states, omega=jnp.zeros((S_, n_rot), dt_), torque=jnp.zeros((S_, n_rot), dt_),
        inertia=(0.5 * states.mass * states.radius**2)[:, :n_rot],
        xi=jnp.zeros((S_, 2 if n_rot else 0) + states.xi.shape[2:], dt_))


def check_meta(path, file_meta: dict, meta: dict, file_seeds, seeds):
    """Refuse packings prepared with other parameters, or lacking a seed asked for.
    Packing parameters added after a file was written count as their values then
    (`PACKING_SINCE`)."""
    file_meta = dict(PACKING_SINCE, **file_meta)
    diff = [f"{k}: file {file_meta.get(k)!r}, asked {v!r}" for k, v in meta.items()
            if file_meta.get(k) != v]
    if diff:
        raise ValueError(f"packings={path!r} were prepared with other parameters: "
                         + "; ".join(diff))
    missing = [s for s in seeds if s not in file_seeds]
    if missing:
        raise ValueError(f"packings={path!r} has no packing for seeds {missing}; it holds "
                         f"seeds {file_seeds}")


def check_file(path, meta: dict, seeds):
    """Fail before anything runs: the file, its parameters and its seeds must fit."""
    _, file_seeds, file_meta = jio.read_packings(path)
    check_meta(path, file_meta, meta, file_seeds, seeds)


def read(cfg: SystemConfig, path, template, seeds):
    """The packings of `seeds` from a sweep file, as batched states in cfg's dtype
    (friction state adapted to cfg)."""
    saved, file_seeds, _ = jio.read_packings(path)
    rows = np.array([file_seeds.index(s) for s in seeds])
    dtype = jnp.dtype(cfg.dtype)

    def pick(x):
        return jnp.asarray(x[rows], dtype if np.issubdtype(x.dtype, np.floating) else x.dtype)
    saved = ({k: pick(x) for k, x in saved.items()} if isinstance(saved, dict)
             else [pick(x) for x in saved])
    return adapt_friction(cfg, states_from_saved(cfg, template, saved))


def pad(saved: dict, shapes: dict) -> dict:
    """Saved packings `{leaf: [S, ...]}` widened to the trailing `shapes` of another
    part's wider rows (`jshear.merge`): the rows' new slots hold the padding id n_total,
    the per-pair history's new entries zeros (no pair is added, so the pair list and its
    order stay, and a packing sheared from it is the same)."""
    out = dict(saved)
    n_total = saved["pos"].shape[1] + 2 * saved["wall_x0"].shape[-1]
    for name, shape in shapes.items():
        x = np.asarray(saved[name])
        out[name] = np.pad(x, [(0, 0)] + [(0, t - d) for d, t in zip(x.shape[1:], shape)],
                           constant_values=n_total if name == "partner" else 0)
    return out
