"""The names and shapes of a sweep file's layout (see `jshear.io`), shared by the
modules that write and read it: the format's constants, the commit folder's file
names, the records' datasets and the writers of the attributes, axes and leaves."""

from __future__ import annotations

import json
import os
import re
from typing import Union

import h5py
import numpy as np

from jshear.io import commits
from jshear._version import __version__

FORMAT = "jshear-sweep"
FORMAT_VERSION = 3
WRITTEN_BY = {
    1: "jshear's first 0.1.0 development versions",
    2: "jshear 0.1.0",
    3: "jshear 0.2.0.dev0 and later",
}
"""The jshear versions that write each format version, for the messages that explain a
file's format (CHANGELOG.md's table says what each one changed). Late 0.1.0 development
versions, which still said 0.1.0, wrote format 3 too; every format listed here is read."""
READABLE_VERSIONS = tuple(sorted(WRITTEN_BY))

# A file path, as `open` takes it.
FilePath = Union[str, "os.PathLike[str]"]

COMMITS_SUFFIX = ".commits"
COMMITS_ATTR = "commits"  # a running sweep file's attribute: its commit folder's name
COUNTS = ("warmup_chunks_done", "chunks_done")
EXTENSIONS_ATTR = "extensions"  # JSON list: the extensions of a finished sweep (oldest first)
AXES = ("seeds", "time", "blocks/count", "blocks/start_time")

_COMMIT_NAME = re.compile(r"(state|commit)-(\d{6,})\.h5")


# -- the commit folder -----------------------------------------------------------------
def state_name(c: int) -> str:
    return f"state-{c:06d}.h5"


def commit_name(c: int) -> str:
    return f"commit-{c:06d}.h5"


def listing(folder: str) -> tuple[set, set]:
    """The indices of the committed states and commit files in a commit folder."""
    states, commit_files = set(), set()
    for name in os.listdir(folder) if os.path.isdir(folder) else ():
        match = _COMMIT_NAME.fullmatch(name)
        if match:
            (states if match[1] == "state" else commit_files).add(int(match[2]))
    return states, commit_files


def last_state(folder: str, states: set) -> tuple[int, dict, dict] | None:
    """(index, chunk counts, timing) of the last committed state among `states`."""
    if not states:
        return None
    c = max(states)
    with h5py.File(os.path.join(folder, state_name(c)), "r") as s:
        return c, {k: int(s.attrs[k]) for k in COUNTS}, json.loads(str(s.attrs["timing"]))


def chunk_commit(prog, k: int) -> int:
    """The commit of recorded chunk k: after the initial state (0) and the warm-up."""
    return prog.n_warmup_chunks + 1 + k


# -- the records -----------------------------------------------------------------------
def _bytes(program, name, dtype=None) -> int:
    """Bytes of one member's one record `name` (in its own dtype, or `dtype`)."""
    shape, own = program.record_specs[name]
    return int(np.prod(shape, dtype=np.int64)) * np.dtype(own if dtype is None else dtype).itemsize


def record_bytes(program) -> dict:
    """Bytes a sweep's records take in its file ("time", "series", "blocks"), and
    "per_record": one record interval of one member, every record."""
    M, T, B = program.n_members, program.n_records, program.n_blocks
    return dict(time=8 * T,
                series=M * T * sum(_bytes(program, n) for n in program.series_names),
                blocks=M * B * sum(_bytes(program, n, "f8") for n in program.record_names),
                per_record=sum(_bytes(program, n) for n in program.record_names))


def datasets(prog, frames: dict | None) -> dict:
    """The records' datasets of a sweep file: {name: (shape, dtype, fill value, maps)},
    maps a list of (region, commit index, the region's shape) saying which commit
    holds which part (recorded chunk k is commit n_warmup_chunks + 1 + k; frame 0 is the
    initialisation's, commit 0)."""
    P, S, T, B = len(prog.param_values), len(prog.seeds), prog.n_records, prog.n_blocks
    every = slice(None)
    chunk_commits = [chunk_commit(prog, k) for k in range(prog.n_chunks)]

    def by_chunk(span_of, shape):  # span_of(k): chunk k's (first, end) along axis 2
        return [((every, every, slice(a, b)), c, (P, S, b - a) + shape)
                for c, (a, b) in zip(chunk_commits, map(span_of, range(prog.n_chunks)))]
    out = {}
    for name in prog.record_names:
        shape, _ = prog.record_specs[name]
        out[f"blocks/{name}"] = ((P, S, B) + shape, np.dtype("f8"), np.nan,
                                 by_chunk(prog.chunk_blocks_of, shape))
    for name in prog.series_names:
        shape, dtype = prog.record_specs[name]
        out[f"series/{name}"] = ((P, S, T) + shape, np.dtype(dtype), 0,
                                 by_chunk(prog.chunk_records, shape))
    if frames:
        frame_commit = [0] + chunk_commits
        F = len(frame_commit)
        for name, (shape, dtype) in frames.items():
            shape = tuple(shape)
            out[f"frames/{name}"] = ((P, S, F) + shape, np.dtype(dtype), 0,
                                     [((every, every, slice(i, i + 1)), c, (P, S, 1) + shape)
                                      for i, c in enumerate(frame_commit)])
        out["frames/time"] = ((F,), np.dtype("f8"), np.nan,
                              [((slice(i, i + 1),), c, (1,)) for i, c in enumerate(frame_commit)])
    return out


def chunk_records(block_sums: dict, series: dict) -> dict:
    """A chunk's records as a commit file holds them, by dataset name."""
    return {**{f"blocks/{n}": v for n, v in block_sums.items()},
            **{f"series/{n}": v for n, v in series.items()}}


def frame_records(prog, index: int, frame: dict) -> dict:
    """Frame `index` (0: the initialisation's, k + 1: after recorded chunk k) of every
    member `{name: [M, ...]}` as a commit file holds it, with its time."""
    P, S = len(prog.param_values), len(prog.seeds)
    records = 0 if index == 0 else prog.chunk_records(index - 1)[1]
    out = {f"frames/{name}": np.asarray(v).reshape((P, S, 1) + np.shape(v)[1:])
           for name, v in frame.items()}
    out["frames/time"] = np.asarray([(prog.n_warmup_records + records) * prog.time_per_record])
    return out


def extensions_of(f: h5py.File) -> list:
    """The extensions a sweep file records, oldest first (none: [])."""
    return json.loads(str(f.attrs[EXTENSIONS_ATTR])) if EXTENSIONS_ATTR in f.attrs else []


def frame_specs(f: h5py.File) -> dict | None:
    """{name: (one member's frame shape, dtype)} of a sweep file's frames, or None."""
    if "frames" not in f:
        return None
    return {name: (f[f"frames/{name}"].shape[3:], f[f"frames/{name}"].dtype)
            for name in f["frames"] if name != "time"}


# -- attributes, axes and leaves -------------------------------------------------------
def _attr_value(value):
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, str) for v in value):
            return np.asarray(value, dtype=h5py.string_dtype())
        return np.asarray(value)
    if value is None:
        return "None"
    return value


def write_attrs(f: h5py.File, prog) -> None:
    """A sweep file's attributes: what defines it, and every model parameter."""
    f.attrs.update(format=FORMAT, format_version=FORMAT_VERSION, jshear_version=__version__,
                   model=prog.model, param_name=prog.param_name,
                   identity=json.dumps(prog.identity(), sort_keys=True), complete=False,
                   time_per_record=prog.time_per_record,
                   steps_per_record=prog.steps_per_record,
                   n_warmup_records=prog.n_warmup_records,
                   phases=np.asarray(prog.phases, dtype=h5py.string_dtype()))
    for key, value in prog.config.items():
        f.attrs[key] = _attr_value(value)
    f.attrs[prog.param_name] = np.asarray(prog.param_values)
    f.attrs["seeds"] = np.asarray(prog.seeds)
    if prog.options.part is not None:  # one part of a larger sweep (`jshear.merge`)
        f.attrs["part"] = np.asarray(prog.options.part)
        f.attrs["sweep_seeds"] = np.asarray(prog.options.sweep_seeds)


def write_axes(f: h5py.File, prog) -> None:
    """The sweep axis, the seeds, the records' times and the blocks' counts and starts."""
    f[prog.param_name] = np.asarray(prog.param_values)
    f["seeds"] = np.asarray(prog.seeds)
    f["time"] = (prog.n_warmup_records + np.arange(1, prog.n_records + 1)) * prog.time_per_record
    f["blocks/count"] = prog.block_count()
    f["blocks/start_time"] = (prog.n_warmup_records + prog.block_edges()[:-1]) * prog.time_per_record


def write_leaves(group: h5py.Group, leaves) -> None:
    """Saved leaves by name ({name: array}), or by index (a list: format 1's layout)."""
    if isinstance(leaves, dict):
        for name, leaf in leaves.items():
            commits.dataset(group, name, leaf)
        group.attrs["leaves"] = np.asarray(list(leaves), dtype=h5py.string_dtype())
    else:
        for i, leaf in enumerate(leaves):
            commits.dataset(group, str(i), leaf)
        group.attrs["n_leaves"] = len(leaves)


def write_packings(f: h5py.File, prog, leaves, meta: dict) -> None:
    group = f.create_group("packings")
    write_leaves(group, leaves)
    group.attrs["seeds"] = np.asarray(prog.seeds)
    group.attrs["meta"] = json.dumps(meta, sort_keys=True)


def read_leaves(group):
    """A saved state's leaves: {key path: array} (format 2) or [array, ...] by leaf
    index (format 1); `jshear.run.program.tree_from_saved` makes the pytree."""
    if "leaves" in group.attrs:
        return {str(name): group[str(name)][()] for name in group.attrs["leaves"]}
    if "n_leaves" in group.attrs:
        return [group[str(i)][()] for i in range(int(group.attrs["n_leaves"]))]
    raise ValueError(f"{group.name} of {group.file.filename!r} lists no leaves: the file is "
                     f"damaged or not a jshear sweep file")


def py(value):
    """A numpy scalar (an attribute read back) as the Python number it holds."""
    return value.item() if isinstance(value, np.generic) else value


def check_version(path, version):
    if version not in READABLE_VERSIONS:
        written = ", ".join(f"{v} by {WRITTEN_BY[v]}" for v in READABLE_VERSIONS)
        raise ValueError(f"{path!r} is a jshear sweep file of format version {version}; this "
                         f"jshear ({__version__}) reads format versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))} (format {written}): "
                         f"update jshear to read it")
