"""Running a sweep's Program in one process: batched, chunked, resumable (`run_program`;
`jshear.sweep` in `jshear.run.sweeps` chooses this or workers).

The driver knows nothing of the physics, nor any model by name: it runs the
`jshear.run.program.Program` a model built (`jshear.run.options.build`). The driver

* runs the Program's batched `record_fn` (vmapped over members by the model), compiled
  once per chunk shape ahead of time so that compile time is measured apart;
* scans it over a chunk of whole time blocks, then on the host checks every member's
  status, accumulates block sums, writes the chunk and a checkpoint of the state to the
  store (HDF5, or an in-memory HDF5 for `out=None`), and ticks the progress bar;
* resumes from the store's checkpoint: a sweep killed at any instant loses at most the
  chunk in flight (`jshear.io.SweepStore`), and a resumed sweep equals an uninterrupted
  one (same keys, same order);
* stops gracefully on SIGTERM or SIGINT (`jshear.run.stopping`): the chunk in flight is
  finished and committed, then `SweepStopped` says how to resume.
"""

from __future__ import annotations

import os
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np

from jshear import io as jio
from jshear import status as jstatus
from jshear._checks import check_int
from jshear.io import commits
from jshear.result import Result
from jshear.run import compilation
from jshear.run import devices as jdevices
from jshear.run.program import (Program, member_keys, member_params, overflowed,
                                saved_leaves, until_fits)
from jshear.run.stopping import Signals

# A chunk's records are held in memory at once (on the device and on the host):
# refuse a sweep whose chunk would need more than this share of the available memory.
CHUNK_MEMORY_SHARE = 0.25

# A test's hook: called with the chunk's kind ("warmup" or "run") as each chunk starts,
# in flight (tests/test_signals.py holds a chunk with it, in place of a long one).
_chunk_started = None


def _masked_scan(step_fn, state, param, n_active, length):
    """Scan `step_fn` `length` times; steps at index >= n_active leave the state as is."""
    def body(carry, i):
        new, out = step_fn(carry, param)
        active = i < n_active
        carry = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, carry)
        return carry, out
    return jax.lax.scan(body, state, jnp.arange(length))


def _add(timing: dict, key: str, value):
    timing[key] = timing.get(key, 0) + value


def _human(n_bytes: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n_bytes < 1024 or unit == "PiB":
            return f"{n_bytes:.3g} {unit}"
        n_bytes /= 1024
    return f"{n_bytes:.3g} EiB"


def _available_memory() -> int:
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62


def check_sizes(program: Program, out):
    """Refuse, before anything runs, a sweep whose records can't fit: one chunk's
    records in memory, or the file (on disk, or in memory for out=None)."""
    sizes = jio.record_bytes(program)
    per_record = sizes.pop("per_record")
    chunk = program.chunk_len * program.n_members * per_record
    memory = _available_memory()
    advice = ("record less often (sample_every), keep fewer series (series=[...]) or run "
              "less time (duration / steps)")
    if chunk > CHUNK_MEMORY_SHARE * memory:
        raise ValueError(
            f"the records of one chunk would need {_human(chunk)} ({program.chunk_len} "
            f"records x {program.n_members} members x {per_record} bytes), more than "
            f"{CHUNK_MEMORY_SHARE:.0%} of the {_human(memory)} of memory available: use more "
            f"n_blocks (smaller chunks), or {advice}")
    total = sum(sizes.values())
    if out is None:
        room, where = memory, "memory available (out=None keeps the file in memory)"
    else:
        folder = os.path.dirname(os.path.abspath(os.fspath(out)))
        room, where = shutil.disk_usage(folder).free, f"free disk space in {folder!r}"
    if total > room:
        raise ValueError(
            f"the sweep's records would need {_human(total)} (series {_human(sizes['series'])}, "
            f"time axis {_human(sizes['time'])}, block sums {_human(sizes['blocks'])}), more "
            f"than the {_human(room)} of {where}: {advice}")


def run_program(program: Program, *, out=None, progress: bool = True, resume: bool = True,
                overwrite: bool = False, max_chunks: int | None = None,
                on_chunk=None, devices=None, extend: bool = False) -> Result:
    """Run a Program; see `sweep` for the arguments. `on_chunk(chunks done)` is called
    after each chunk is committed (a worker's progress report)."""
    if max_chunks is not None:
        check_int("max_chunks", max_chunks, minimum=1)
    devices = jdevices.resolve(devices)[:program.n_members]
    jio.check_out(out)
    check_sizes(program, out)
    dtype = jnp.dtype(program.config.get("dtype", "float32"))  # of the sweep axis values
    with jio.SweepStore.open(out, program, resume=resume, overwrite=overwrite,
                             extend=extend) as store:
        if not store.complete:
            with Signals() as signals:
                try:
                    _drive(program, store, progress=progress, max_chunks=max_chunks,
                           dtype=dtype, on_chunk=on_chunk, devices=devices, signals=signals)
                except commits.WriteError as err:
                    raise _write_failed(program, store, err) from err
        return store.to_result()


def _committed(program: Program, store) -> str:
    if store.warmup_chunks_done < program.n_warmup_chunks:
        return (f"{store.warmup_chunks_done} of its {program.n_warmup_chunks} warm-up chunks "
                f"and none of its {program.n_chunks} recorded chunks")
    return f"{store.chunks_done} of its {program.n_chunks} chunks"


def _resume_hint(store) -> str:
    if store.in_memory:
        return "nothing is kept with out=None: give out=<file> to make a sweep resumable"
    return (f"{store.path!r} keeps them: run the same call again (the same jshear.sweep "
            f"arguments, or the same command line) to resume")


def _write_failed(program: Program, store, err: commits.WriteError) -> commits.WriteError:
    """The WriteError to raise: what failed, what the file keeps, how to go on."""
    message = (f"{err}. The sweep stopped with {_committed(program, store)} committed; "
               f"{_resume_hint(store)} once the cause is mended (free space, quota, a "
               f"writable folder)")
    return commits.write_error(message, err, err.filename)


class _Chunks:
    """The compiled chunk functions of a Program: warm-up and recording chunks, each
    `(carry, params, n_active) -> (carry, records)` (records None in the warm-up), compiled
    on first use and again after a capacity growth changes the carry's shapes. The
    members are split over `devices` (`jshear.run.devices.across`), then run in groups."""

    def __init__(self, program: Program, params, timing: dict, devices: list):
        self.program, self.timing, self.devices = program, timing, devices
        self.home = jdevices.home(devices)  # where inputs and outputs live
        self.params = jax.device_put(params, self.home)
        length, group, M = program.chunk_len, program.options.member_group, program.n_members
        per_device = jdevices.members_per_device(M, devices)

        def chunk_of(step_fn):
            # carry and params [M, ...], n_active the same for all; records [T, M, ...]
            axes = dict(in_axes=(0, 0, None), out_axes=(0, 1))
            return jdevices.across(jdevices.in_groups(
                lambda carry, params, n_active: _masked_scan(step_fn, carry, params, n_active,
                                                             length), group, per_device, **axes),
                devices, M, **axes)
        self.fns = {"run": chunk_of(program.record_fn),
                    # Records unused: XLA drops them.
                    "warmup": chunk_of(lambda c, p: (program.record_fn(c, p)[0], None))}
        self.compiled = {}

    def _compiled(self, name, carry):
        if name not in self.compiled:
            program = self.program
            key = None if program.static_key is None else (
                program.static_key, name, program.chunk_len, program.options.member_group,
                program.n_members, tuple(d.id for d in self.devices),
                compilation.shapes_of(carry, self.params))
            self.compiled[name] = compilation.cached(key, lambda: jax.jit(
                self.fns[name], in_shardings=self.home, out_shardings=self.home).lower(
                carry, self.params, jnp.int32(program.chunk_len)).compile())
        return self.compiled[name]

    def run(self, name: str, carry, n_active: int):
        """One chunk; on neighbour overflow the capacity grows and the chunk reruns."""
        program = self.program
        if _chunk_started is not None:
            _chunk_started(name)

        def attempt(carry):
            carry = jax.device_put(carry, self.home)  # a no-op but for the first chunk
            out = jax.block_until_ready(
                self._compiled(name, carry)(carry, self.params, jnp.int32(n_active)))
            over = (program.hooks.grow_fn is not None and program.status_fn is not None
                    and overflowed(program.status_fn(out[0])))
            return out, over

        def grow(carry):
            self.compiled.clear()  # shapes change: recompile
            return program.hooks.grow_fn(carry)
        out, _ = until_fits(attempt, grow, carry, timing=self.timing)
        return out


def _drive(program: Program, store, *, progress, max_chunks, dtype, on_chunk, devices,
           signals: Signals):
    from tqdm import tqdm

    init_phase, warm_phase, run_phase = program.phases
    unit = program.work_unit
    timing = store.timing
    keys = member_keys(program)
    params = member_params(program, dtype)
    M = program.n_members
    P, S = len(program.param_values), len(program.seeds)
    chunk_len = program.chunk_len
    work_per_record = program.steps_per_record * program.work_per_step * M
    chunks = _Chunks(program, params, timing, devices)
    t0, total_before = time.perf_counter(), timing.get("total_s", 0)

    def clock():  # the seconds of every call so far, saved with each commit
        timing["total_s"] = total_before + time.perf_counter() - t0

    def stop_if_asked():
        if signals.signum is not None:
            raise signals.stopped(f"the sweep has {_committed(program, store)} committed; "
                                  f"{_resume_hint(store)}")

    saved = store.state  # read once: the file it comes from is read whole
    if saved is None:
        with compilation.Stopwatch(timing, init_phase), jdevices.running_on(chunks.devices):
            carry = jax.block_until_ready(program.init_fn(keys, params, timing))
        _check_status(program, carry, "after initialisation")
        with compilation.Stopwatch(timing, "io"):
            packings = None
            if program.hooks.packing_fn is not None:
                tree, meta = program.hooks.packing_fn(carry)
                packings = (saved_leaves(tree), meta)
            clock()
            store.commit_init(saved_leaves(program.save_fn(carry)), _frame(program, carry),
                              packings)
    else:
        with compilation.Stopwatch(timing, "load"), jdevices.running_on(chunks.devices):
            carry = program.load_fn(saved, keys, params)

    total = program.n_warmup_chunks + program.n_chunks
    done = store.warmup_chunks_done + store.chunks_done
    bar = tqdm(total=total, initial=done, desc=f"{program.model} sweep ({P}x{S} members)",
               disable=not progress, unit="chunk")
    ran = 0
    try:
        stop_if_asked()
        while store.warmup_chunks_done < program.n_warmup_chunks:
            if max_chunks is not None and ran >= max_chunks:
                return
            k = store.warmup_chunks_done
            n_active = min(chunk_len, program.n_warmup_records - k * chunk_len)
            with compilation.Stopwatch(timing, warm_phase):
                carry, _ = chunks.run("warmup", carry, n_active)
            _add(timing, f"{warm_phase}_{unit}", n_active * work_per_record)
            _check_status(program, carry, f"in warm-up chunk {k}")
            with compilation.Stopwatch(timing, "io"):
                clock()
                store.commit_warmup(k + 1, saved_leaves(program.save_fn(carry)))
            ran += 1
            bar.update(1)
            if on_chunk is not None:
                on_chunk(store.warmup_chunks_done + store.chunks_done)
            stop_if_asked()

        while store.chunks_done < program.n_chunks:
            if max_chunks is not None and ran >= max_chunks:
                return
            k = store.chunks_done
            r0, r1 = program.chunk_records(k)
            n_active = r1 - r0
            with compilation.Stopwatch(timing, run_phase):
                carry, records = chunks.run("run", carry, n_active)
                records = {name: np.moveaxis(np.asarray(rec), 0, 1)  # [M, chunk_len, ...]
                           for name, rec in jax.device_get(records).items()}
            _add(timing, f"{run_phase}_{unit}", n_active * work_per_record)
            _check_status(program, carry, f"in chunk {k}")
            _check_records(program, records, n_active, r0)

            with compilation.Stopwatch(timing, "io"):
                clock()
                _store_chunk(program, store, k, records, carry)
            ran += 1
            bar.update(1)
            if on_chunk is not None:
                on_chunk(store.warmup_chunks_done + store.chunks_done)
            stop_if_asked()
        clock()
        store.finish()
    finally:
        bar.close()


def _store_chunk(program: Program, store, k: int, records: dict, carry):
    """Chunk k's block sums and series, its frame and the checkpoint after it."""
    P, S = len(program.param_values), len(program.seeds)
    b0, b1 = program.chunk_blocks_of(k)
    r0, r1 = program.chunk_records(k)
    edges = program.block_edges()
    bounds = list(zip(edges[b0:b1] - r0, edges[b0 + 1:b1 + 1] - r0))  # in the chunk
    block_sums, series = {}, {}
    for name in program.record_names:
        rec = records[name].reshape((P, S) + records[name].shape[1:])[:, :, :r1 - r0]
        block_sums[name] = np.stack([rec[:, :, a:b].sum(axis=2, dtype=float)
                                     for a, b in bounds], axis=2)
        if name in program.series_names:
            series[name] = rec
    store.commit_chunk(k, block_sums, series, _frame(program, carry),
                       saved_leaves(program.save_fn(carry)))


def _frame(program: Program, carry) -> dict | None:
    """A snapshot of every member `{name: [M, ...]}` (numpy), or None without frames."""
    if program.hooks.frame_fn is None:
        return None
    return {name: np.asarray(v) for name, v in jax.device_get(program.hooks.frame_fn(carry)).items()}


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
