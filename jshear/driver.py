"""`jshear.sweep`: run a model over parameter values x seeds, batched, chunked, resumable.

The driver knows nothing of the physics. A model hands it a `Program`: a single-member
`init_fn(key, param) -> state` and `record_fn(state, param) -> (state, records)` that
advances one record interval. The driver

* flattens parameter values x seeds into members and vmaps both functions over them,
  compiling each once (ahead of time, so compile time is measured apart);
* scans `record_fn` over a chunk of whole time blocks, then on the host checks every
  member's status, accumulates block sums, writes the chunk and a checkpoint of the
  state to the store (HDF5, or an in-memory HDF5 for `out=None`), and ticks the
  progress bar;
* resumes from the store's checkpoint: an interrupted sweep loses at most the chunk in
  flight, and a resumed sweep equals an uninterrupted one (same keys, same order).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jshear import io as jio
from jshear import status as jstatus
from jshear._checks import check_choice, check_int
from jshear.result import Result


@dataclasses.dataclass(frozen=True)
class Program:
    """What the sweep driver needs from a model (built by e.g. `jshear.meso.program`).

    The functions work on the whole batch of M members (member m = parameter m // S,
    seed m % S); a model written for one system gets them from `batched_fns`.

    Attributes:
      model: model name ("meso", "dem").
      param_name: name of the sweep axis ("delta", "vw").
      param_values: `[P]` values of the sweep axis.
      seeds: the S seed numbers.
      config: static configuration, JSON-serialisable; stored as HDF5 attributes.
      init_fn: `(keys [M, 2], params [M], timing: dict) -> carry`; may compile and
        time itself (adding to timing["compile_s"] and timing["<init phase>_s"]).
      record_fn: `(carry, params) -> (carry, {name: [M, ...]})`, one record interval;
        traceable (the driver scans and compiles it).
      steps_per_record: model steps per record interval (for the work count).
      n_warmup_records: record intervals run before recording (burn-in).
      n_records: record intervals recorded.
      record_names: records kept as block sums; series_names: also as full series.
      n_blocks: time blocks (for block-averaged errors; chunks are whole blocks).
      chunk_blocks: blocks per chunk of work.
      base_seed: member keys are fold_in(PRNGKey(base_seed), seed number).
      time_per_record: model time units per record interval.
      work_per_step: work per member per step (sites, grains).
      work_unit: its name, e.g. "site_updates", "particle_steps".
      phases: names of the (init, warm-up, run) phases in `Result.timing`.
      status_fn: optional `carry -> [M] int32` status bit masks (traceable).
      time_fn: optional `carry -> [M]` model time (for error messages).
      save_fn: `carry -> pytree of arrays` to checkpoint (default: the carry).
      load_fn: `list of arrays -> carry`, the inverse of save_fn's leaves.
      grow_fn: optional `carry -> carry` with more neighbour capacity; the driver calls
        it on a NEIGHBOR_OVERFLOW status and reruns the chunk.
      init_work: work done by `init_fn` per member, in `work_unit`s.
      record_specs: {name: (per-member shape, numpy dtype)} of the records.
      frame_fn: optional `carry -> {name: [M, ...]}`, a snapshot of every member, saved
        after initialisation and after every chunk (`Result.frames`).
      packing_fn: optional `carry -> (pytree, meta)` after initialisation: the prepared
        initial states per seed and a JSON-able dict of what made them, kept in the
        file's /packings for reuse (`jshear.dem.program(packings=...)`).
      member_group: members run together (vmapped) in a chunk; groups run one after
        another inside the same compiled chunk (`lax.map`). None: all members at once.
        Every carry leaf must have the member axis first. Not part of the sweep's
        identity: it changes the run time, not the physics (results agree to rounding).
    """

    model: str
    param_name: str
    param_values: np.ndarray
    seeds: tuple
    config: dict
    init_fn: Callable
    record_fn: Callable
    steps_per_record: int
    n_warmup_records: int
    n_records: int
    record_names: tuple
    series_names: tuple
    n_blocks: int
    chunk_blocks: int
    base_seed: int
    time_per_record: float
    work_per_step: int
    work_unit: str
    phases: tuple = ("init", "warmup", "run")
    status_fn: Callable | None = None
    time_fn: Callable | None = None
    save_fn: Callable | None = None
    load_fn: Callable | None = None
    grow_fn: Callable | None = None
    init_work: int = 0
    record_specs: dict = dataclasses.field(default_factory=dict)
    frame_fn: Callable | None = None
    packing_fn: Callable | None = None
    member_group: int | None = None

    @property
    def n_members(self) -> int:
        return len(self.param_values) * len(self.seeds)

    @property
    def block_len(self) -> int:
        return math.ceil(self.n_records / self.n_blocks)

    @property
    def chunk_len(self) -> int:
        return self.block_len * self.chunk_blocks

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.n_blocks / self.chunk_blocks)

    @property
    def n_warmup_chunks(self) -> int:
        return math.ceil(self.n_warmup_records / self.chunk_len)

    def __post_init__(self):
        check_int("n_blocks", self.n_blocks, minimum=1, maximum=self.n_records)
        if self.member_group is not None:
            check_int("member_group", self.member_group, minimum=1)
        check_int("chunk_blocks", self.chunk_blocks, minimum=1, maximum=self.n_blocks)

    def block_count(self) -> np.ndarray:
        """Records in each block `[n_blocks]` (the last ones may be shorter)."""
        start = np.arange(self.n_blocks) * self.block_len
        return np.clip(self.n_records - start, 0, self.block_len)

    def identity(self) -> dict:
        """Everything that defines the results: a resumed sweep must match it."""
        return dict(model=self.model, param_name=self.param_name,
                    param_values=[float(v) for v in self.param_values],
                    seeds=[int(s) for s in self.seeds], config=self.config)


def batched_fns(init_one, record_one, status_one=None, time_one=None):
    """Batched Program functions from single-member ones, by jax.vmap.

    Returns:
      dict with init_fn, record_fn, status_fn, time_fn, load_fn for `Program(**...)`.
    """
    init_v = jax.jit(jax.vmap(init_one))

    def init_fn(keys, params, timing):
        tc = time.perf_counter()
        compiled = init_v.lower(keys, params).compile()
        timing["compile_s"] = timing.get("compile_s", 0.0) + time.perf_counter() - tc
        return compiled(keys, params)

    shapes = {}

    def load_fn(leaves, keys, params):
        if "tree" not in shapes:
            shapes["tree"] = jax.tree_util.tree_structure(jax.eval_shape(init_v, keys, params))
        return jax.tree_util.tree_unflatten(shapes["tree"], [jnp.asarray(x) for x in leaves])

    return dict(init_fn=init_fn, record_fn=jax.vmap(record_one),
                status_fn=None if status_one is None else jax.vmap(status_one),
                time_fn=None if time_one is None else jax.vmap(time_one), load_fn=load_fn)


def check_seeds(seeds) -> tuple:
    """`seeds` as a tuple of distinct non-negative ints: an int S means 0..S-1."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        check_int("seeds", seeds, minimum=1)
        return tuple(range(int(seeds)))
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


def select_observables(observables, series, *, available, needs=None, needs_series=None,
                       default_series=()):
    """The records and series a model computes and stores for the requested observables.

    Args:
      observables: names asked for (each among `available`).
      series: names to store as full series; None: `default_series` among the records.
      needs: {observable: records it is made of} (default: the record of its own name).
      needs_series: {observable: records it needs as full series} (e.g. avalanche sizes
        need the stress series).

    Returns:
      (records, series): tuples of record names.
    """
    needs, needs_series = needs or {}, needs_series or {}
    if isinstance(observables, str):
        observables = (observables,)
    names = tuple(observables)
    if not names:
        raise ValueError(f"observables must name at least one of {', '.join(available)}")
    records = []
    for name in names:
        check_choice("observables", name, available)
        for rec in needs.get(name, (name,)):
            if rec not in records:
                records.append(rec)
    if series is None:
        series = [s for s in default_series if s in records]
    elif isinstance(series, str):
        series = [series]
    series = list(series)
    for name in names:
        for rec in needs_series.get(name, ()):
            if rec not in series:
                series.append(rec)
    for name in series:
        if name not in records:
            raise ValueError(f"series {name!r} must be among the records of the observables "
                             f"asked for: {', '.join(records)}")
    return tuple(records), tuple(series)


def member_keys(program: Program) -> jax.Array:
    """`[M, 2]` uint32 keys; member m = (parameter m // S, seed m % S).

    The key depends on the seed number only, so the same seed gives the same initial
    state at every parameter value (common random numbers across the sweep axis).
    """
    base = jax.random.PRNGKey(program.base_seed)
    keys = jnp.stack([jax.random.fold_in(base, s) for s in program.seeds])
    return jnp.tile(keys, (len(program.param_values), 1))


def member_params(program: Program, dtype) -> jax.Array:
    return jnp.asarray(np.repeat(program.param_values, len(program.seeds)), dtype=dtype)


def resolve_member_group(value) -> int | None:
    """A model's `member_group` option as `Program.member_group`: "auto" (1 on a CPU,
    all members at once elsewhere), "all" / None (all at once) or an int >= 1 (also
    as a string, from the command line)."""
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if value == "auto":
        return 1 if jax.default_backend() == "cpu" else None
    if value == "all" or value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"member_group must be 'auto', 'all' or an int >= 1; got {value!r}")
    return int(value)


def _in_member_groups(chunk_fn, group: int | None, n_members: int):
    """`chunk_fn(carry, params, n_active) -> (carry, records)` run on groups of `group`
    members one after another (`lax.map`), inside one compiled program.

    Carry leaves are `[M, ...]`, records `[chunk_len, M, ...]` (or None), as for the
    whole batch. The last group is padded with copies of the last member, whose results
    are dropped. On a CPU a small group keeps a member's working set in cache: vmapped
    over 8 members of 800 grains, each step streams 8x the arrays through the same
    fusions and runs 2x slower per member than one member alone (benchmarks/RESULTS.md).
    """
    if group is None or group >= n_members:
        return chunk_fn
    n_groups = -(-n_members // group)
    pad = n_groups * group - n_members

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
        return x.reshape((n_groups, group) + x.shape[1:])

    def grouped(carry, params, n_active):
        carry, records = jax.lax.map(lambda cp: chunk_fn(cp[0], cp[1], n_active),
                                     jax.tree_util.tree_map(split, (carry, params)))
        carry = jax.tree_util.tree_map(
            lambda x: x.reshape((n_groups * group,) + x.shape[2:])[:n_members], carry)
        records = jax.tree_util.tree_map(  # [G, T, g, ...] -> [T, M, ...]
            lambda x: jnp.moveaxis(x, 0, 1).reshape(
                (x.shape[1], n_groups * group) + x.shape[3:])[:, :n_members], records)
        return carry, records
    return grouped


def _masked_scan(step_fn, state, param, n_active, length):
    """Scan `step_fn` `length` times; steps at index >= n_active leave the state as is."""
    def body(carry, i):
        new, out = step_fn(carry, param)
        active = i < n_active
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, carry)
        return carry, out
    return jax.lax.scan(body, state, jnp.arange(length))


class _Clock:
    def __init__(self, timing: dict):
        self.timing = timing

    def add(self, key: str, seconds: float):
        self.timing[key] = self.timing.get(key, 0.0) + seconds


def run_program(program: Program, *, out=None, progress: bool = True, resume: bool = True,
                overwrite: bool = False, max_chunks: int | None = None) -> Result:
    """Run a Program; see `sweep` for the arguments."""
    if max_chunks is not None:
        check_int("max_chunks", max_chunks, minimum=1)
    dtype = jnp.dtype(program.config.get("dtype", "float32"))  # of the sweep axis values
    with jio.SweepStore.open(out, program, resume=resume,
                             overwrite=overwrite) as store:
        if not store.complete:
            _drive(program, store, progress=progress, max_chunks=max_chunks, dtype=dtype)
        return store.to_result()


def _drive(program: Program, store, *, progress, max_chunks, dtype):
    from tqdm import tqdm

    init_phase, warm_phase, run_phase = program.phases
    unit = program.work_unit
    clock = _Clock(store.timing)
    keys = member_keys(program)
    params = member_params(program, dtype)
    M = program.n_members
    P, S = len(program.param_values), len(program.seeds)
    chunk_len = program.chunk_len
    work_per_record = program.steps_per_record * program.work_per_step * M
    t0 = time.perf_counter()

    def chunk_of(step_fn):
        return _in_member_groups(
            lambda carry, params, n_active: _masked_scan(step_fn, carry, params, n_active,
                                                         chunk_len),
            program.member_group, M)

    advance = chunk_of(program.record_fn)
    # Records unused: XLA drops them.
    warm_chunk = chunk_of(lambda c, p: (program.record_fn(c, p)[0], None))

    def warm(carry, params, n_active):
        return warm_chunk(carry, params, n_active)[0]

    compiled = {}

    def compiled_fn(name, fn, *args):
        if name not in compiled:
            tc = time.perf_counter()
            compiled[name] = jax.jit(fn).lower(*args).compile()
            clock.add("compile_s", time.perf_counter() - tc)
        return compiled[name]

    def run_chunk(name, fn, carry, n_active):
        """Run one chunk; on neighbour overflow grow the capacity and rerun it."""
        for _ in range(8):
            out = compiled_fn(name, fn, carry, params, jnp.int32(chunk_len))(
                carry, params, jnp.int32(n_active))
            out = jax.block_until_ready(out)
            new_carry = out[0] if isinstance(out, tuple) else out
            if program.grow_fn is None or program.status_fn is None:
                return out
            codes = np.asarray(program.status_fn(new_carry))
            if not np.any(codes & jstatus.NEIGHBOR_OVERFLOW):
                return out
            carry = program.grow_fn(carry)
            clock.timing["neighbor_regrowths"] = clock.timing.get("neighbor_regrowths", 0) + 1
            compiled.clear()  # shapes changed: recompile
        return out

    if store.state is None:
        ti, compile_before = time.perf_counter(), clock.timing.get("compile_s", 0.0)
        carry = jax.block_until_ready(program.init_fn(keys, params, clock.timing))
        compile_during = clock.timing.get("compile_s", 0.0) - compile_before
        clock.add(f"{init_phase}_s", time.perf_counter() - ti - compile_during)
        clock.timing[f"{init_phase}_{unit}"] = (clock.timing.get(f"{init_phase}_{unit}", 0)
                                                + program.init_work * M)
        _check_status(program, carry, "after initialisation")
        tw = time.perf_counter()
        _write_frame(program, store, 0, carry)
        packings = None if program.packing_fn is None else program.packing_fn(carry)
        store.commit_init(_saved(program, carry), packings=packings)
        clock.add("io_s", time.perf_counter() - tw)
    else:
        carry = program.load_fn(store.state, keys, params)

    total = program.n_warmup_chunks + program.n_chunks
    done = store.warmup_chunks_done + store.chunks_done
    bar = tqdm(total=total, initial=done, desc=f"{program.model} sweep ({P}x{S} members)",
               disable=not progress, unit="chunk")
    ran = 0
    try:
        while store.warmup_chunks_done < program.n_warmup_chunks:
            if max_chunks is not None and ran >= max_chunks:
                return
            k = store.warmup_chunks_done
            n_active = min(chunk_len, program.n_warmup_records - k * chunk_len)
            tr = time.perf_counter()
            carry = run_chunk("warmup", warm, carry, n_active)
            clock.add(f"{warm_phase}_s", time.perf_counter() - tr)
            clock.timing[f"{warm_phase}_{unit}"] = (clock.timing.get(f"{warm_phase}_{unit}", 0)
                                                    + n_active * work_per_record)
            _check_status(program, carry, f"in warm-up chunk {k}")
            tw = time.perf_counter()
            store.commit_warmup(k + 1, _saved(program, carry))
            clock.add("io_s", time.perf_counter() - tw)
            ran += 1
            bar.update(1)

        while store.chunks_done < program.n_chunks:
            if max_chunks is not None and ran >= max_chunks:
                return
            k = store.chunks_done
            r0 = k * chunk_len
            n_active = int(min(chunk_len, program.n_records - r0))
            tr = time.perf_counter()
            carry, records = run_chunk("run", advance, carry, n_active)
            records = {name: np.moveaxis(np.asarray(rec), 0, 1)  # [M, chunk_len, ...]
                       for name, rec in jax.device_get(records).items()}
            clock.add(f"{run_phase}_s", time.perf_counter() - tr)
            clock.timing[f"{run_phase}_{unit}"] = (clock.timing.get(f"{run_phase}_{unit}", 0)
                                                   + n_active * work_per_record)
            _check_status(program, carry, f"in chunk {k}")
            _check_records(program, records, n_active, r0)

            tw = time.perf_counter()
            b0 = k * program.chunk_blocks
            nb = min(program.chunk_blocks, program.n_blocks - b0)
            block_sums, series = {}, {}
            for name in program.record_names:
                rec = records[name].reshape((P, S) + records[name].shape[1:])
                valid = np.arange(rec.shape[2]) < n_active
                masked = np.where(valid.reshape((1, 1, -1) + (1,) * (rec.ndim - 3)), rec, 0)
                blocks = masked.reshape((P, S, program.chunk_blocks, program.block_len) + rec.shape[3:])
                block_sums[name] = blocks.sum(axis=3, dtype=float)[:, :, :nb]
                if name in program.series_names:
                    series[name] = rec[:, :, :n_active]
            store.write_chunk(k, b0, block_sums, r0, series)
            _write_frame(program, store, k + 1, carry)
            store.commit_chunk(k + 1, _saved(program, carry))
            clock.add("io_s", time.perf_counter() - tw)
            ran += 1
            bar.update(1)
        store.finish()
    finally:
        bar.close()
        clock.add("total_s", time.perf_counter() - t0)
        store.save_timing()


def _write_frame(program: Program, store, index: int, carry):
    if program.frame_fn is None:
        return
    records = min(index * program.chunk_len, program.n_records)
    t = (program.n_warmup_records + records) * program.time_per_record
    store.write_frame(index, t, jax.device_get(program.frame_fn(carry)))


def _saved(program: Program, carry):
    return carry if program.save_fn is None else program.save_fn(carry)


def _member(program: Program, m: int) -> dict:
    S = len(program.seeds)
    return {program.param_name: float(program.param_values[m // S]),
            "seed": int(program.seeds[m % S])}


def _check_status(program: Program, carry, where: str):
    if program.status_fn is None:
        return
    codes = np.asarray(program.status_fn(carry))
    bad = np.flatnonzero(codes)
    if bad.size == 0:
        return
    m = int(bad[0])
    member = _member(program, m)
    t = None
    if program.time_fn is not None:
        t = float(np.asarray(program.time_fn(carry))[m])
    when = f" at t = {t:.6g}" if t is not None else ""
    others = f" ({bad.size - 1} other members also failed)" if bad.size > 1 else ""
    raise jstatus.SimulationError(
        f"{program.model} member {member}{when} {where}: {jstatus.describe(codes[m])}{others}",
        code=int(codes[m]), member=member, time=t)


def _check_records(program: Program, records, n_active: int, r0: int):
    for name, rec in records.items():
        rec = np.asarray(rec)[:, :n_active]
        if np.issubdtype(rec.dtype, np.floating) and not np.all(np.isfinite(rec)):
            flat = ~np.isfinite(rec.reshape(rec.shape[0], rec.shape[1], -1)).all(axis=2)
            m, i = map(int, np.argwhere(flat)[0])
            t = (program.n_warmup_records + r0 + i) * program.time_per_record
            raise jstatus.SimulationError(
                f"{program.model} member {_member(program, m)} at t = {t:.6g}: "
                f"record {name!r} is not finite", code=jstatus.NON_FINITE,
                member=_member(program, m), time=t)


_DRIVER_OPTIONS = ("out", "progress", "resume", "overwrite", "max_chunks")


def sweep(model: str, *, out=None, progress: bool = True, resume: bool = True,
          overwrite: bool = False, max_chunks: int | None = None, **params) -> Result:
    """Run a model over a grid of parameter values x seeds.

    Examples:
      >>> res = jshear.sweep("meso", delta=[0.01, 0.1, 0.5], seeds=8, L=80,
      ...                    steps=20000, burn_in=2000, out="meso.h5")
      >>> res.mean("n_sb"), res.sem("n_sb")          # arrays [n_delta]

    Args:
      model: "meso" (parameters: `jshear.meso.program`) or "dem" (`jshear.dem.program`).
      out: HDF5 path written as the sweep goes; None keeps the result in memory.
      progress: show a tqdm progress bar over chunks.
      resume: if `out` holds an unfinished sweep with the same parameters, go on from
        its last finished chunk; a finished one is loaded, not rerun.
      overwrite: replace an `out` file written by a different sweep (else an error).
      max_chunks: run at most this many chunks in this call, then return the partial
        result (`result.complete` is False); a later call resumes. For time-limited jobs.
      **params: the model's parameters, e.g. delta=[...], seeds=8, L=80.

    Returns:
      Result: `.data`, `.mean(name)`, `.sem(name)`, `.params`, `.timing`.
    """
    programs = _programs()
    if model not in programs:
        raise ValueError(f"model must be one of {', '.join(map(repr, programs))}; got {model!r}")
    builder = programs[model]
    try:
        inspect.signature(builder).bind(**params)
    except TypeError as err:
        allowed = [p for p in inspect.signature(builder).parameters]
        raise ValueError(f"sweep({model!r}): {err}; its parameters are {', '.join(allowed)} "
                         f"and the driver's {', '.join(_DRIVER_OPTIONS)}") from None
    program = builder(**params)
    return run_program(program, out=out, progress=progress, resume=resume,
                       overwrite=overwrite, max_chunks=max_chunks)


def _programs() -> dict:
    from jshear import meso
    progs = {"meso": meso.program}
    try:
        from jshear import dem
    except ImportError:
        return progs
    if hasattr(dem, "program"):
        progs["dem"] = dem.program
    return progs
