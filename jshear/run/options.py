"""What every model's sweep shares, and building a model's Program from keyword arguments.

`sweep()` (and `jshear.dem.program`, `jshear.meso.program`) take one set of keyword
arguments: the sweep axis (e.g. `vw`), the shared options below, and the model's own
parameters (its `params_type`). `build` splits them, validates each in its own place and
asks the model for its Program.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jshear import models
from jshear import params as jparams
from jshear._checks import check_choice, check_int
from jshear.run.program import SweepOptions

SHARED = dict(seeds=None, seed=0, n_blocks=20, chunk_blocks=1, member_group=None,
              observables=None, series=None, part=None)
SHARED_HELP = dict(
    seeds="seeds per parameter value (an int S: 0..S-1) or a list of seed numbers",
    seed="base seed: member keys are fold_in(PRNGKey(seed), seed number)",
    n_blocks="time blocks, for block-averaged errors (chunks of work are whole blocks)",
    chunk_blocks="blocks per chunk of work (a checkpoint after each)",
    member_group="members run together in a compiled chunk: 'auto', 'all' or an int >= 1",
    observables="what to compute and store (default: all of the model's but those it "
                "computes only when asked, such as the DEM's profile_count)",
    series="records kept as full time series (default: the model's)",
    part="K/N: run only the K-th of N parts of the sweep (its seeds split into N groups); "
         "`jshear merge` joins the parts' files",
)


def check_seeds(seeds) -> tuple:
    """`seeds` as a tuple of distinct non-negative ints: an int S means 0..S-1."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        check_int("seeds", seeds, minimum=1)
        return tuple(range(int(seeds)))
    if seeds is None or isinstance(seeds, (str, bool)):
        raise ValueError(f"seeds must be an int >= 1 or a list of seed numbers, got {seeds!r}")
    try:
        seed_list = tuple(int(check_int("seeds[i]", s, minimum=0)) for s in seeds)
    except TypeError:
        raise ValueError(f"seeds must be an int >= 1 or a list of seed numbers, got {seeds!r}") from None
    if not seed_list:
        raise ValueError("seeds must be an int >= 1 or a non-empty list of seed numbers")
    if len(set(seed_list)) != len(seed_list):
        raise ValueError(f"seeds must be distinct, got {list(seed_list)}")
    return seed_list


def observable_names(observables) -> list:
    """The observables asked for, as a list of names."""
    return [observables] if isinstance(observables, str) else [str(n) for n in observables]


def select_observables(observables, series, spec: models.ObservableSpec):
    """The records and series a model computes and stores for the requested observables.

    Returns:
      (records, series): tuples of record names.
    """
    names = tuple(observable_names(observables))
    if not names:
        raise ValueError(f"observables must name at least one of {', '.join(spec.available)}")
    records = []
    for name in names:
        check_choice("observables", name, spec.available)
        for rec in spec.needs.get(name, (name,)):
            if rec not in records:
                records.append(rec)
    if series is None:
        series = [s for s in spec.default_series if s in records]
    elif isinstance(series, str):
        series = [series]
    series = [str(s) for s in series]
    for name in names:
        for rec in spec.needs_series.get(name, ()):
            if rec not in series:
                series.append(rec)
    for name in series:
        if name not in records:
            raise ValueError(f"series {name!r} must be among the records of the observables "
                             f"asked for: {', '.join(records)}")
    return tuple(records), tuple(series)


def resolve_member_group(value) -> int | None:
    """`member_group` as `SweepOptions.member_group`: "auto" (1 on a CPU, all members at
    once elsewhere), "all" / None (all at once) or an int >= 1 (also as a string, from
    the command line)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if value == "auto":
        return 1 if jax.default_backend() == "cpu" else None
    if value == "all" or value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"member_group must be 'auto', 'all' or an int >= 1; got {value!r}")
    return int(value)


def parse_part(part, n_seeds: int) -> tuple:
    """`part` ("K/N" or (K, N)) as (K, N) with 1 <= K <= N <= n_seeds, else a ValueError."""
    try:
        k, n = (part.split("/") if isinstance(part, str) else part)
        k, n = int(k), int(n)
    except (ValueError, TypeError):
        raise ValueError(f"part must be 'K/N' (the K-th of N parts, 1 <= K <= N), got "
                         f"{part!r}") from None
    if not 1 <= k <= n:
        raise ValueError(f"part must be 'K/N' with 1 <= K <= N, got {part!r}")
    if n > n_seeds:
        raise ValueError(f"part {part!r}: the sweep has {n_seeds} seeds, so at most "
                         f"{n_seeds} parts (parts split the seeds)")
    return k, n


def part_seeds(seeds: tuple, part: tuple) -> tuple:
    """The seeds of part (K, N): the K-th of N contiguous groups, as even as they go."""
    k, n = part
    return tuple(int(s) for s in np.array_split(np.asarray(seeds), n)[k - 1])


def resolve(model, *, seeds, seed=0, n_blocks=20, chunk_blocks=1, member_group=None,
            observables=None, series=None, part=None) -> SweepOptions:
    """The shared options of a sweep of `model`, validated (each error names its option)."""
    sweep_seeds = check_seeds(seeds)
    seed_list = sweep_seeds
    if part is not None:
        part = parse_part(part, len(sweep_seeds))
        seed_list = part_seeds(sweep_seeds, part)
    check_int("seed", seed, minimum=0)
    check_int("n_blocks", n_blocks, minimum=1)
    check_int("chunk_blocks", chunk_blocks, minimum=1, maximum=n_blocks)
    if observables is None:
        observables = model.observables.computed_by_default
    records, series = select_observables(observables, series, model.observables)
    group = resolve_member_group(model.member_group if member_group is None else member_group)
    return SweepOptions(seeds=seed_list, base_seed=int(seed), n_blocks=int(n_blocks),
                        chunk_blocks=int(chunk_blocks), member_group=group,
                        observables=tuple(observable_names(observables)), records=records,
                        series=series, part=part,
                        sweep_seeds=sweep_seeds if part is not None else ())


def split(model, kwargs: dict):
    """(axis values, shared options, model parameters) of one set of keyword arguments;
    an unknown name is a ValueError listing the allowed ones."""
    own = jparams.names(model.params_type)
    allowed = [model.axis] + list(SHARED) + own
    unknown = [k for k in kwargs if k not in allowed]
    if unknown:
        raise ValueError(f"{model.name}: unexpected keyword argument {unknown[0]!r}; its "
                         f"parameters are {', '.join(allowed)}")
    if model.axis not in kwargs:
        raise ValueError(f"{model.name}: the sweep axis {model.axis!r} is required")
    if kwargs.get("seeds") is None:
        raise ValueError(f"{model.name}: seeds is required (an int >= 1 or a list)")
    shared = {k: kwargs[k] for k in SHARED if k in kwargs}
    own_kwargs = {k: kwargs[k] for k in own if k in kwargs}
    return kwargs[model.axis], shared, own_kwargs


def build(model, **kwargs):
    """A model's Program from keyword arguments (see `jshear.sweep`).

    Args:
      model: a registered model name, or a model object.
    """
    params = None
    if isinstance(model, str):
        # Where the parameters import without the model's engine, they are made (and a
        # bad one named) before the engine's heavy imports.
        light = models.light_params_type(model)
        if light is not None:
            names = set(jparams.names(light))
            params = light(**{k: v for k, v in kwargs.items() if k in names})
        model = models.get(model)
    values, shared, own = split(model, kwargs)
    values = model.check_axis(values)
    options = resolve(model, **shared)
    if params is None:
        params = model.params_type(**own)
    program = model.build(values, params, options)
    if program.length_param is None:
        program = dataclasses.replace(program, length_param=model.length_param)
    return program
