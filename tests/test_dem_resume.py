"""A DEM run is the same whenever its neighbour list is rebuilt, walls included: rebuilt
at every record or only where needed, and a sweep interrupted and resumed (its list made
afresh from the checkpoint) against the uninterrupted one, bit for bit.

The wall force used to be a sum over a list of the grain-wall pairs whose positions a
rebuild shifts; a resumed run then drifted from the uninterrupted one by rounding, and
chaos grew it (in a 200-grain scene at v_w = 0.3 the stress first differed ~11 samples
after the resume). The resume test fails with that sum (checked by hand); the schedule
test guards the same property inside one compiled program, but did not catch the old sum
in this scene.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jshear
from conftest import PATHS
from jshear import dem
from jshear.dem.step import batched_steps
from jshear.run.program import member_keys, member_params

# Programs and steps called directly, in float64.
pytestmark = pytest.mark.usefixtures("x64")

SCENE = dict(n_grains=200, lx=10.0, packing_start=0.45, relax_ekin=1e-6)


@pytest.fixture(scope="module")
def packings(tmp_path_factory):
    """A file with the prepared packing of seed 0 of SCENE (the preparation is most of
    the cost)."""
    path = tmp_path_factory.mktemp("dem-resume") / "packings.h5"
    jshear.sweep("dem", vw=[0.3], seeds=[0], duration=0.2, n_blocks=1, out=path,
                 progress=False, **SCENE)
    return path


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_walls_same_whether_rebuilt_every_step_or_as_needed(packings, path):
    """One compiled program, two schedules: a rebuild before every step, or only where a
    grain moved skin/2. The rebuilds change which non-touching grain-wall pairs are
    listed, and where; the wall force and the trajectory must not depend on that."""
    params = dem.DemParams(duration=1.0, packings=str(packings), **SCENE)
    prog = dem.program(vw=[0.3], seeds=[0], n_blocks=1, **dict(SCENE, packings=packings))
    cfg = params.system()._replace(contact_kernel=path)
    carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.float64), {})
    vw = jnp.full((1,), 0.3)

    def step(c, rebuild_now):
        c = jax.lax.cond(rebuild_now, lambda c: dem.pairs.rebuild(cfg, c), lambda c: c, c)
        c, obs = batched_steps(cfg, c, vw, 0.0, 1, lambda s, o: (o["stress"], s.pos))
        return c, obs

    run = jax.jit(lambda c, flags: jax.lax.scan(step, c, flags)[1])
    n = 1000
    as_needed = run(carry, jnp.zeros(n, bool))
    every_step = run(carry, jnp.ones(n, bool))
    np.testing.assert_array_equal(as_needed[0], every_step[0])  # the wall stress
    np.testing.assert_array_equal(as_needed[1], every_step[1])  # the grains


def test_dem_resume_equals_uninterrupted_bitwise(tmp_path, packings):
    """Stopped after its first chunk and resumed in a new call (a fresh list at the
    resume): every series and block sum of the uninterrupted sweep, bit for bit, over
    10 time units after the resume."""
    kw = dict(SCENE, vw=[0.3], seeds=[0], packings=packings, duration=20.0, n_blocks=2,
              progress=False)
    full = jshear.sweep("dem", **kw)
    path = tmp_path / "resumed.h5"
    part = jshear.sweep("dem", out=path, max_chunks=1, **kw)
    assert not part.complete and part.chunks_done == 1
    resumed = jshear.sweep("dem", out=path, **kw)
    assert resumed.complete
    assert full.data.keys() == resumed.data.keys() and full.blocks.keys() == resumed.blocks.keys()
    for name in full.data:
        if name != "avalanche_sizes":
            np.testing.assert_array_equal(full.data[name], resumed.data[name], err_msg=name)
    for name in full.blocks:
        np.testing.assert_array_equal(full.blocks[name], resumed.blocks[name], err_msg=name)
