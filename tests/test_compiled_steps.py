"""The shear steps as one compiled call (jshear.dem.compiled_steps, csrc/dem_steps.cc)
against the reference (`reference_steps`: jshear.dem.step.batched_steps), on the small
scene's sheared packings: the same trajectory and records to rounding at slow and fast
shear, bitwise independent of the batch and of the chunk's length (its rebuilds fall
elsewhere), the status flags, the derivative path and the switches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_md import dataclasses

from jshear import _x64, dem
from jshear import status as jstatus
from jshear.dem import compiled_rebuild, compiled_steps, kernel
from jshear.run.program import member_keys, member_params

pytestmark = pytest.mark.skipif(not compiled_steps.available(),
                                reason=f"no compiled steps: {compiled_steps.unavailable_reason()}")

SCENE = dict(n_grains=60, lx=8.0, packing_start=0.45, relax_ekin=1e-6, duration=1.0,
             sample_every=0.1)
N_BINS = 12


@pytest.fixture(autouse=True)
def x64_mode():
    with _x64.scope():
        yield


@pytest.fixture(scope="module")
def start(dem_small_file):
    """(cfg, carry): both seeds of the small sweep's packings, ready to shear."""
    with _x64.scope():
        prog = dem.program(vw=[1.0], seeds=[0, 1], n_blocks=1,
                           **dict(SCENE, packings=dem_small_file))
        cfg = dem.DemParams(**dict(SCENE, packings=str(dem_small_file),
                                   contact_kernel="compiled")).shear_system()
        carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.float64), {})
        return cfg, carry


def run(cfg, carry, vw, n_steps, compiled=True):
    fn = compiled_steps._steps if compiled else compiled_steps.reference_steps
    return jax.jit(lambda c, v: fn(cfg, 0.0, n_steps, N_BINS, c, v))(carry, jnp.asarray(vw))


# The physical state (the rows, the pair list and the history's place in it depend on
# when the list was last rebuilt; the history itself follows its pairs).
PHYSICAL = ("pos", "vel", "omega", "force", "torque", "wall_offset", "top_z", "top_vz",
            "wall_force", "time", "status")


def leaves(state):
    return [np.asarray(getattr(state, name)) for name in PHYSICAL]


@pytest.mark.heavy
@pytest.mark.parametrize("vw", [0.1, 10.0])
def test_matches_the_reference(start, vw):
    """2000 steps (with rebuilds: more at v_w = 10) on the compiled call and on the
    reference with the same compiled contact step and with the pure-JAX one: the same
    positions, records and profile sums to rounding (chaos grows the last-bit
    differences: the kernel's own test allows 1e-9 on positions)."""
    cfg, carry = start
    vws = [vw, vw]
    got_c, got_rows, got_prof = run(cfg, carry, vws, 2000)
    for path in ("compiled", "jax"):
        c = cfg._replace(contact_kernel=path)
        ref_c, ref_rows, ref_prof = run(c, carry, vws, 2000, compiled=False)
        np.testing.assert_allclose(got_c.state.pos, ref_c.state.pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got_c.state.vel, ref_c.state.vel, rtol=0, atol=1e-8)
        np.testing.assert_allclose(got_rows, ref_rows, rtol=0,
                                   atol=1e-8 * float(np.max(np.abs(ref_rows))))
        # a grain near a bin edge may fall in the neighbouring bin: compare the counts' sum
        np.testing.assert_array_equal(got_prof[..., 1, :].sum(-1), ref_prof[..., 1, :].sum(-1))
        np.testing.assert_allclose(got_prof[..., 0, :].sum(-1), ref_prof[..., 0, :].sum(-1),
                                   rtol=0, atol=1e-8 * cfg.n_grains * vw)
        assert np.array_equal(np.asarray(got_c.state.status), np.asarray(ref_c.state.status))
    stress = got_rows[:, 0, 2]  # the top wall's x force: it sheared
    assert np.std(stress) > 0.01
    assert int(np.max(np.asarray(got_c.state.status))) == 0


def test_member_alone_or_in_a_batch_bitwise(start):
    """A member's trajectory and records are the same bits alone and beside a member at
    another v_w (whose rebuilds make the batch rebuild it at other steps)."""
    cfg, carry = start
    first = jax.tree_util.tree_map(lambda x: x[:1], carry)
    alone = run(cfg, first, [0.3], 1500)
    both = run(cfg, carry, [0.3, 10.0], 1500)
    for a, b in zip(leaves(alone[0].state), leaves(both[0].state)):
        assert a[0].tobytes() == b[0].tobytes()
    assert np.asarray(alone[1])[:, 0].tobytes() == np.asarray(both[1])[:, 0].tobytes()
    assert np.asarray(alone[2])[:, 0].tobytes() == np.asarray(both[2])[:, 0].tobytes()


@pytest.mark.parametrize("margin", [0.005, dem.config.NEAR_MARGIN])
def test_near_list_gives_the_whole_lists_bits(start, margin):
    """The near list (pairs within r_i + r_j + margin, refreshed by the steps' travel)
    gives the bits of a test of every listed pair each step (margin 0), at slow and
    fast shear: a small margin refreshes it every few steps, the default every few
    dozen."""
    cfg, carry = start
    whole = run(cfg._replace(near_margin=0.0), carry, [0.3, 10.0], 1500)
    near = run(cfg._replace(near_margin=margin), carry, [0.3, 10.0], 1500)
    for a, b in zip(leaves(whole[0].state), leaves(near[0].state)):
        assert a.tobytes() == b.tobytes()
    assert np.asarray(whole[0].state.xi).tobytes() == np.asarray(near[0].state.xi).tobytes()
    assert np.asarray(whole[1]).tobytes() == np.asarray(near[1]).tobytes()
    assert np.asarray(whole[2]).tobytes() == np.asarray(near[2]).tobytes()


def _gas(carry, speed, seed=0):
    """The packing with random velocities of about `speed` added to every grain: a fast,
    dilating case (grains far from the mean flow)."""
    state = carry.state
    kick = speed * jax.random.normal(jax.random.PRNGKey(seed), state.vel.shape, state.vel.dtype)
    return dataclasses.replace(carry, state=dataclasses.replace(state, vel=state.vel + kick))


@pytest.mark.parametrize("budget", ["default", "small"])
@pytest.mark.parametrize("case", ["dense", "fast", "dilute"])
def test_lists_in_the_flow_frame_miss_no_touching_pair(start, case, budget):
    """The lists' clocks in the flow's frame (csrc/dem_steps.cc, Flow) against lists made
    anew at every step (a skin of 1e-9: a rebuild and a near-list refresh each step):
    the same bits, so no touching pair was ever missing from the list or the near list.
    dense: the packing at slow shear; fast: v_w = 10, the walls far faster than the
    grains beside them; dilute: v_w = 10 with every grain kicked at ~3 (a gas that
    spreads, the grains far from the mean flow). The small budget (skin 0.02, margin
    0.005: a few steps of the walls' travel) leaves the bound no slack: a clock that
    left out a term of it misses touching pairs there."""
    cfg, carry = start
    vws = {"dense": [0.3, 0.3], "fast": [10.0, 10.0], "dilute": [10.0, 3.0]}[case]
    if case == "dilute":
        carry = _gas(carry, 3.0)
    width = carry.state.partner.shape[-2]
    if budget == "small":
        cfg = cfg._replace(skin=0.02, near_margin=0.005)
        carry = dem.pairs.attach_list(cfg, carry.state, width)
    tight = cfg._replace(skin=1e-9)
    every = run(tight, dem.pairs.attach_list(tight, carry.state, width), vws, 600)
    flow = run(cfg, carry, vws, 600)
    for a, b in zip(leaves(every[0].state), leaves(flow[0].state)):
        assert a.tobytes() == b.tobytes()
    assert np.asarray(every[1]).tobytes() == np.asarray(flow[1]).tobytes()
    assert np.asarray(every[2]).tobytes() == np.asarray(flow[2]).tobytes()
    assert not np.any(np.asarray(flow[0].state.status))


def test_chunks_bitwise(start):
    """1200 steps in one call or as 700 then 500 (a fresh list at the split, as a
    resume makes): the same bits."""
    cfg, carry = start
    whole = run(cfg, carry, [1.0, 3.0], 1200)
    first = run(cfg, carry, [1.0, 3.0], 700)
    prog_carry = dem.pairs.attach_list(cfg, first[0].state, first[0].state.partner.shape[-2])
    second = run(cfg, prog_carry, [1.0, 3.0], 500)
    for a, b in zip(leaves(whole[0].state), leaves(second[0].state)):
        assert a.tobytes() == b.tobytes()
    rows = np.concatenate([np.asarray(first[1]), np.asarray(second[1])])
    assert rows.tobytes() == np.asarray(whole[1]).tobytes()


def test_status_flags(start):
    """A grain put above the top wall is flagged ESCAPED; a NaN velocity NON_FINITE."""
    cfg, carry = start
    s = carry.state
    pos = s.pos.at[0, 0, 1].set(s.top_z[0] + 5.0)
    vel = s.vel.at[1, 3, 0].set(jnp.nan)
    bad = dataclasses.replace(carry, state=dataclasses.replace(s, pos=pos, vel=vel))
    out = np.asarray(run(cfg, bad, [1.0, 1.0], 20)[0].state.status)
    assert out[0] & jstatus.ESCAPED
    assert out[1] & jstatus.NON_FINITE


@pytest.mark.heavy
def test_derivatives_are_the_references(start):
    """Forward-mode derivatives of the records with respect to the velocities: the
    custom JVP differentiates the reference."""
    cfg, carry = start
    vw = jnp.asarray([1.0, 1.0])

    def f(compiled):
        fn = compiled_steps._steps if compiled else compiled_steps.reference_steps

        def rows(vel):
            c = dataclasses.replace(carry, state=dataclasses.replace(carry.state, vel=vel))
            return fn(cfg, 0.0, 50, 0, c, vw)[1]
        return jax.jit(lambda v, t: jax.jvp(rows, (v,), (t,)))(
            carry.state.vel, jnp.full_like(carry.state.vel, 1e-3))
    (p_n, t_n), (p_r, t_r) = f(True), f(False)
    np.testing.assert_allclose(p_n, p_r, rtol=0, atol=1e-9 * float(np.max(np.abs(p_r))))
    np.testing.assert_array_equal(t_n, t_r)
    assert float(np.max(np.abs(t_r))) > 0


def test_switch_and_fallback(start):
    cfg, _ = start
    assert compiled_steps.uses_compiled(cfg)
    assert not compiled_steps.uses_compiled(cfg._replace(contact_kernel="jax"))
    assert not compiled_steps.uses_compiled(cfg._replace(compiled_steps=False))
    assert kernel.uses_compiled(cfg.contact_kernel)


def test_switches_are_part_of_the_program(monkeypatch, start, dem_small_file):
    """Programs made one after another in one process with the switches changed between
    them: their static keys (the key of the driver's compiled chunks) differ, and each
    one's chunk takes its own paths. The environment variables that once switched them
    ($JSHEAR_NATIVE_STEPS, $JSHEAR_NATIVE_REBUILD) change nothing."""
    _, carry = start
    vws = jnp.ones((2,))

    def made(**paths):
        prog = dem.program(vw=[1.0], seeds=[0, 1], n_blocks=1, contact_kernel="compiled",
                           **dict(SCENE, packings=dem_small_file), **paths)
        text = str(jax.make_jaxpr(lambda c: prog.record_fn(c, vws))(carry))
        return prog.static_key, (compiled_steps.TARGET in text,
                                 compiled_rebuild.TARGET in text)
    monkeypatch.setenv("JSHEAR_NATIVE_STEPS", "0")
    monkeypatch.setenv("JSHEAR_NATIVE_REBUILD", "0")
    runs = {paths: made(_compiled_steps=paths[0], _compiled_rebuild=paths[1])
            for paths in [(True, True), (False, True), (False, False), (True, True)]}
    assert len({key for key, _ in runs.values()}) == 3
    # (the compiled steps call the rebuild in their loop: compiled, or JAX's)
    assert {paths: ran for paths, (_, ran) in runs.items()} == {
        (True, True): (True, True), (False, True): (False, True),
        (False, False): (False, False)}
    with pytest.raises(ValueError, match="_compiled_steps must be True or False"):
        dem.program(vw=[1.0], seeds=[0], _compiled_steps="no", **SCENE)
    for margin in (-0.1, 2.0, float("nan"), "wide"):
        with pytest.raises(ValueError, match="_near_margin must be"):
            dem.program(vw=[1.0], seeds=[0], _near_margin=margin, **SCENE)


def test_bad_arguments_are_named(start):
    cfg, carry = start
    vw = jnp.ones((2,))
    with pytest.raises(ValueError, match="n_steps must be an int >= 1"):
        compiled_steps.steps(cfg, carry, vw, 0.0, 0)
    with pytest.raises(ValueError, match="n_bins must be an int >= 0"):
        compiled_steps.steps(cfg, carry, vw, 0.0, 10, -1)
    with pytest.raises(TypeError, match="drag must be a Python float"):
        jax.jit(lambda d: compiled_steps.steps(cfg, carry, vw, d, 10))(0.0)
