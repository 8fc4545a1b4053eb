"""Observables shared by the DEM and the mesoscopic model (the source study's measures).

Two kinds of function live here:

* jax functions meant to run inside a compiled step (`count_clusters`), written for one
  system and batched by the caller with `jax.vmap`;
* numpy functions for the host-side analysis of recorded series (avalanche sizes, their
  log-binned distribution, block averaging and the seed-ensemble error).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def _shift(mask, s: int, periodic: bool):
    """Return m with m[i] = mask[i - s] (False where i - s falls off an open lattice)."""
    if s == 0:
        return mask
    if periodic:
        return jnp.roll(mask, s)
    n = mask.shape[0]
    if abs(s) >= n:
        return jnp.zeros_like(mask)
    pad = jnp.zeros((abs(s),), dtype=mask.dtype)
    if s > 0:
        return jnp.concatenate([pad, mask[:-s]])
    return jnp.concatenate([mask[-s:], pad])


def dilate(mask, radius: int, periodic: bool = False):
    """Every site within `radius` sites of a True site becomes True.

    Args:
      mask: bool array `[n]`.
      radius: static int >= 0.
      periodic: wrap around the ends; otherwise the ends have fewer neighbours.

    Returns:
      bool array `[n]`.
    """
    out = mask
    for s in range(1, radius + 1):
        out = out | _shift(mask, s, periodic) | _shift(mask, -s, periodic)
    return out


def count_clusters(mask, *, periodic: bool = False, merge_gap: int = 0,
                   whole_is_zero: bool = True):
    """Number of clusters of adjacent True sites in a 1D mask (jax, jit/vmap-able).

    Two runs of True sites separated by at most `merge_gap` False sites count as one
    cluster. With `whole_is_zero`, one cluster that covers the whole lattice (after
    merging) counts 0: homogeneous shear has no band (paper section 3.2).

    Args:
      mask: bool array `[n]`.
      periodic: the lattice is a ring (a run may wrap around the ends).
      merge_gap: static int >= 0.
      whole_is_zero: count a lattice-spanning cluster as 0.

    Returns:
      int32 scalar.
    """
    mask = jnp.asarray(mask, dtype=bool)
    start = mask & ~_shift(mask, 1, periodic)
    near_previous = jnp.zeros_like(mask)
    for s in range(2, merge_gap + 2):
        near_previous = near_previous | _shift(mask, s, periodic)
    count = jnp.sum(start & ~near_previous, dtype=jnp.int32)
    if whole_is_zero and not periodic:
        # On a ring a spanning cluster has no start, so it already counts 0.
        spans = (count == 1) & mask[0] & mask[-1]
        count = jnp.where(spans, 0, count)
    return count


def profile_sums(z, vx, z_lo, z_hi, n_bins: int):
    """Binned sums of v_x over `n_bins` equal bins of [z_lo, z_hi) (jax, jit/vmap-able).

    Grains below z_lo or above z_hi go to the end bins (the bins span the space between
    the walls, where bulk grains live).

    Args:
      z, vx: `[n]` heights and x velocities.
      z_lo, z_hi: scalars, the binned range.
      n_bins: static int >= 1.

    Returns:
      (vx_sum, count): `[n_bins]` each, in the dtype of vx.
    """
    rel = (z - z_lo) / (z_hi - z_lo)
    idx = jnp.clip(jnp.floor(rel * n_bins).astype(jnp.int32), 0, n_bins - 1)
    vx_sum = jnp.zeros((n_bins,), vx.dtype).at[idx].add(vx)
    count = jnp.zeros((n_bins,), vx.dtype).at[idx].add(1.0)
    return vx_sum, count


def local_strain_rate(profile, span_bins: int):
    """`|v(z + span) - v(z)|` / span over the sliding z-intervals of a binned profile, in
    units of 1 / bin (divide by the bin width for physical units)."""
    return jnp.abs(profile[span_bins:] - profile[:-span_bins]) / span_bins


def shear_band_count(profile, span_bins: int, cap: float = 3.0):
    """Number of shear bands in one velocity profile, as the paper (section 3.2).

    The local strain rate is the velocity difference over `span_bins` bins (5 d in the
    paper), on every sliding interval. gamma_a is its mean, gamma_m its maximum capped
    at `cap` gamma_a, and the threshold gamma_t = (gamma_m + gamma_a) / 2. The count is
    the number of runs of consecutive intervals whose rate exceeds gamma_t (by more than
    the rounding margin `band_margin`):
    a band narrower than the span lifts `span_bins` consecutive intervals, which are
    one band. A perfectly linear profile has rate = gamma_a = gamma_t everywhere and
    counts 0; noise on a linear profile gives noise crossings, as in the paper's fast
    shear, where "there is a shear band everywhere".

    Args:
      profile: `[n_bins]` mean v_x per z bin (jax).
      span_bins: static int >= 1, < n_bins.
      cap: gamma_m is limited to cap * gamma_a.

    Returns:
      int32 scalar.
    """
    profile = jnp.asarray(profile)
    rate = local_strain_rate(profile, span_bins)
    gamma_a = jnp.mean(rate)
    gamma_m = jnp.minimum(jnp.max(rate), cap * gamma_a)
    gamma_t = 0.5 * (gamma_m + gamma_a)
    return count_clusters(rate > gamma_t + band_margin(profile, span_bins),
                          whole_is_zero=False)


def band_margin(profile, span_bins: int):
    """Rounding margin of the shear-band threshold: differences of velocities of size
    `|v|` carry rounding of order eps `|v|`, so rates within 64 eps `max|v|` / span of gamma_t
    don't count (a linear profile then counts 0 in float32 too)."""
    eps = jnp.finfo(jnp.asarray(profile).dtype).eps
    return 64 * eps * jnp.max(jnp.abs(profile)) / span_bins


def window_drop(series):
    """How much a windowed series falls (jax): the mean of the first half of axis 0
    minus the mean of the second half (the middle sample of an odd window is left
    out). The DEM's plastic-event test: the wall stress fell within the window."""
    half = series.shape[0] // 2
    if half == 0:
        raise ValueError("window_drop needs a window of at least 2 samples")
    return jnp.mean(series[:half], axis=0) - jnp.mean(series[-half:], axis=0)


def crossing_indices(series, level: float) -> np.ndarray:
    """Indices i where the series passes through `level` between samples i-1 and i."""
    above = np.asarray(series) >= level
    return np.flatnonzero(above[1:] != above[:-1]) + 1


def avalanche_sizes(series, level: float, *, kind: str = "below", dt: float = 1.0):
    """Avalanche sizes: durations between successive passes of a series through a level.

    Paper section 2.2: "the length of an avalanche [is] the time interval between
    successive passes of the shear stress through a given level". By default an
    avalanche is an excursion below the level (the stress falls through it and comes
    back), as `Result.avalanche_sizes` and the figures count it. The excursions before
    the first and after the last pass are cut by the window and are dropped.

    Args:
      series: array `[t]`, one time series (e.g. the stress of one member).
      level: the level, in the units of the series.
      kind: "below" (default: the excursions under the level, the stress-drop side),
        "above" (those over it), or "both" (every interval between successive passes).
      dt: time between samples; sizes come out in these time units.

    Returns:
      float array `[n_avalanches]` of durations.
    """
    if kind not in ("both", "below", "above"):
        raise ValueError(f"kind must be one of 'both', 'below', 'above', got {kind!r}")
    series = np.asarray(series, dtype=float)
    if series.ndim != 1:
        raise ValueError(f"series must be 1D [t], got shape {series.shape}")
    if not np.isfinite(level):
        raise ValueError(f"level must be finite, got {level}")
    idx = crossing_indices(series, level)
    if idx.size < 2:
        return np.zeros((0,), dtype=float)
    sizes = np.diff(idx).astype(float) * dt
    if kind != "both":
        excursion_above = series[idx[:-1]] >= level
        sizes = sizes[excursion_above] if kind == "above" else sizes[~excursion_above]
    return sizes


def log_binned_pdf(sizes, *, bins_per_decade: int = 5, discrete: bool | None = None):
    """Normalised probability density of sizes on logarithmic bins.

    Args:
      sizes: array of positive sizes.
      bins_per_decade: bins per factor of 10.
      discrete: sizes are integers (in units of the sampling step); then bin edges are
        integers and a bin's width is the number of integers it holds, so that a bin
        narrower than one unit never shows a spurious zero. Default: detect.

    Returns:
      (centers, density, counts): arrays `[n_bins]`; `sum(density * width) == 1`;
      centers are geometric bin centres. Empty bins have density 0.
    """
    if bins_per_decade < 1:
        raise ValueError(f"bins_per_decade must be >= 1, got {bins_per_decade}")
    sizes = np.asarray(sizes, dtype=float).ravel()
    sizes = sizes[sizes > 0]
    if sizes.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    if discrete is None:
        discrete = bool(np.all(np.abs(sizes - np.round(sizes)) < 1e-9 * np.maximum(sizes, 1)))
    lo, hi = sizes.min(), sizes.max()
    n_bins = max(1, math.ceil(bins_per_decade * math.log10(hi / lo + 1e-12)) + 1)
    edges = lo * 10.0 ** (np.arange(n_bins + 1) / bins_per_decade)
    if discrete:
        edges = np.unique(np.floor(edges + 1e-9))
        if edges[-1] <= hi:
            edges = np.append(edges, hi + 1)
        widths = np.diff(edges)  # number of integers in [lo, hi)
        counts, _ = np.histogram(sizes, bins=edges - 0.5)
        centers = np.sqrt(edges[:-1] * np.maximum(edges[1:] - 1, edges[:-1]))
    else:
        edges[-1] = max(edges[-1], hi * (1 + 1e-12))
        widths = np.diff(edges)
        counts, _ = np.histogram(sizes, bins=edges)
        centers = np.sqrt(edges[:-1] * edges[1:])
    density = counts / (counts.sum() * widths)
    return centers, density, counts


def block_means(series, n_blocks: int) -> np.ndarray:
    """Means of `n_blocks` consecutive, (nearly) equal blocks along the last axis."""
    series = np.asarray(series, dtype=float)
    t = series.shape[-1]
    if not 1 <= n_blocks <= t:
        raise ValueError(f"n_blocks must be in [1, {t}] for a series of length {t}, got {n_blocks}")
    edges = (np.arange(n_blocks + 1) * t) // n_blocks
    sums = np.add.reduceat(series, edges[:-1], axis=-1)
    return sums / np.diff(edges)


def ensemble_mean_sem(block_sum, block_count):
    """Mean and standard error over seeds and time blocks.

    Each seed's time mean gets a time-correlation-aware error from its block means
    (blocks assumed longer than the correlation time); the seeds are independent.
    The grand mean is the mean of the seed means. Its error is the larger of

    * the ensemble estimate, std(seed means, ddof=1) / sqrt(S)  (needs S >= 2), and
    * the block estimate, sqrt(sum_s sem_s^2) / S with
      sem_s = std(block means of seed s, ddof=1) / sqrt(B)  (needs B >= 2),

    so that neither few seeds nor few blocks understate it.

    Args:
      block_sum: array `[P, S, B, *extra]`: the sum of a record over each time block,
        for P parameter values and S seeds.
      block_count: array `[B]`: samples per block; or `[P, S, B]`: the weight of each
        member's block (e.g. the number of snapshots with a plastic event, for a mean
        conditioned on them). Blocks (and seeds) with weight 0 are left out.

    Returns:
      dict of arrays `[P, *extra]`: "mean", "sem", "sem_ensemble", "sem_time". An error
      that can't be estimated (one seed, one block) is NaN, never a made-up zero; so is
      a mean with no samples at all (for per-member weights).
    """
    block_sum = np.asarray(block_sum, dtype=float)
    count = np.asarray(block_count, dtype=float)
    extra = (1,) * (block_sum.ndim - 3)
    if count.ndim == 1:
        if block_sum.ndim < 3 or block_sum.shape[2] != count.shape[0]:
            raise ValueError(f"block_sum must be [P, S, B, ...] with B = {count.shape[0]}, "
                             f"got shape {block_sum.shape}")
        if not np.any(count > 0):
            raise ValueError("no samples in the selected time range")
        count = np.broadcast_to(count.reshape((1, 1, -1)), block_sum.shape[:3])
    elif count.shape != block_sum.shape[:3]:
        raise ValueError(f"block_count must be [B] or [P, S, B] = {block_sum.shape[:3]}, "
                         f"got shape {count.shape}")
    count = count.reshape(count.shape + extra)
    used = count > 0
    sums = np.where(used, block_sum, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        means_b = np.where(used, sums / np.where(used, count, 1.0), np.nan)   # [P, S, B, ...]
        total = count.sum(axis=2)
        seed_mean = np.where(total > 0, sums.sum(axis=2) / np.where(total > 0, total, 1.0),
                             np.nan)                                          # [P, S, ...]
        n_seeds = np.sum(np.isfinite(seed_mean), axis=1)                      # [P, ...]
        n_blocks = used.sum(axis=2)                                           # [P, S, ...]
        mean = np.nansum(seed_mean, axis=1) / n_seeds
        dev = np.nansum((seed_mean - mean[:, None]) ** 2, axis=1)
        sem_ens = np.where(n_seeds > 1, np.sqrt(dev / (n_seeds - 1) / n_seeds), np.nan)
        block_dev = np.nansum((means_b - seed_mean[:, :, None]) ** 2, axis=2)
        var_s = np.where(n_blocks > 1, block_dev / (n_blocks - 1) / n_blocks, np.nan)
        has_var = np.isfinite(var_s)
        sem_time = np.where(np.all(has_var | ~np.isfinite(seed_mean), axis=1) & (n_seeds > 0)
                            & np.any(has_var, axis=1),
                            np.sqrt(np.nansum(var_s, axis=1)) / n_seeds, np.nan)
    mean = np.broadcast_to(mean, sem_ens.shape).copy()
    sem = np.fmax(sem_ens, sem_time)  # fmax: NaN only where both are NaN
    return {"mean": mean, "sem": sem, "sem_ensemble": sem_ens, "sem_time": sem_time}
