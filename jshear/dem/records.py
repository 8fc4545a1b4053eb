"""What a DEM sweep records per interval: window averages of the step observables, the
binned velocity profile and the shear-band count (paper sections 2.2, 3.2); and frames."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jshear import observables as jobservables
from jshear.dem import compiled_steps
from jshear.dem.config import ProfileConfig, SystemConfig
from jshear.dem.geometry import positions
from jshear.dem.step import observables

STEP_RECORDS = ("stress", "stress_top", "stress_bottom", "normal_stress", "ekin", "ekin_rot",
                "gap")
OBSERVABLES = STEP_RECORDS + ("inertial_number", "velocity_profile", "profile_count", "n_sb",
                               "avalanche_sizes")
BINNED = ("velocity_profile", "profile_count")
# profile_count (n_bins floats per record) only when asked for: files and programs of
# sweeps without it stay as they were.
DEFAULT_OBSERVABLES = tuple(name for name in OBSERVABLES if name != "profile_count")
DEFAULT_SERIES = ("stress", "ekin", "ekin_rot", "gap", "inertial_number", "velocity_profile",
                  "n_sb", "plastic_events")
NEEDS = {"n_sb": ("n_sb", "plastic_events"), "avalanche_sizes": ("stress",)}
NEEDS_SERIES = {"avalanche_sizes": ("stress",)}


def record_shapes(names, prof: ProfileConfig) -> dict:
    """Per-member shape of each record."""
    return {name: (prof.n_bins,) if name in BINNED else () for name in names}


def records_fn(cfg: SystemConfig, n_sub: int, names, prof: ProfileConfig, density: float):
    """`(carry, vw [M]) -> (carry, records)`: a record interval of n_sub batched steps,
    observables averaged over them.

    The velocity profile is accumulated at every step, as binned sums (never the
    positions): its window value is sum(v_x) / sum(count) per bin over the interval's
    grain-steps (an empty bin reads 0); profile_count is sum(count) / n_sub, the mean
    number of grains in each bin (its weights: with it the mean-flow part of E_kin). n_sb counts the bands of the window's profile
    (`observables.shear_band_count`) when the window holds a plastic event, and 0
    otherwise; `plastic_events` (1 or 0) records which, so that the mean of n_sb over
    the windows with an event is sum(n_sb) / sum(plastic_events) (`Result.stats`).
    """
    dtype = jnp.dtype(cfg.dtype)
    profile = any(name in names for name in BINNED + ("n_sb",))
    inertial_scale = 2.0 / math.sqrt(cfg.pressure / density)  # gamma_dot = 2 v_w / gap, d = 1

    def record_fn(carry, vw):
        # The steps (compiled where the contact step is, `compiled_steps`) give each step's
        # walls' force, energies and top wall height, and the profile's binned sums.
        carry, rows, sums = compiled_steps.steps(cfg, carry, vw, 0.0, n_sub,
                                                 prof.n_bins if profile else 0)
        wall_force = rows[..., :4].reshape(rows.shape[:-1] + (2, 2))
        obs = observables(cfg, wall_force, rows[..., 4], rows[..., 5], rows[..., 6])
        rec = {k: jnp.mean(obs[k], axis=0) for k in names if k in STEP_RECORDS}
        if "inertial_number" in names:
            rec["inertial_number"] = jnp.mean(inertial_scale * vw / obs["gap"], axis=0)
        if profile:
            v_profile = sums[:, :, 0].sum(axis=0) / jnp.maximum(sums[:, :, 1].sum(axis=0), 1.0)
            if "velocity_profile" in names:
                rec["velocity_profile"] = v_profile
            if "profile_count" in names:
                rec["profile_count"] = sums[:, :, 1].sum(axis=0) / n_sub
            if "n_sb" in names:
                bands = jax.vmap(jobservables.shear_band_count, (0, None, None))(
                    v_profile, prof.span_bins, prof.cap)
                event = jobservables.window_drop(obs["stress"]) > prof.plastic_drop
                rec["n_sb"] = jnp.where(event, bands, 0).astype(dtype)
                rec["plastic_events"] = event.astype(dtype)
        return carry, rec
    return record_fn


def frame_fn(cfg: SystemConfig):
    """`carry -> frame`: positions (bulk then wall grains), radii, bulk velocities and
    spins of a batch."""
    def frame(carry):
        states = carry.state
        pos = jax.vmap(lambda s: positions(cfg, s))(states)
        n_wall_total = pos.shape[1] - states.radius.shape[1]
        rw = jnp.full(states.radius.shape[:1] + (n_wall_total,), cfg.wall_radius,
                      states.radius.dtype)
        return dict(pos=pos, radius=jnp.concatenate([states.radius, rw], axis=1),
                    vel=states.vel, omega=states.omega)
    return frame
