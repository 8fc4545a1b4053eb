"""The mesoscopic model: against an independent numpy reference, limits, batching."""

import jax
import numpy as np
import pytest
from conftest import TOL

from jshear import _x64
import jshear
from jshear import meso
from jshear.run.program import member_keys
from reference import meso_numpy


@pytest.fixture(autouse=True)
def x64_mode():
    """jax's 64-bit mode for every test here: they call the rule and the single-member
    simulation directly (float64 cases; the counter-based generator's 32x32->64-bit
    multiplies in any dtype), outside jshear's own scoped entry points."""
    with _x64.scope():
        yield


def _scan_apply(model, mu0, delta, fresh):
    """jshear's rule fed given numbers: vmap over members, scan over steps."""
    def one(mu, d, fresh_t):
        def body(mu, f):
            mu, rec = model.apply_fn(mu, d, f)
            return mu, (rec.stress, rec.n_failed, rec.n_sb)
        return jax.lax.scan(body, mu, fresh_t)[1]
    return jax.jit(jax.vmap(one, in_axes=(0, 0, 1)))(mu0, delta, fresh)


@pytest.mark.heavy
@pytest.mark.parametrize("boundary", ["open", "periodic"])
@pytest.mark.parametrize("radius,merge_gap", [(1, 0), (1, 2), (0, 0), (2, 1)])
@pytest.mark.parametrize("measure", ["mean", "peak"])
def test_matches_numpy_reference(dtype, boundary, radius, merge_gap, measure):
    rng = np.random.default_rng(1)
    L, M, T = 24, 6, 300
    delta = np.array([0.0, 1e-3, 0.05, 0.2, 0.5, 1.0], dtype=dtype)
    mu0 = rng.random((M, L), dtype=dtype) if dtype == np.float32 else rng.random((M, L))
    fresh = rng.random((T, M, L)).astype(dtype)
    mu0 = mu0.astype(dtype)
    model = meso.lattice_model(L, radius=radius, boundary=boundary, measure=measure,
                               merge_gap=merge_gap, dtype=dtype)
    stress, n_failed, n_sb = map(np.asarray, _scan_apply(model, mu0, delta, fresh))
    ref = meso_numpy.run(mu0, delta, fresh, r=radius, periodic=boundary == "periodic",
                         merge_gap=merge_gap, measure=measure)
    assert stress.dtype == dtype
    np.testing.assert_allclose(stress, ref[0], rtol=TOL[dtype], atol=0)
    np.testing.assert_array_equal(n_failed, ref[1])
    np.testing.assert_array_equal(n_sb, ref[2])
    # The rule visits many cluster counts, not a degenerate case.
    assert len(np.unique(n_sb)) > 3


@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_tiny_delta_one_band_every_step(boundary):
    rec = meso.simulate(jax.random.PRNGKey(3), 1e-9, steps=3000, size=40, boundary=boundary)
    assert np.all(np.asarray(rec.n_sb) == 1)
    assert np.all(np.asarray(rec.n_failed) == 1)


@pytest.mark.parametrize("delta", [1.0, 1.5])
@pytest.mark.parametrize("boundary", ["open", "periodic"])
def test_large_delta_no_band(delta, boundary):
    rec = meso.simulate(jax.random.PRNGKey(4), delta, steps=500, size=40, boundary=boundary)
    assert np.all(np.asarray(rec.n_sb) == 0)
    assert np.all(np.asarray(rec.n_failed) == 40)


@pytest.mark.heavy
def test_quasistatic_stress_a_little_below_quarter():
    # Upper bound 1/4: the weakest site is the minimum of three fresh uniform numbers
    # (mean 1/4), and sites left weak earlier in the avalanche can only lower it.
    # Lower bound 0.20: the mean minimum of four uniforms; a stress below it would mean
    # the rule refreshes more than the failed site and its two neighbours.
    res = jshear.sweep("meso", delta=[1e-4], seeds=4, L=80, steps=60000, burn_in=5000,
                       progress=False)
    mean, sem = res.mean("stress")[0], res.sem("stress")[0]
    assert 0.20 < mean < 0.25
    assert sem < 2e-3


@pytest.mark.heavy
def test_stress_minimum_below_band_maximum():
    deltas = [0.001, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    res = jshear.sweep("meso", delta=deltas, seeds=4, L=80, steps=8000, burn_in=1000,
                       progress=False)
    stress, n_sb = res.mean("stress"), res.mean("n_sb")
    i_min, i_max = int(np.argmin(stress)), int(np.argmax(n_sb))
    assert 0 < i_min < len(deltas) - 1, stress          # an interior minimum
    assert stress[i_min] + 5 * res.sem("stress")[i_min] < stress[0]
    assert deltas[i_min] < deltas[i_max], (stress, n_sb)
    assert n_sb[0] == pytest.approx(1.0, abs=0.01) and n_sb[-1] == 0
    assert n_sb[i_max] > 3


@pytest.mark.heavy
def test_vmap_equals_loop_over_members(dtype):
    kw = dict(delta=[0.05, 0.4], seeds=3, L=32, steps=700, burn_in=100, dtype=dtype.name,
              series=("stress", "n_failed", "n_sb"), n_blocks=6, chunk_blocks=2)
    res = jshear.sweep("meso", progress=False, **kw)
    program = meso.program(**kw)
    keys = member_keys(program)
    S = len(program.seeds)
    for m in range(program.n_members):
        p, s = divmod(m, S)
        rec = meso.simulate(keys[m], kw["delta"][p], steps=700, burn_in=100, size=32,
                            dtype=dtype)
        np.testing.assert_array_equal(res.data["stress"][p, s], np.asarray(rec.stress))
        np.testing.assert_array_equal(res.data["n_sb"][p, s], np.asarray(rec.n_sb))
    assert res.data["stress"].dtype == dtype


@pytest.mark.heavy
def test_same_seed_same_result_and_seeds_differ():
    kw = dict(delta=[0.2], seeds=[5, 6], L=40, steps=500, burn_in=50, progress=False)
    a, b = jshear.sweep("meso", **kw), jshear.sweep("meso", **kw)
    np.testing.assert_array_equal(a.data["stress"], b.data["stress"])
    assert not np.array_equal(a.data["stress"][0, 0], a.data["stress"][0, 1])
    # A seed's series does not depend on which other seeds run beside it.
    c = jshear.sweep("meso", **{**kw, "seeds": [6]})
    np.testing.assert_array_equal(a.data["stress"][:, 1], c.data["stress"][:, 0])


@pytest.mark.parametrize("kwargs,match", [
    (dict(L=2), r"L \(lattice size\) must be in \[3, inf\]"),
    (dict(delta=[-0.1]), r"delta must be finite and >= 0"),
    (dict(delta=[float("nan")]), r"delta must be finite and >= 0"),
    (dict(delta=[float("inf")]), r"delta must be finite and >= 0"),
    (dict(steps=100, burn_in=100), r"steps must be > burn_in"),
    (dict(r=-1), r"r \(neighbour radius\) must be in \[0, inf\]"),
    (dict(boundary="closed"), r"boundary must be one of 'open', 'periodic'"),
    (dict(measure="median"), r"measure must be one of 'mean', 'onset', 'peak'"),
    (dict(seeds=0), r"seeds must be in \[1, inf\]"),
    (dict(dtype="float16"), r"dtype must be float32 or float64"),
    (dict(series=("n_sb",), observables=("stress",)), r"series 'n_sb' must be among the records"),
    (dict(n_blocks=0), r"n_blocks must be in \[1,"),
    (dict(merge_gap=-1), r"merge_gap must be in \[0,"),
    (dict(bogus=1), r"unexpected keyword argument 'bogus'"),
])
def test_bad_input_is_refused(kwargs, match):
    params = dict(delta=[0.1], seeds=2, L=16, steps=200, burn_in=10, progress=False)
    params.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jshear.sweep("meso", **params)


def test_unknown_model():
    with pytest.raises(ValueError, match="model must be one of"):
        jshear.sweep("lattice", delta=[0.1], seeds=1)


def test_lean_numpy_benchmark_reference_matches_the_plain_reference():
    """benchmarks/meso_lean.py, the speed reference, gives the plain reference's records
    (tests/reference/meso_numpy.py) on the same numbers, step by step."""
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).parent.parent / "benchmarks" / "meso_lean.py"
    spec = importlib.util.spec_from_file_location("meso_lean", path)
    lean_mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(lean_mod)
    rng = np.random.default_rng(3)
    B, L, T = 16, 24, 300
    mu = rng.random((B, L), dtype=np.float32)
    delta = np.linspace(0.0, 1.2, B).astype(np.float32)
    lean = lean_mod.LeanMeso(mu, delta)
    ref_mu = mu.copy()
    for _ in range(T):
        fresh = rng.random((B, L), dtype=np.float32)
        stress, n_failed, n_sb = lean.step(fresh)
        ref_mu, ref_stress, ref_failed, ref_sb = meso_numpy.step(ref_mu, delta, fresh)
        np.testing.assert_array_equal(stress, ref_stress)
        np.testing.assert_array_equal(n_failed, ref_failed)
        np.testing.assert_array_equal(n_sb, ref_sb)
        np.testing.assert_array_equal(lean.mu, ref_mu)
