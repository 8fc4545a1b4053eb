"""The shear scene: one seed's grains deposited between two rough walls, then
compressed by the top wall at the pressure and relaxed (paper section 2.1)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax_md import dataclasses

from jshear import status as jstatus
from jshear.dem.config import (WALL_SPACING, SceneConfig, SystemConfig, carries_friction,
                               scene_geometry)
from jshear.dem.pairs import n_total, pair_capacity
from jshear.dem.state import DemCarry, DemState
from jshear.dem.step import batched_steps


def rsa_positions(key, radius, lx, z_lo, z_hi, max_tries=20000):
    """Random sequential deposition: grains placed one by one at uniform random points
    of the strip, retried until they overlap no earlier grain (x periodic).

    Returns:
      (pos `[n, 2]`, ok): ok is False if some grain found no place in max_tries.
    """
    n = radius.shape[0]
    dtype = radius.dtype

    def place(i, carry):
        pos, key, ok = carry

        def try_once(c):
            key, _, _, tries = c
            key, kx, kz = jax.random.split(key, 3)
            lo, hi = z_lo + radius[i], z_hi - radius[i]
            cand = jnp.stack([jax.random.uniform(kx, (), dtype, 0.0, lx),
                              jax.random.uniform(kz, (), dtype, lo, hi)])
            d = pos - cand
            d = d.at[:, 0].set(d[:, 0] - lx * jnp.round(d[:, 0] / lx))
            clear = jnp.sum(d * d, axis=-1) >= (radius + radius[i]) ** 2
            fits = jnp.all(clear | (jnp.arange(n) >= i))
            return key, cand, fits, tries + 1

        init = (key, jnp.zeros(2, dtype), jnp.array(False), jnp.int32(0))
        key, cand, fits, _ = jax.lax.while_loop(
            lambda c: (~c[2]) & (c[3] < max_tries), try_once, init)
        return pos.at[i].set(cand), key, ok & fits

    pos = jnp.full((n, 2), -1e3, dtype)
    pos, _, ok = jax.lax.fori_loop(0, n, place, (pos, key, jnp.array(True)))
    return pos, ok


def wall_x(key, n_wall, lx, dtype, mean_spacing=WALL_SPACING):
    """Random x of one wall's grains: spacings uniform in [2/3, 4/3] of the mean spacing
    ([0.7, 1.4] d at the default 1.05 d), rescaled to fill lx, and a random phase; the
    largest gap stays below the smallest bulk grain (`DemParams` checks the spacing)."""
    k1, k2 = jax.random.split(key)
    scale = mean_spacing / WALL_SPACING  # exactly 1 at the default: the same draws
    spacing = jax.random.uniform(k1, (n_wall,), dtype, 0.7 * scale, 1.4 * scale)
    x = jnp.cumsum(spacing) * (lx / jnp.sum(spacing))
    return jnp.mod(x + jax.random.uniform(k2, (), dtype, 0.0, lx), lx)


def scene_fn(sc: SceneConfig, cfg: SystemConfig):
    """`key -> DemState`: one seed's grains deposited at rest, the top wall above them."""
    dtype = jnp.dtype(cfg.dtype)
    h0, z_bottom, _ = scene_geometry(sc)
    rw = cfg.wall_radius
    friction = carries_friction(cfg)

    def init(key):
        k_r, k_b, k_t, k_pos = jax.random.split(key, 4)
        p = sc.polydispersity
        radius = 0.5 * jax.random.uniform(k_r, (cfg.n_grains,), dtype, 1 - p, 1 + p)
        top_z = jnp.asarray(z_bottom + h0, dtype)
        pos, ok = rsa_positions(k_pos, radius, cfg.lx, z_bottom + rw, z_bottom + h0 - rw)
        mass = sc.density * jnp.pi * radius**2
        zeros2 = jnp.zeros((cfg.n_grains, 2), dtype)
        n_rot = cfg.n_grains if friction else 0
        return DemState(
            pos=pos, vel=zeros2, omega=jnp.zeros((n_rot,), dtype), force=zeros2,
            torque=jnp.zeros((n_rot,), dtype), radius=radius, mass=mass,
            inertia=(0.5 * mass * radius**2)[:n_rot],
            wall_x0=jnp.stack([wall_x(k_b, cfg.n_wall, cfg.lx, dtype, sc.wall_spacing),
                               wall_x(k_t, cfg.n_wall, cfg.lx, dtype, sc.wall_spacing)]),
            wall_offset=jnp.zeros(2, dtype), top_z=top_z, top_vz=jnp.zeros((), dtype),
            wall_force=jnp.zeros((2, 2), dtype),
            partner=jnp.full((cfg.max_neighbors, cfg.n_grains), n_total(cfg), jnp.int32),
            xi=jnp.zeros((2 if friction else 0, pair_capacity(cfg.max_neighbors, cfg.n_grains)),
                         dtype),
            time=jnp.zeros((), dtype),
            status=jnp.where(ok, 0, jstatus.ESCAPED).astype(jnp.int32))

    return init


def freeze(done, new, old):
    """Members with done=True keep their old state."""
    def pick(a, b):
        mask = done.reshape(done.shape + (1,) * (a.ndim - 1))
        return jnp.where(mask, b, a)
    return jax.tree_util.tree_map(pick, new, old)


def relax_fn(sc: SceneConfig, cfg: SystemConfig):
    """`carry -> (carry, done [M], steps [M])`: compress by the top wall at the pressure
    and relax (with a viscous drag `prep_drag` on grains and wall) until each member's
    kinetic energy per grain is below `relax_ekin` (checked every `relax_check_every`
    steps; a relaxed member stops moving), or `relax_time_max` has passed. `done` says
    which members relaxed (or failed: see their status); `steps` how many steps each
    ran. A member's result does not depend on the others beside it."""
    k = sc.relax_check_every
    max_blocks = int(math.ceil(sc.relax_time_max / (k * cfg.dt)))

    def relax(carry: DemCarry):
        m = carry.state.pos.shape[0]
        zeros_vw = jnp.zeros((m,), carry.state.pos.dtype)

        def block(c):
            carry, done, i, _ = c
            new, ekin_steps = batched_steps(cfg, carry, zeros_vw, sc.prep_drag, k,
                                            lambda s, obs: obs["ekin"])
            # A relaxed member keeps its state and its neighbour list (whose reference
            # positions must stay those its partner rows were built from).
            new = freeze(done, new, carry)
            ekin = jnp.where(done, 0.0, ekin_steps[-1]) / cfg.n_grains
            relaxed = (ekin < sc.relax_ekin) & (jnp.abs(new.state.top_vz) * jnp.sqrt(cfg.wall_mass)
                                                < jnp.sqrt(2 * sc.relax_ekin))
            failed = new.state.status != 0
            return new, done | relaxed | failed, i + 1, jnp.where(done, c[3], i + 1)

        def more(c):
            _, done, i, _ = c
            return jnp.any(~done) & (i < max_blocks)

        carry, done, _, blocks = jax.lax.while_loop(
            more, block, (carry, jnp.zeros((m,), bool), jnp.int32(0), jnp.zeros((m,), jnp.int32)))
        return carry, done, blocks * k

    return relax
