"""Hookean contact with Cundall-Strack friction and history, as LAMMPS `gran/hooke/history`.

For one pair of discs i, j (2D, plane x-z, angular velocities as scalars about the
normal of the plane), with r_ij = x_i - x_j, r = |r_ij|, n = r_ij / r, overlap
delta = R_i + R_j - r > 0, relative velocity v_r = v_i - v_j, and
m_eff = m_i m_j / (m_i + m_j) (m_i alone when j is a wall grain):

    normal:      F_n = (k_n delta - m_eff gamma_n (v_r . n)) n,
                 clipped to 0 where it would attract (`limit_damping`)
    sliding:     v_t = v_r - (v_r . n) n - (R_i omega_i + R_j omega_j) perp(n),
                 perp(n) = (-n_z, n_x)
    history:     xi <- xi + v_t dt, then its normal component removed
    tangential:  F_t = -(k_t xi + m_eff gamma_t v_t)
    Coulomb:     if |F_t| > mu |F_n|:  xi <- (mu|F_n|/|F_t|)(xi + m_eff gamma_t v_t / k_t)
                                              - m_eff gamma_t v_t / k_t,
                                       F_t <- F_t mu|F_n|/|F_t|
    torque:      tau_i = -R_i (n x F_t),  tau_j = -R_j (n x F_t),  n x F = n_x F_z - n_z F_x
                 (one lever n x F_t for both: n and F_t both flip sign from j's side)

The history xi is stored per contact and reset to 0 when the pair separates (delta <= 0).
This is the order of operations of LAMMPS's pair_gran_hooke_history, so that a jshear run
and a LAMMPS run with `pair_style gran/hooke/history kn kt gamma_n gamma_t mu 1
limit_damping` agree to rounding.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp


class ContactLaw(NamedTuple):
    """Contact parameters (units: k force/length, gamma 1/time, like LAMMPS).

    Attributes:
      kn: normal stiffness k_n.
      kt: tangential stiffness k_t.
      gamma_n: normal damping gamma_n (the dashpot force is m_eff gamma_n v_n).
      gamma_t: tangential damping gamma_t.
      mu: Coulomb friction coefficient.
      limit_damping: clip an attractive normal force to 0.
    """

    kn: float
    kt: float
    gamma_n: float
    gamma_t: float
    mu: float
    limit_damping: bool = True


def _clamped_collision(gamma: float, omega0: float):
    """Restitution and duration of a head-on collision with the force clipped at 0.

    The overlap follows the damped oscillator x'' + gamma x' + omega0^2 x = 0 until the
    force k x + m gamma x' reaches 0 at t*; then the grains fly apart at constant speed
    until the overlap closes.
    """
    wd = math.sqrt(omega0**2 - gamma**2 / 4)
    phase = math.pi - math.atan2(gamma * wd, omega0**2 - gamma**2 / 2)
    t_star = phase / wd
    decay = math.exp(-gamma * t_star / 2)
    x = decay * math.sin(wd * t_star) / wd                       # per unit impact speed
    v = decay * (math.cos(wd * t_star) - gamma / (2 * wd) * math.sin(wd * t_star))
    return -v, t_star + x / -v


def collision(kn: float, meff: float, restitution: float, limit_damping: bool = True):
    """The normal damping gamma_n that gives `restitution` for a pair of effective mass
    `meff`, and the duration of that collision t_c.

    Without limit_damping: e = exp(-gamma_n t_c / 2), t_c = pi / omega_d,
    omega_d = sqrt(kn/meff - gamma_n^2/4). With it, the attractive end of the contact is
    cut and gamma_n is found by bisection on the exact clipped solution.

    Returns:
      (gamma_n, t_c)
    """
    omega0 = math.sqrt(kn / meff)
    if restitution == 1.0:
        return 0.0, math.pi / omega0
    log_e = math.log(restitution)
    if not limit_damping:
        gamma = -2 * log_e * omega0 / math.sqrt(math.pi**2 + log_e**2)
        return gamma, math.pi / math.sqrt(omega0**2 - gamma**2 / 4)
    lo, hi = 0.0, math.sqrt(2.0) * omega0 * (1 - 1e-12)
    if _clamped_collision(hi, omega0)[0] > restitution:
        e_min = _clamped_collision(hi, omega0)[0]
        raise ValueError(f"restitution must be in [{e_min:.3g}, 1] with limit_damping "
                         f"(a Hookean dashpot can't dissipate more), got {restitution}")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _clamped_collision(mid, omega0)[0] > restitution:
            lo = mid
        else:
            hi = mid
    gamma = 0.5 * (lo + hi)
    return gamma, _clamped_collision(gamma, omega0)[1]


def pair_force(law: ContactLaw, dx, dz, dvx, dvz, omega_i, omega_j, radius_i, radius_j,
               meff, xi_x, xi_z, dt, mask=None, friction: bool = True):
    """Contact force on i from j, new history and torque lever, for arrays of pairs.

    Components are separate arrays (structure of arrays), which XLA fuses into one pass.

    Args:
      law: ContactLaw.
      dx, dz: x_i - x_j (minimum image), `[...]`.
      dvx, dvz: v_i - v_j.
      omega_i, omega_j, radius_i, radius_j, meff: `[...]` (broadcastable).
      xi_x, xi_z: stored tangential displacement of the pair (from i's side).
      dt: time step.
      mask: optional bool `[...]`: pairs that may interact (padding slots False).
      friction: static; False computes the normal force only (exact for mu = 0, where
        the Coulomb cap zeroes the tangential force whatever the history): omega_*,
        xi_* are ignored and lever, xi_x, xi_z come back None.

    Returns:
      (fx, fz, lever, xi_x, xi_z, overlap, fn): force on i, the torque lever n x F_t
      (torque on i: -R_i lever; on j: -R_j lever), updated history, overlap and normal
      force. Non-touching pairs give exactly zero force, lever and history.
    """
    rsq = dx * dx + dz * dz
    radsum = radius_i + radius_j
    touching = rsq < radsum * radsum
    if mask is not None:
        touching = touching & mask
    rsq = jnp.where(touching, rsq, 1.0)  # double-where: no NaN from far or padding pairs
    r = jnp.sqrt(rsq)
    rinv = 1.0 / r
    rsqinv = rinv * rinv

    vnnr = dvx * dx + dvz * dz
    ccel = law.kn * (radsum - r) * rinv - meff * law.gamma_n * vnnr * rsqinv
    if law.limit_damping:
        ccel = jnp.maximum(ccel, 0.0)
    overlap = jnp.where(touching, radsum - r, 0.0)
    fn = jnp.where(touching, ccel * r, 0.0)
    if not friction:
        fx = jnp.where(touching, dx * ccel, 0.0)
        fz = jnp.where(touching, dz * ccel, 0.0)
        return fx, fz, None, None, None, overlap, fn

    vtx = dvx - dx * (vnnr * rsqinv)
    vtz = dvz - dz * (vnnr * rsqinv)
    wr = (radius_i * omega_i + radius_j * omega_j) * rinv
    # LAMMPS: vtr = vt - (omega_hat x del) wr; in the x-z plane omega_hat x del = (-dz, dx)
    vtrx = vtx + dz * wr
    vtrz = vtz - dx * wr

    xi_x = xi_x + vtrx * dt
    xi_z = xi_z + vtrz * dt
    # LAMMPS rescales only where shrmag = |xi| != 0; |xi|^2 != 0 is the same test
    # (the square underflows exactly where the root would be zero) without the root.
    has_history = (xi_x * xi_x + xi_z * xi_z) != 0.0
    rsht = (xi_x * dx + xi_z * dz) * rsqinv
    xi_x = xi_x - rsht * dx
    xi_z = xi_z - rsht * dz

    damp_x = meff * law.gamma_t * vtrx
    damp_z = meff * law.gamma_t * vtrz
    fsx = -(law.kt * xi_x + damp_x)
    fsz = -(law.kt * xi_z + damp_z)
    fs = jnp.sqrt(fsx * fsx + fsz * fsz)
    fn_cap = law.mu * jnp.abs(ccel * r)
    slide = fs > fn_cap
    scale = jnp.where(slide, fn_cap / jnp.where(slide, fs, 1.0), 1.0)
    rescale = slide & has_history
    if law.kt > 0:
        xi_x = jnp.where(rescale, scale * (xi_x + damp_x / law.kt) - damp_x / law.kt, xi_x)
        xi_z = jnp.where(rescale, scale * (xi_z + damp_z / law.kt) - damp_z / law.kt, xi_z)
    fsx = jnp.where(slide, jnp.where(rescale, fsx * scale, 0.0), fsx)
    fsz = jnp.where(slide, jnp.where(rescale, fsz * scale, 0.0), fsz)

    fx = jnp.where(touching, dx * ccel + fsx, 0.0)
    fz = jnp.where(touching, dz * ccel + fsz, 0.0)
    lever = jnp.where(touching, (dx * fsz - dz * fsx) * rinv, 0.0)
    xi_x = jnp.where(touching, xi_x, 0.0)
    xi_z = jnp.where(touching, xi_z, 0.0)
    return fx, fz, lever, xi_x, xi_z, overlap, fn
