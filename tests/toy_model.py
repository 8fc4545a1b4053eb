"""A tiny third model, written only against jshear's model protocol: an AR(1) process
x <- a x + noise per member, the sweep axis a. It lives in tests/ and is registered at
run time (`jshear.models.register`), to show that the sweep, CLI, Result and plan need
nothing else. Its carry is a tuple (state, status), it has a burn-in (warm-up chunks) and
a grow hook, which the driver must tell apart from records.

Stationary: <x> = 0, <x^2> = noise^2 / (1 - a^2).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jshear import params as jparams
from jshear._checks import check_float, check_int
from jshear.models import ModelSpec, ObservableSpec
from jshear.params import normalise, param
from jshear.run.program import Hooks, Program, batched_fns


@dataclasses.dataclass(frozen=True)
class ToyParams:
    steps: int = param(400, "steps, burn-in included")
    burn_in: int = param(50, "steps dropped before recording")
    noise: float = param(1.0, "noise amplitude")
    strict: bool = param(True, "a test flag (bool on the command line)")

    def __post_init__(self):
        check_int("steps", self.steps, minimum=2)
        check_int("burn_in", self.burn_in, minimum=0, maximum=self.steps - 1)
        normalise(self, noise=check_float("noise", self.noise, minimum=0, min_open=True))


def _check_axis(values):
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.ndim != 1 or arr.size == 0 or np.any(np.abs(arr) >= 1):
        raise ValueError(f"a must be in (-1, 1), got {values!r}")
    return arr


def _build(values, params: ToyParams, options):
    grown = []

    def init_one(key, a):
        return ({"x": jnp.zeros((), jnp.float32), "key": key, "step": jnp.uint32(0)},
                jnp.int32(0))

    def record_one(carry, a):
        state, status = carry
        noise = jax.random.normal(jax.random.fold_in(state["key"], state["step"]), (),
                                  jnp.float32)
        x = a.astype(jnp.float32) * state["x"] + params.noise * noise
        out = {"x": x, "x2": x * x}
        return ({"x": x, "key": state["key"], "step": state["step"] + 1}, status), \
            {k: out[k] for k in options.records}

    fns = batched_fns(init_one, record_one)
    return Program(
        model="toy", param_name="a", param_values=values, options=options,
        config=dict(jparams.stored(params), **options.stored()), **dict(
            fns, status_fn=lambda carry: carry[1], time_fn=lambda carry: carry[0]["step"]),
        record_specs={k: ((), np.dtype(np.float32)) for k in options.records},
        steps_per_record=1, n_warmup_records=params.burn_in,
        n_records=params.steps - params.burn_in, time_per_record=1.0, work_per_step=1,
        work_unit="draws", phases=MODEL.phases,
        hooks=Hooks(grow_fn=lambda carry: grown.append(1) or carry))


MODEL = ModelSpec(
    name="toy", title="toy AR(1)", axis="a", axis_label="a", params_type=ToyParams,
    cli_axis=(0.0, 0.5), cli_seeds=2, member_group="all",
    observables=ObservableSpec(available=("x", "x2"), default_series=("x",)),
    phases=("init", "burn_in", "run"), length_param="steps", figures={},
    check_axis=_check_axis, build=_build, default_discard=lambda params: 0.0)
