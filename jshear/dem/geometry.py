"""The periodic box: minimum image, wrapping, and where every particle is.

The box is periodic in x (length lx) and, never reached, in z (box_z); jax-md's
`space.periodic` gives the displacement used by its neighbour list. Particles are the
bulk grains, then the bottom and the top wall grains.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax_md import space

from jshear.dem.config import SystemConfig


def box(cfg: SystemConfig) -> np.ndarray:
    """`[2]` (lx, box_z) in the config's dtype."""
    return np.array([cfg.lx, cfg.box_z], dtype=jnp.dtype(cfg.dtype))


def displacement(cfg: SystemConfig):
    """jax-md's periodic displacement function of the box."""
    return space.periodic(box(cfg))[0]


def min_image(d, side):
    """The minimum image of jax-md's space.periodic, per component; round rather than
    mod, which XLA's CPU backend does not vectorise."""
    return d - side * jnp.round(d / side)


def wrap(pos, box):
    """jnp.mod(pos, box) for pos in [-box, 2 box) (one step's drift), bit for bit:
    p - box is exact there (Sterbenz) and p + box rounds as mod's own correction.
    XLA's CPU backend does not vectorise mod (with the max of the overlap test,
    replaced in the same change, it cost ~8 % of a step)."""
    folded = pos - box * jnp.floor(pos / box)
    return jnp.where(folded < 0, folded + box, folded)


def positions(cfg: SystemConfig, state):
    """`[n_total, 2]` positions of the bulk grains, then the bottom and top wall grains."""
    nw = cfg.n_wall
    if nw == 0:
        return state.pos
    dtype = jnp.dtype(cfg.dtype)
    xb = jnp.mod(state.wall_x0[0] + state.wall_offset[0], cfg.lx)
    xt = jnp.mod(state.wall_x0[1] + state.wall_offset[1], cfg.lx)
    zb = jnp.full((nw,), cfg.z_bottom, dtype)
    zt = jnp.full((nw,), state.top_z, dtype)
    walls = jnp.concatenate([jnp.stack([xb, zb], -1), jnp.stack([xt, zt], -1)])
    return jnp.concatenate([state.pos, walls])


def wall_velocity(cfg: SystemConfig, state, vw):
    """`[2 n_wall, 2]` velocities of the wall grains: bottom (+vw, 0), top (-vw, top_vz)."""
    nw, dtype = cfg.n_wall, jnp.dtype(cfg.dtype)
    vb = jnp.stack([jnp.full((nw,), vw, dtype), jnp.zeros((nw,), dtype)], axis=-1)
    vt = jnp.stack([jnp.full((nw,), -vw, dtype), jnp.full((nw,), state.top_vz, dtype)], axis=-1)
    return jnp.concatenate([vb, vt])
