"""An independent plain-numpy implementation of the mesoscopic model, batched over members.

Written apart from jshear.meso on purpose (prefix sums for the neighbourhood, a running
"last failed site" index for the clusters) so that agreement means something. Used by the
tests (fed the same random numbers as jshear) and by benchmarks/meso.py (as the speed
reference, with numpy's own generator).
"""

import numpy as np

FACTOR = {"mean": 0.5, "onset": 0.0, "peak": 1.0}


def refresh_mask(failed, r, periodic):
    """Sites within r of a failed site, via prefix sums over a padded lattice. [M, L]."""
    M, L = failed.shape
    if periodic:
        padded = np.concatenate([failed[:, L - r:], failed, failed[:, :r]], axis=1) if r else failed
    else:
        pad = np.zeros((M, r), dtype=bool)
        padded = np.concatenate([pad, failed, pad], axis=1)
    csum = np.concatenate([np.zeros((M, 1), dtype=np.int64), np.cumsum(padded, axis=1)], axis=1)
    window = csum[:, 2 * r + 1:] - csum[:, :-(2 * r + 1)]
    return window > 0


def cluster_count(failed, periodic, merge_gap):
    """Clusters of failed sites, gaps <= merge_gap merged, a spanning cluster counts 0."""
    M, L = failed.shape
    idx = np.where(failed, np.arange(L), -1)
    last = np.maximum.accumulate(idx, axis=1)            # last failed index <= i
    prev = np.concatenate([np.full((M, 1), -1), last[:, :-1]], axis=1)  # last failed < i
    if periodic:
        # Before the first failed site, the previous one is the last failed site, one ring back.
        wrap = last[:, -1:] - L
        prev = np.where(prev < 0, wrap, prev)
        has_any = failed.any(axis=1, keepdims=True)
        new = failed & has_any & ((np.arange(L) - prev - 1) > merge_gap)
        return new.sum(axis=1)
    new = failed & ((prev < 0) | ((np.arange(L) - prev - 1) > merge_gap))
    count = new.sum(axis=1)
    spans = (count == 1) & failed[:, 0] & failed[:, -1]
    return np.where(spans, 0, count)


def step(mu, delta, fresh, *, r=1, periodic=False, merge_gap=0, measure="mean"):
    """One step for all members. mu, fresh: [M, L]; delta: [M]."""
    delta = np.asarray(delta, dtype=mu.dtype)
    onset = mu.min(axis=1)
    failed = (mu < (onset + delta)[:, None]) | (mu == onset[:, None])  # ties at the minimum all fail
    refresh = refresh_mask(failed, r, periodic)
    stress = onset + mu.dtype.type(FACTOR[measure]) * delta
    return (np.where(refresh, fresh, mu), stress, failed.sum(axis=1),
            cluster_count(failed, periodic, merge_gap))


def run(mu0, delta, fresh, **kw):
    """fresh: [T, M, L]. Returns stress, n_failed, n_sb as [M, T]."""
    mu = mu0.copy()
    out = []
    for t in range(fresh.shape[0]):
        mu, *rec = step(mu, delta, fresh[t], **kw)
        out.append(rec)
    return [np.stack(x, axis=1) for x in zip(*out)]
