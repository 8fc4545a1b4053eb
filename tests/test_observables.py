"""Shared observables: clusters, avalanches, log-binned P(s), errors."""

import itertools

import jax
import numpy as np
import pytest

from jshear import observables


def _clusters_brute(mask, periodic, gap):
    """Reference from the gaps between successive failed sites (ring gap included)."""
    L = len(mask)
    on = [i for i in range(L) if mask[i]]
    if not on:
        return 0
    gaps = [b - a - 1 for a, b in zip(on, on[1:])]
    if periodic:
        gaps.append(on[0] + L - on[-1] - 1)
        return sum(g > gap for g in gaps)  # no gap wider than merge_gap: spans the ring -> 0
    groups = 1 + sum(g > gap for g in gaps)
    if groups == 1 and on[0] == 0 and on[-1] == L - 1:
        return 0
    return groups


@pytest.mark.parametrize("periodic", [False, True])
@pytest.mark.parametrize("gap", [0, 1, 2])
def test_count_clusters_all_masks(periodic, gap):
    L = 9
    masks = np.array(list(itertools.product([False, True], repeat=L)))
    got = np.asarray(jax.vmap(lambda m: observables.count_clusters(
        m, periodic=periodic, merge_gap=gap))(masks))
    want = np.array([_clusters_brute(m, periodic, gap) for m in masks])
    np.testing.assert_array_equal(got, want)


def test_dilate():
    mask = np.zeros(10, bool)
    mask[[0, 6]] = True
    np.testing.assert_array_equal(np.asarray(observables.dilate(mask, 1)),
                                  [1, 1, 0, 0, 0, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(observables.dilate(mask, 1, periodic=True)),
                                  [1, 1, 0, 0, 0, 1, 1, 1, 0, 1])


def test_avalanche_sizes_synthetic():
    # level 0: above for 3 samples, below for 2, above for 4, below for 1, above 2
    series = np.array([1, 1, 1, -1, -1, 1, 1, 1, 1, -1, 1, 1], float)
    # Passes at 3, 5, 9, 10; the leading and trailing excursions are censored.
    np.testing.assert_array_equal(observables.avalanche_sizes(series, 0.0, kind="both"), [2, 4, 1])
    np.testing.assert_array_equal(observables.avalanche_sizes(series, 0.0), [2, 1])
    np.testing.assert_array_equal(observables.avalanche_sizes(series, 0.0, kind="above"), [4])
    np.testing.assert_array_equal(observables.avalanche_sizes(series, 0.0, kind="both", dt=0.5), [1, 2, 0.5])
    assert observables.avalanche_sizes(np.ones(5), 0.0).size == 0
    with pytest.raises(ValueError, match="kind must be one of"):
        observables.avalanche_sizes(series, 0.0, kind="up")


def test_log_binned_pdf_normalised_and_power_law():
    rng = np.random.default_rng(0)
    # Continuous Pareto with density ~ s^-2 on [1, inf).
    sizes = 1.0 / rng.random(200000)
    centers, density, counts = observables.log_binned_pdf(sizes, bins_per_decade=4,
                                                          discrete=False)
    edges_w = centers * (10 ** (1 / 8) - 10 ** (-1 / 8))
    assert np.sum(density * edges_w) == pytest.approx(1.0, rel=1e-6)
    ok = counts > 100
    slope = np.polyfit(np.log(centers[ok]), np.log(density[ok]), 1)[0]
    assert slope == pytest.approx(-2.0, abs=0.1)


def test_log_binned_pdf_discrete_no_spurious_zeros():
    rng = np.random.default_rng(1)
    sizes = rng.geometric(0.2, 50000)
    centers, density, counts = observables.log_binned_pdf(sizes, bins_per_decade=10)
    assert np.all(counts[:-1] > 0)
    lo = np.unique(np.floor(centers))
    assert len(lo) == len(centers)  # integer bins never repeat
    # Small sizes: each integer is its own bin, so density equals the empirical pmf.
    assert density[0] == pytest.approx(np.mean(sizes == 1), rel=1e-9)


def test_ensemble_mean_sem_iid():
    rng = np.random.default_rng(2)
    P, S, B, n = 3, 16, 20, 50
    x = rng.normal(1.0, 2.0, size=(P, S, B, n))
    out = observables.ensemble_mean_sem(x.sum(axis=3), np.full(B, n))
    np.testing.assert_allclose(out["mean"], x.mean(axis=(1, 2, 3)))
    true_sem = 2.0 / np.sqrt(S * B * n)
    assert np.all(out["sem"] > 0.6 * true_sem) and np.all(out["sem"] < 1.6 * true_sem)
    # With one seed only the block estimate exists; with one block only the ensemble one.
    one = observables.ensemble_mean_sem(x[:, :1].sum(axis=3), np.full(B, n))
    assert np.all(np.isnan(one["sem_ensemble"])) and np.all(np.isfinite(one["sem"]))
    single = observables.ensemble_mean_sem(x[:, :1, :1].sum(axis=3), np.full(1, n))
    assert np.all(np.isnan(single["sem"]))


def test_block_error_sees_time_correlation():
    # AR(1) with correlation time ~50 samples: a naive iid error would be ~10x too small.
    rng = np.random.default_rng(3)
    S, T, a = 1, 100000, 0.98
    noise = rng.normal(size=T)
    x = np.empty(T)
    x[0] = 0
    for t in range(1, T):
        x[t] = a * x[t - 1] + noise[t]
    B = 20
    sums = observables.block_means(x, B) * (T // B)
    out = observables.ensemble_mean_sem(sums.reshape(1, S, B), np.full(B, T // B))
    naive = x.std() / np.sqrt(T)
    true = np.sqrt((1 + a) / (1 - a)) * naive
    assert out["sem"][0] > 0.5 * true and out["sem"][0] > 4 * naive
