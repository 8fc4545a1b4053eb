"""Observables shared by the DEM and the mesoscopic model (SPEC "DEM observables").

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


def crossing_indices(series, level: float) -> np.ndarray:
    """Indices i where the series passes through `level` between samples i-1 and i."""
    above = np.asarray(series) >= level
    return np.flatnonzero(above[1:] != above[:-1]) + 1


def avalanche_sizes(series, level: float, *, kind: str = "both", dt: float = 1.0):
    """Avalanche sizes: durations between successive passes of a series through a level.

    Paper section 2.2: "the length of an avalanche [is] the time interval between
    successive passes of the shear stress through a given level". The excursions before
    the first and after the last pass are cut by the window and are dropped.

    Args:
      series: array `[t]`, one time series (e.g. the stress of one member).
      level: the level, in the units of the series.
      kind: "below" (excursions under the level, the stress-drop side), "above", or
        "both".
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
      block_count: array `[B]`: samples per block; blocks with 0 are left out.

    Returns:
      dict of arrays `[P, *extra]`: "mean", "sem", "sem_ensemble", "sem_time". An error
      that can't be estimated (one seed, one block) is NaN, never a made-up zero.
    """
    block_sum = np.asarray(block_sum, dtype=float)
    count = np.asarray(block_count, dtype=float)
    if block_sum.ndim < 3 or block_sum.shape[2] != count.shape[0]:
        raise ValueError(f"block_sum must be [P, S, B, ...] with B = {count.shape[0]}, "
                         f"got shape {block_sum.shape}")
    use = count > 0
    if not np.any(use):
        raise ValueError("no samples in the selected time range")
    sums = np.compress(use, block_sum, axis=2)
    count = count[use].reshape((1, 1, -1) + (1,) * (block_sum.ndim - 3))
    means_b = sums / count                                   # [P, S, B, ...]
    seed_mean = sums.sum(axis=2) / count.sum(axis=2)         # [P, S, ...]
    n_seeds, n_blocks = sums.shape[1], sums.shape[2]
    mean = seed_mean.mean(axis=1)
    nan = np.full(mean.shape, np.nan)
    sem_ens = seed_mean.std(axis=1, ddof=1) / np.sqrt(n_seeds) if n_seeds > 1 else nan
    if n_blocks > 1:
        sem_s = means_b.std(axis=2, ddof=1) / np.sqrt(n_blocks)   # [P, S, ...]
        sem_time = np.sqrt((sem_s ** 2).sum(axis=1)) / n_seeds
    else:
        sem_time = nan
    sem = np.fmax(sem_ens, sem_time)  # fmax: NaN only where both are NaN
    return {"mean": mean, "sem": sem, "sem_ensemble": sem_ens, "sem_time": sem_time}
