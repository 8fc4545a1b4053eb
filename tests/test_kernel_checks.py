"""The compiled handlers (csrc/) check every buffer they are given: a buffer of the wrong
type or shape, in the batch or in one member's part, is an invalid-argument error that
names the handler, the buffer and both shapes, never a crash or an overrun; and the
steps' t (a runtime value that indexes the records) is refused outside [0, n_steps].

Each handler is called through `jax.ffi.ffi_call` on small buffers of zeros: first as
it should be, then with one buffer changed.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jshear import _x64
from jshear.dem import compiled_rebuild, compiled_steps, kernel

pytestmark = pytest.mark.skipif(
    not (kernel.available() and compiled_rebuild.available() and compiled_steps.available()),
    reason=f"no compiled handlers: {kernel.unavailable_reason()}")

N, NW, P, W = 3, 1, 4, 2  # grains, grains per wall, pairs, row slots
NT = N + 2 * NW
F64, I32 = np.float64, np.int32


@pytest.fixture(autouse=True)
def x64_mode():
    with _x64.scope():
        yield


def zeros(shape, dtype=F64):
    return jnp.zeros(shape, dtype)


def spec(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


# --- dem_contact ---------------------------------------------------------------------

CONTACT_IN = {"x": (NT,), "z": (NT,), "vx": (NT,), "vz": (NT,), "radius": (NT,),
              "omega": (NT,), "pair_i": ((P,), I32), "pair_j": ((P,), I32),
              "pair_meff": (P,), "pair_slot": ((P,), I32), "xi": (2, P)}
CONTACT_OUT = {"force": (N, 2), "torque": (N,), "xi (result)": (2, P), "wall_force": (2, 2),
               "excess": ((), np.bool_)}
LAW = dict(kn=F64(1e5), kt=F64(3e4), gamma_n=F64(10.0), gamma_t=F64(5.0), mu=F64(0.5),
           limit_damping=np.bool_(True), dt=F64(1e-4), lx=F64(4.0), lz=F64(10.0),
           max_overlap=F64(0.2), n_wall=np.int64(NW), friction=np.bool_(True),
           width=np.int64(W))
CONTACT_ATTRS = dict(law=LAW)


def _arrays(table, changed):
    out = {}
    for name, entry in table.items():
        shape, dtype = entry if entry and isinstance(entry[-1], type) else (entry, F64)
        if name in changed:
            shape, dtype = changed[name]
        out[name] = zeros(shape, dtype)
    return out


def contact(**changed):
    ins, outs = _arrays(CONTACT_IN, changed), _arrays(CONTACT_OUT, changed)
    ins["pair_slot"] = jnp.full(ins["pair_slot"].shape, W * N, ins["pair_slot"].dtype)
    call = jax.ffi.ffi_call(kernel.TARGET, [spec(x) for x in outs.values()])
    return jax.block_until_ready(call(*ins.values(), **CONTACT_ATTRS))


def test_contact_as_it_should_be():
    force, torque, xi, wall, excess = contact()
    assert force.shape == (N, 2) and not bool(excess)
    np.testing.assert_array_equal(force, 0.0)


@pytest.mark.parametrize("name, given, expected", [
    ("x", ((NT + 1,), F64), f"[{NT + 1}], expected [{NT}]"),
    ("omega", ((0,), F64), f"[0], expected [{NT}]"),
    ("pair_j", ((P + 1,), I32), f"[{P + 1}], expected [{P}]"),
    ("pair_slot", ((2, P), I32), f"[2, {P}], expected [{P}]"),  # a batch the others lack
    ("xi", ((2, P + 2), F64), f"[2, {P + 2}], expected [2, {P}]"),
    ("torque", ((N + 1,), F64), f"[{N + 1}], expected [{N}]"),
    ("wall_force", ((2,), F64), "[2], expected [2, 2]"),
    ("pair_meff", ((P,), I32), "int32, expected float64"),
])
def test_contact_names_the_buffer_and_both_shapes(name, given, expected):
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape(f"dem_contact: {name} is {expected}")):
        contact(**{name: given})


def test_contact_batch_checked():
    """Under vmap ("broadcast_all") every buffer has the batch in front; one whose batch
    is not the results' is refused, naming it."""
    ins, outs = _arrays(CONTACT_IN, {}), _arrays(CONTACT_OUT, {})
    batched_outs = [jax.ShapeDtypeStruct((3,) + x.shape, x.dtype) for x in outs.values()]
    ins = {k: jnp.broadcast_to(v, (3,) + v.shape) for k, v in ins.items()}
    ins["vz"] = zeros((2, NT))
    call = jax.ffi.ffi_call(kernel.TARGET, batched_outs)
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape(f"dem_contact: vz is [2, {NT}], expected [3, {NT}] "
                                       f"or [1, {NT}]")):
        jax.block_until_ready(call(*ins.values(), **CONTACT_ATTRS))


# --- dem_rebuild ---------------------------------------------------------------------

C = 4  # candidates per particle
REBUILD_IN = {"pos": (NT, 2), "cell": ((NT,), I32), "radius": (N,), "mass": (N,),
              "old_partner": ((W, N), I32), "old_xi": (2, P), "old_error": ((), np.uint8)}
REBUILD_OUT = {"idx": ((NT, C), I32), "error": ((), np.uint8), "partner": ((W, N), I32),
               "pair_slot": ((P,), I32), "slot_pair": ((W, N), I32), "pair_i": ((P,), I32),
               "pair_j": ((P,), I32), "pair_meff": (P,), "xi": (2, P), "flags": ((), I32)}
REBUILD_ATTRS = dict(lx=F64(3.0), lz=F64(3.0), wall_radius=F64(0.5), skin=F64(0.3),
                     cutoff_sq=F64(1.0), cells_x=np.int64(3), cells_z=np.int64(3),
                     capacity=np.int64(4))


def rebuild(**changed):
    ins, outs = _arrays(REBUILD_IN, changed), _arrays(REBUILD_OUT, changed)
    ins["mass"] = jnp.ones_like(ins["mass"])
    call = jax.ffi.ffi_call(compiled_rebuild.TARGET, [spec(x) for x in outs.values()])
    return jax.block_until_ready(call(*ins.values(), **REBUILD_ATTRS))


def test_rebuild_as_it_should_be():
    assert rebuild()[0].shape == (NT, C)


@pytest.mark.parametrize("name, given, expected", [
    ("cell", ((NT - 1,), I32), f"[{NT - 1}], expected [{NT}]"),
    ("mass", ((N + 1,), F64), f"[{N + 1}], expected [{N}]"),
    ("old_partner", ((W, N + 1), I32), f"[{W}, {N + 1}], expected [{W}, {N}]"),
    ("idx", ((NT + 1, C), I32), f"[{NT + 1}, {C}], expected [{NT}, {C}]"),
    ("slot_pair", ((W + 1, N), I32), f"[{W + 1}, {N}], expected [{W}, {N}]"),
    ("pair_j", ((P - 1,), I32), f"[{P - 1}], expected [{P}]"),
    ("xi", ((2, P + 1), F64), f"[2, {P + 1}], expected [2, {P}]"),
    ("old_error", ((), I32), "int32, expected uint8"),
])
def test_rebuild_names_the_buffer_and_both_shapes(name, given, expected):
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape(f"dem_rebuild: {name} is {expected}")):
        rebuild(**{name: given})


# --- dem_steps -----------------------------------------------------------------------

STEPS = 2  # n_steps
UPDATED = {"pos": (N, 2), "vel": (N, 2), "omega": (N,), "force": (N, 2), "torque": (N,),
           "wall_offset": (2,), "top_z": (), "top_vz": (), "time": (), "wall_force": (2, 2),
           "xi": (2, P), "status": ((), I32), "t": ((), I32), "need": ((), np.bool_),
           "rows": (STEPS, 7), "profile": (STEPS, 2, 1)}
STEPS_IN = {"radius": (N,), "mass": (N,), "inertia": (N,), "wall_x0": (2, NW),
            "pair_i": ((P,), I32), "pair_j": ((P,), I32), "pair_slot": ((P,), I32),
            "pair_meff": (P,), "reference": (NT, 2), "vw": ()}
STEPS_ATTRS = dict(CONTACT_ATTRS, n_steps=np.int64(STEPS), n_bins=np.int64(1),
                   with_profile=np.bool_(True), pressure=F64(1.0), wall_mass=F64(1.0),
                   z_bottom=F64(0.0), wall_radius=F64(0.5), skin=F64(0.3), drag=F64(0.0),
                   moves_top=np.bool_(True), margin=F64(0.1), bit_non_finite=np.int64(1),
                   bit_escaped=np.int64(2), bit_excess=np.int64(4))


def steps(batch=(), start=None, attrs=None, **changed):
    """The steps handler on zeros with `batch` in front (a changed buffer: as given;
    `attrs`: attributes changed)."""
    def batched(table):
        return {k: v if k in changed else jnp.broadcast_to(v, batch + v.shape)
                for k, v in _arrays(table, changed).items()}
    up, ins = batched(UPDATED), batched(STEPS_IN)
    for name in ("radius", "mass", "inertia"):
        ins[name] = jnp.ones_like(ins[name])
    ins["pair_slot"] = jnp.full_like(ins["pair_slot"], W * N)
    if start is not None:  # each member's t
        up["t"] = jnp.asarray(start, I32)
    call = jax.ffi.ffi_call(compiled_steps.TARGET, [spec(x) for x in up.values()],
                            input_output_aliases={k: k for k in range(len(up))})
    attrs = dict(STEPS_ATTRS, **(attrs or {}))
    return jax.block_until_ready(jax.jit(lambda *a: call(*a, **attrs))(
        *up.values(), *ins.values()))


def test_steps_as_it_should_be():
    out = steps()
    assert int(out[12]) == STEPS  # t: the chunk done


@pytest.mark.parametrize("name, given, expected", [
    ("pos", ((N, 3), F64), f"[{N}, 3], expected [{N}, 2]"),
    ("vel", ((N + 1, 2), F64), f"[{N + 1}, 2], expected [{N}, 2]"),
    ("force", ((N, 2), np.float32), "float32, expected float64"),
    ("mass", ((N + 1,), F64), f"[{N + 1}], expected [{N}]"),
    ("inertia", ((0,), F64), f"[0], expected [{N}]"),
    ("torque", ((1, N), F64), f"[1, {N}], expected [{N}]"),
    ("wall_x0", ((2, NW + 1), F64), f"[2, {NW + 1}], expected [2, {NW}]"),
    ("pair_j", ((P + 1,), I32), f"[{P + 1}], expected [{P}]"),
    ("pair_slot", ((P - 1,), I32), f"[{P - 1}], expected [{P}]"),
    ("pair_meff", ((P, 1), F64), f"[{P}, 1], expected [{P}]"),
    ("reference", ((NT - 1, 2), F64), f"[{NT - 1}, 2], expected [{NT}, 2]"),
    ("rows", ((STEPS + 1, 7), F64), f"[{STEPS + 1}, 7], expected [{STEPS}, 7]"),
    ("profile", ((STEPS, 2, 2), F64), f"[{STEPS}, 2, 2], expected [{STEPS}, 2, 1]"),
    ("status", ((2,), I32), "[2], expected []"),
    ("t", ((), F64), "float64, expected int32"),
    ("need", ((3,), np.bool_), "[3], expected []"),
])
def test_steps_names_the_buffer_and_both_shapes(name, given, expected):
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape(f"dem_steps: {name} is {expected}")):
        steps(**{name: given})


def test_steps_batch_checked():
    """Every buffer has the batch in front (none is shared): one whose batch differs is
    refused, naming it."""
    steps(batch=(3,))
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape("dem_steps: vw is [1], expected [3]")):
        steps(batch=(3,), vw=((1,), F64))


@pytest.mark.parametrize("margin", [-0.1, np.nan, np.inf])
def test_steps_margin_refused(margin):
    """The near list's margin must be finite and >= 0 (0: no near list); the call runs
    at 0 too."""
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape("dem_steps: margin must be finite and >= 0")):
        steps(attrs=dict(margin=F64(margin)))
    assert int(steps(attrs=dict(margin=F64(0.0)))[12]) == STEPS


@pytest.mark.parametrize("t, member", [(-1, 0), (STEPS + 1, 0), ([0, STEPS, -5], 2)])
def test_steps_t_out_of_range_refused(t, member):
    """t indexes the records of one member: outside [0, n_steps] (n_steps: the member is
    done) the call is refused at run time, naming t, the member and the range."""
    batch = np.shape(t)
    value = np.ravel(t)[member]
    with pytest.raises(jax.errors.JaxRuntimeError,
                       match=re.escape(f"dem_steps: t of member {member} is {value}, "
                                       f"outside [0, n_steps = {STEPS}]")):
        steps(batch=batch, start=t)
    steps(batch=batch, start=np.clip(t, 0, STEPS))
