"""Compile once per process, and phase times that exclude compilation (a repeated
sweep that doesn't compile again)."""

import numpy as np
import pytest
from conftest import DEM_SMALL

import jshear
from jshear.run import compilation

MESO = dict(L=12, steps=300, burn_in=30, n_blocks=3, progress=False)
PHASES = ("init", "burn_in", "run", "prepare", "warmup", "shear", "io", "load")


def test_counter_sees_a_compilation():
    import jax
    import jax.numpy as jnp
    before = compilation.totals()
    jax.jit(lambda x: jnp.cos(x) * 3.25)(jnp.ones(7)).block_until_ready()
    after = compilation.totals()
    assert after[1] > before[1] and after[0] > before[0]


def test_second_meso_sweep_compiles_nothing(tmp_path):
    first = jshear.sweep("meso", delta=[0.1, 0.4], seeds=3, out=tmp_path / "a.h5", **MESO)
    # The kept programs as keys (their count alone can't tell: earlier tests of the
    # process may have filled the MAX_PROGRAMS, and a new one then evicts the oldest).
    kept = list(compilation._programs)
    before = compilation.totals()[1]
    # Other seeds, other parameter values, another file: the same static configuration.
    again = jshear.sweep("meso", delta=[0.2, 0.9], seeds=[5, 6, 7], out=tmp_path / "b.h5",
                         **MESO)
    assert first.timing["compilations"] > 0
    assert again.timing["compilations"] == 0
    # Nothing in the process compiled, and jshear's kept programs served: none was added.
    assert compilation.totals()[1] == before and set(compilation._programs) == set(kept)
    # Another static configuration compiles anew (the cache is keyed by it).
    other = jshear.sweep("meso", delta=[0.2], seeds=3, **dict(MESO, L=13))
    assert other.timing["compilations"] > 0 and set(compilation._programs) - set(kept)


def test_second_dem_sweep_compiles_nothing(dem_small_file):
    kw = dict(DEM_SMALL, packings=dem_small_file, duration=0.4, n_blocks=2)
    jshear.sweep("dem", vw=[0.5], seeds=[0], **kw)
    again = jshear.sweep("dem", vw=[2.0], seeds=[1], **kw)
    assert again.timing["compilations"] == 0, again.timing


@pytest.mark.parametrize("model,kwargs", [
    ("meso", dict(delta=[0.1, 0.5], seeds=2, **dict(MESO, L=14))),
    ("dem", dict(vw=[1.0], seeds=[0], **dict(DEM_SMALL, duration=1.0, n_blocks=2,
                                                 max_neighbors=9))),
])
def test_phases_and_compilation_fit_in_the_total(model, kwargs, dem_small_file):
    if model == "dem":
        kwargs = dict(kwargs, packings=dem_small_file)
    before = compilation.totals()[1]
    res = jshear.sweep(model, **kwargs)
    t = res.timing
    # A fresh configuration: it compiled, apart from the work, and every compilation of
    # its phases is counted (some may come before them, e.g. checking the parameters).
    assert 0 < t["compilations"] <= compilation.totals()[1] - before
    assert t["compile_s"] > 0
    # Each phase's wall time is its own time plus the compile time inside it (nothing
    # else compiles meanwhile here), and the phases are disjoint spans of the total.
    assert all(t.get(f"{p}_s", 0.0) >= 0 for p in PHASES), t
    parts = sum(t.get(f"{p}_s", 0.0) for p in PHASES) + t["compile_s"]
    assert parts <= t["total_s"], t
    rate = t[f"{res.phases[2]}_{'site_updates' if model == 'meso' else 'particle_steps'}"]
    assert np.isfinite(rate / t[f"{res.phases[2]}_s"])
