"""`jshear.sweep`: run a model over parameter values x seeds, batched, chunked, resumable,
in this process (`jshear.run.driver`) or as parts on workers (`jshear.run.workers`)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import Executor
from typing import Any

import jax

from jshear import _x64
from jshear._checks import check_bool
from jshear.io import extension as jextension
from jshear.run import options as joptions
from jshear.run.driver import run_program
from jshear.result import Result
from jshear.run.workers import run as workers_run


@_x64.scoped
def sweep(model: str, *, out: str | os.PathLike | None = None, progress: bool = True,
          resume: bool = True, overwrite: bool = False, max_chunks: int | None = None,
          devices: str | int | Sequence[jax.Device] = "auto",
          workers: int | str | None = None, executor: Executor | None = None,
          extend: bool = False, **kwargs: Any) -> Result:
    """Run a model over a grid of parameter values x seeds.

    Examples:
      >>> res = jshear.sweep("meso", delta=[0.01, 0.1, 0.5], seeds=8, L=80,
      ...                    steps=20000, burn_in=2000, out="meso.h5")
      >>> res.mean("n_sb"), res.sem("n_sb")          # arrays [n_delta]

    Args:
      model: a name in `jshear.models`: "meso" (parameters: `jshear.meso.MesoParams`) or
        "dem" (`jshear.dem.DemParams`).
      out: HDF5 path written as the sweep goes; None keeps the result in memory.
      progress: show a tqdm progress bar over chunks.
      resume: if `out` holds an unfinished sweep with the same parameters, go on from
        its last finished chunk; a finished one is loaded, not rerun.
      overwrite: replace an `out` file written by a different sweep (else an error).
      max_chunks: run at most this many chunks in this call, then return the partial
        result (`result.complete` is False); a later call resumes. For time-limited jobs.
      devices: the devices of this process the members are spread over
        (`jshear.run.devices`): "auto" (all of the default backend's: every GPU, or every CPU
        device made by `jshear.use_cpu_devices` / JSHEAR_CPU_DEVICES), an int n (the
        first n) or a list of jax devices. The records don't depend on it.
      workers: run the sweep as parts (its seeds in groups) on this many worker
        processes, "auto" for the cores available, and merge them into `out`
        (`jshear.run.workers`): bit for bit the single-process result. None: one process.
      executor: a `concurrent.futures.Executor` to run the parts on instead of the
        process pool made here (e.g. dask's `client.get_executor()`,
        `mpi4py.futures.MPIPoolExecutor()`); parts = min(workers, seeds).
      extend: go on from the finished sweep in `out` to a longer run (the model's
        length, `duration` or `steps`, longer; every other parameter the file's): each
        member continues from its last stored state, and the file becomes the one a
        single sweep of the longer length would write, bit for bit, with the extension
        recorded (`Result.extensions`). `n_blocks` left out keeps the file's block
        length. Refused, saying what differs, where another parameter changes.
      **kwargs: the sweep axis (the model's `axis`: `delta=[...]`, `vw=[...]`), the
        options every model shares (`jshear.run.options`: seeds (required), seed = 0 (base
        seed), n_blocks = 20, chunk_blocks = 1, member_group (default the model's),
        observables, series) and the model's own parameters.

    Returns:
      Result: `.data`, `.mean(name)`, `.sem(name)`, `.params`, `.timing`.
    """
    extend = check_bool("extend", extend)
    if workers is not None or executor is not None:
        if extend:
            raise ValueError("extend applies to one process: extend the sweep without "
                             "workers (or extend each part's file, then merge them)")
        if devices != "auto":
            raise ValueError("devices applies to one process; with workers, each worker "
                             "uses its own (set JSHEAR_CPU_DEVICES in a worker's environment)")
        if max_chunks is not None or not resume:
            raise ValueError("max_chunks and resume=False apply to one process; with "
                             "workers, stop and rerun the call (finished parts are kept)")
        return workers_run(model, kwargs, out=out, workers=workers, executor=executor,
                            progress=progress, overwrite=overwrite)
    program = joptions.build(model, **kwargs)
    if extend and "n_blocks" not in kwargs and out is not None and os.path.exists(out):
        program = _keeping_blocks(program, model, kwargs, out)
    return run_program(program, out=out, progress=progress, resume=resume,
                       overwrite=overwrite, max_chunks=max_chunks, devices=devices,
                       extend=extend)


def _keeping_blocks(program, model, kwargs: dict, out):
    """The longer sweep with the block length of the sweep in `out`, where that divides
    its records (else `program`, which the extension's check refuses, saying why)."""
    finished = jextension.read_finished(out)
    n_blocks = jextension.blocks_to_keep(finished, program.n_records)
    if n_blocks is None or n_blocks == program.n_blocks:
        return program
    return joptions.build(model, **kwargs, n_blocks=n_blocks)
