"""Sweep files of formats 1 and 2, written in place: their committed chunk counts, and
an unfinished one read as the commits a running sweep of format 3 is made of (so that
`jshear.io.store.SweepStore` takes it over when it is resumed)."""

from __future__ import annotations

import json
from typing import NamedTuple

import h5py

from jshear._version import __version__
from jshear.io.layout import (COUNTS, FORMAT_VERSION, chunk_commit, chunk_records,
                              frame_records, frame_specs, py, read_leaves)

NEW_CHECKPOINT = "checkpoint_new"  # format 2's in-place commits


def committed_counts(f: h5py.File) -> dict:
    """The chunk counts of a finished file, or of format 2's in-place commits: a new
    checkpoint written in full (its leaf list is written last) is committed even where
    the process was stopped before it replaced the old one."""
    for name in (NEW_CHECKPOINT, "checkpoint"):
        group = f.get(name)
        if group is not None and "leaves" in group.attrs and all(k in group.attrs for k in COUNTS):
            return {k: int(group.attrs[k]) for k in COUNTS}
    return {k: int(f.attrs.get(k, 0)) for k in COUNTS}


class InPlace(NamedTuple):
    """An unfinished file of format 1 or 2 as commits: `commits` {commit index: its
    records by dataset name}, the state after them, and what the new header keeps."""
    commits: dict
    counts: dict
    state: dict | list
    timing: dict
    attrs: dict
    frames: dict | None
    packings: tuple | None


def read_in_place(path: str, prog) -> InPlace | None:
    """The commits of an unfinished file written in place, or None where it was stopped
    before its initial state was committed (it starts afresh)."""
    with h5py.File(path, "r") as f:
        new = f.get(NEW_CHECKPOINT)
        saved = new if new is not None and "leaves" in new.attrs else f.get("checkpoint")
        if saved is None:
            return None
        attrs = {k: v for k, v in f.attrs.items() if k not in COUNTS}
        attrs.update(format_version=FORMAT_VERSION, jshear_version=__version__)
        frames = frame_specs(f)
        packings = None
        if "packings" in f:
            packings = (read_leaves(f["packings"]), json.loads(str(f["packings"].attrs["meta"])))
        counts = committed_counts(f)
        M = len(prog.param_values) * len(prog.seeds)

        def frame(i):  # frame i as the driver hands it over ({name: [M, ...]})
            if not frames:
                return {}
            return frame_records(prog, i, {n: f[f"frames/{n}"][:, :, i].reshape(
                (M,) + tuple(shape)) for n, (shape, _) in frames.items()})
        records_of = {0: frame(0)} if frames else {}
        for k in range(counts["chunks_done"]):
            (b0, b1), (r0, r1) = prog.chunk_blocks_of(k), prog.chunk_records(k)
            records_of[chunk_commit(prog, k)] = {
                **chunk_records({n: f[f"blocks/{n}"][:, :, b0:b1] for n in prog.record_names},
                                {n: f[f"series/{n}"][:, :, r0:r1] for n in prog.series_names}),
                **frame(k + 1)}
        timing = {k: py(v) for k, v in f["timing"].attrs.items()}
        return InPlace(records_of, counts, read_leaves(saved), timing, attrs, frames, packings)
