"""A finished sweep continued to a longer run (`jshear.sweep(..., extend=True)`): which
longer sweeps may go on from a finished file, and the record of each extension the file
keeps.

A longer sweep goes on from a finished one's last state as a resumed sweep does, so its
records are those of one sweep run to the longer length from the start, bit for bit,
where its records up to the finished length are laid out as the finished file's: the
same blocks (the same block length) and whole chunks of them. Only the run's length and
the number of blocks may differ.
"""

from __future__ import annotations

import json
import time
from typing import NamedTuple

import numpy as np

from jshear._version import __version__
from jshear.io.layout import FilePath, extensions_of
from jshear.io.read import describe_difference, open_sweep_file

CHANGEABLE = ("n_blocks",)      # besides the model's length parameter


class Finished(NamedTuple):
    """What an extension needs of a sweep file: identity (its stored dict), complete,
    block_count `[B]` records per block, n_warmup_records, time_per_record, the
    chunks it ran, its earlier extensions (a list of dicts) and whether it keeps its last
    state (a file merged from parts keeps none)."""

    identity: dict
    complete: bool
    block_count: np.ndarray
    n_warmup_records: int
    time_per_record: float
    warmup_chunks_done: int
    chunks_done: int
    extensions: list
    has_state: bool

    @property
    def n_records(self) -> int:
        return int(self.block_count.sum())

    @property
    def block_edges(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.block_count)])


def read_finished(path: FilePath) -> Finished:
    """The layout of the sweep in `path` (any readable sweep file)."""
    with open_sweep_file(path) as f:
        attrs = f.attrs
        return Finished(identity=json.loads(str(attrs["identity"])),
                        complete=bool(attrs["complete"]),
                        block_count=np.asarray(f["blocks/count"][()], np.int64),
                        n_warmup_records=int(attrs.get("n_warmup_records", 0)),
                        time_per_record=float(attrs["time_per_record"]),
                        warmup_chunks_done=int(attrs.get("warmup_chunks_done", 0)),
                        chunks_done=int(attrs.get("chunks_done", 0)),
                        extensions=extensions_of(f), has_state="checkpoint" in f)


def uniform_block(finished: Finished) -> int | None:
    """Records per block where every block of the finished sweep holds the same number,
    else None."""
    counts = np.unique(finished.block_count)
    return int(counts[0]) if counts.size == 1 else None


def blocks_to_keep(finished: Finished, n_records: int) -> int | None:
    """n_blocks that keeps the finished sweep's block length over `n_records` records,
    or None where its blocks are uneven or don't divide n_records."""
    block = uniform_block(finished)
    if block is None or n_records % block:
        return None
    return n_records // block


def check(path: str, finished: Finished, program) -> None:
    """Refuse, with what to change, a longer sweep `program` that can't go on from the
    finished sweep in `path`.

    Raises:
      ValueError: the sweep is unfinished, other parameters differ, it is not longer,
        or its blocks or chunks up to the finished length are not the file's.
    """
    length = program.length_param
    what = f"extend=True: out={path!r}"
    if length is None:
        raise ValueError(f"{what}: model {program.model!r} names no length parameter, so its "
                         f"sweeps can't be extended")
    if not finished.complete:
        raise ValueError(f"{what} holds an unfinished sweep ({finished.chunks_done} chunks "
                         f"done): finish it first (run it again with its own parameters, "
                         f"without extend), then extend it")
    if not finished.has_state:
        raise ValueError(f"{what} keeps no last state to go on from (a file merged from "
                         f"parts keeps none): extend each part's file, then merge them")
    old, new = finished.identity, program.identity()
    # The file's sweep with the changeable entries set to this one's: the same sweep by
    # the program's own rule (`Program.is_identity`, entries added since included).
    loose = (length,) + CHANGEABLE
    moved = dict(old, config=dict(old.get("config", {}),
                                  **{k: new["config"][k] for k in loose if k in new["config"]}))
    if not program.is_identity(json.dumps(moved, sort_keys=True)):
        raise ValueError(f"{what} holds a sweep with other parameters ("
                         f"{describe_difference(moved, new)}); an extension may change only "
                         f"{length} (and n_blocks)")
    if program.n_records <= finished.n_records:
        raise ValueError(f"{what}: {length} = {new['config'].get(length)!r} must be longer than "
                         f"the finished sweep's {old['config'].get(length)!r}")
    B = len(finished.block_count)
    block = uniform_block(finished)
    if block is None:
        raise ValueError(f"{what}: its {B} blocks hold {finished.block_count.min()}-"
                         f"{finished.block_count.max()} records each, and an extension keeps "
                         f"a file's blocks, so a sweep with uneven blocks can't be extended "
                         f"(run the longer sweep anew)")
    if program.n_records % block:
        raise ValueError(f"{what}: the longer sweep's {program.n_records} records are not a "
                         f"whole number of the file's blocks of {block} records; choose a "
                         f"{length} that gives one")
    if not np.array_equal(program.block_edges()[:B + 1], finished.block_edges):
        raise ValueError(f"{what}: n_blocks = {program.n_blocks} splits the records into blocks "
                         f"other than the finished sweep's {B} (an extension keeps them, so "
                         f"that it equals one longer sweep); leave n_blocks out, or give "
                         f"{program.n_records // block} (blocks of {block} records)")
    if B % program.options.chunk_blocks:
        raise ValueError(f"{what}: its {B} blocks end within a chunk of chunk_blocks = "
                         f"{program.options.chunk_blocks}; an extension needs whole chunks "
                         f"(a chunk_blocks that divides {B})")
    if (program.n_warmup_chunks != finished.warmup_chunks_done
            or program.n_warmup_records != finished.n_warmup_records):
        raise ValueError(f"{what}: its warm-up ran {finished.warmup_chunks_done} chunks, this "
                         f"sweep's would run {program.n_warmup_chunks}: not the same sweep")


def record(finished: Finished, program) -> list:
    """The file's extensions with this one added: from and to what length, when, by
    which jshear."""
    length = program.length_param
    return finished.extensions + [dict(
        length_param=length, extended_from=finished.identity["config"].get(length),
        extended_to=program.config.get(length), from_records=finished.n_records,
        to_records=program.n_records, from_blocks=len(finished.block_count),
        to_blocks=program.n_blocks, when=time.strftime("%Y-%m-%dT%H:%M:%S"),
        jshear_version=__version__)]
