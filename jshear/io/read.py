"""Reading a sweep file: `load` (a running sweep's as far as it got), its packings,
and what a file holds (a jshear sweep, which one, finished or not)."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

from jshear.io.layout import (COMMITS_ATTR, COUNTS, FORMAT, FilePath, check_version,
                              extensions_of, last_state, listing, py, read_leaves)
from jshear.io.legacy import committed_counts
from jshear.result import Result


def progress_of(f: h5py.File) -> tuple[dict, dict, int]:
    """(chunk counts, timing, frames done) of a sweep file: a running one's from its
    last committed state."""
    folder = commit_folder(f)
    if folder is not None:
        last = last_state(folder, listing(folder)[0])
        if last is None:
            return {k: 0 for k in COUNTS}, {}, 0
        _, counts, timing = last
        return counts, timing, 1 + counts["chunks_done"]
    frames_done = int(f["frames"].attrs.get("frames_done", 0)) if "frames" in f else 0
    return (committed_counts(f), {k: py(v) for k, v in f["timing"].attrs.items()},
            frames_done)


def read_identity(path: str):
    """(identity JSON, format version) of a sweep file, or (None, None) for any other file."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                return None, None
            return str(f.attrs["identity"]), int(f.attrs.get("format_version", 1))
    except OSError:
        return None, None


def is_sweep_file(path: FilePath) -> bool:
    """Whether `path` is a readable jshear sweep file."""
    return read_identity(os.fspath(path))[0] is not None


def holds_finished(path, program) -> bool:
    """Whether `path` holds this program's sweep, finished."""
    identity, _ = read_identity(os.fspath(path))
    if not program.is_identity(identity):
        return False
    with open_sweep_file(path) as f:
        return bool(f.attrs["complete"])


def describe_difference(old: dict, new: dict) -> str:
    diffs = []
    flat_old = {**{k: v for k, v in old.items() if k != "config"}, **old.get("config", {})}
    flat_new = {**{k: v for k, v in new.items() if k != "config"}, **new.get("config", {})}
    for key in sorted(set(flat_old) | set(flat_new)):
        if flat_old.get(key) != flat_new.get(key):
            diffs.append(f"{key}: file {flat_old.get(key)!r}, asked {flat_new.get(key)!r}")
    return "; ".join(diffs[:5]) or "format"


def open_sweep_file(path, what: str = "sweep file"):
    """An open (read-only) jshear sweep file, or a clear error: missing, not HDF5, not a
    jshear sweep file, or a format this jshear can't read."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such {what}: {path!r}")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise ValueError(f"{path!r} is not a jshear sweep file (not an HDF5 file)") from None
    if f.attrs.get("format") != FORMAT:
        f.close()
        raise ValueError(f"{path!r} is not a jshear sweep file (no format={FORMAT!r} attribute)")
    try:
        check_version(path, int(f.attrs.get("format_version", 1)))
    except ValueError:
        f.close()
        raise
    return f


def read_packings(path: FilePath) -> tuple[dict | list, list[int], dict]:
    """The packings a sweep file keeps: (leaves, seeds, meta), or an error saying why."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"packings: no such sweep file: {path!r}")
    with open_sweep_file(path) as f:
        if "packings" not in f:
            raise ValueError(f"packings: {path!r} holds no prepared packings (a DEM sweep "
                             f"file written by jshear has them once its preparation ran)")
        group = f["packings"]
        return (read_leaves(group), [int(s) for s in group.attrs["seeds"]],
                json.loads(str(group.attrs["meta"])))


def read_result(f: h5py.File) -> Result:
    """The Result of an open sweep file (any readable format version)."""
    attrs = dict(f.attrs)
    identity = json.loads(str(attrs["identity"]))
    param_name = str(attrs["param_name"])
    params = dict(identity["config"])
    params[param_name] = identity["param_values"]
    params["seeds"] = identity["seeds"]
    (counts, timing, frames_done), complete = progress_of(f), bool(attrs["complete"])
    chunks_done = counts["chunks_done"]
    count = f["blocks/count"][()]
    done_blocks = chunks_done * int(params.get("chunk_blocks", 1))
    n_recorded = int(count[:done_blocks].sum())
    data = {"time": f["time"][()]}
    frames = {}
    if "frames" in f:
        frames = {name: f[f"frames/{name}"][:, :, :frames_done] if name != "time"
                  else f["frames/time"][:frames_done] for name in f["frames"]}
    if "series" in f:
        for name in f["series"]:
            data[name] = f[f"series/{name}"][()]
            if not complete:  # a commit file written before its state was committed
                data[name][:, :, n_recorded:] = 0
    blocks = {name: f[f"blocks/{name}"][()] for name in f["blocks"]
              if name not in ("count", "start_time")}
    if not complete:
        for values in blocks.values():
            values[:, :, done_blocks:] = np.nan
        count = count.copy()
        count[done_blocks:] = 0
    return Result(model=str(attrs["model"]), param_name=param_name,
                  param_values=f[param_name][()], seeds=f["seeds"][()], params=params,
                  data=data, blocks=blocks, block_count=count,
                  block_start=f["blocks/start_time"][()],
                  timing=timing, complete=complete, chunks_done=chunks_done,
                  time_per_record=float(attrs["time_per_record"]), n_recorded=n_recorded,
                  frames=frames,
                  warmup_time=int(attrs.get("n_warmup_records", 0)) * float(attrs["time_per_record"]),
                  phases=[str(p) for p in attrs["phases"]] if "phases" in attrs else None,
                  extensions=extensions_of(f))


def load(path: FilePath) -> Result:
    """Read a sweep file written by `jshear.sweep(..., out=path)` into a Result.

    A file of an unfinished sweep loads too (`result.complete` is False); its unfinished
    records are NaN in the block sums and zeros in the series past `result.n_recorded`,
    as far as its last committed chunk. Files of format versions 1, 2 and 3 load.
    """
    for attempt in range(_LOAD_TRIES):
        with open_sweep_file(path) as f:
            folder = commit_folder(f)
            try:
                result = read_result(f)
            except (OSError, KeyError):
                # A running sweep's writer moved on while it was read (its older state
                # went, or it finished and removed the folder): read it again.
                if folder is None or attempt == _LOAD_TRIES - 1:
                    raise
                continue
        if folder is None or os.path.isdir(folder) or attempt == _LOAD_TRIES - 1:
            return result
    raise AssertionError("unreachable")


_LOAD_TRIES = 5


def commit_folder(f: h5py.File) -> str | None:
    """A running sweep file's commit folder, or None for a finished file."""
    if COMMITS_ATTR not in f.attrs or bool(f.attrs["complete"]):
        return None
    return os.path.join(os.path.dirname(os.path.abspath(f.filename)), str(f.attrs[COMMITS_ATTR]))


def as_result(source: Result | FilePath) -> Result:
    """A Result as it is, or loaded from a sweep file path."""
    if isinstance(source, Result):
        return source
    if isinstance(source, (str, os.PathLike)):
        return load(source)
    raise TypeError(f"expected a jshear Result or a sweep file path, got {type(source).__name__}")

