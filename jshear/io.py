"""The sweep file: its HDF5 layout, written as the sweep goes, read back by `load`.

Everything that reads or writes the layout is in this module. Layout of a sweep file
(arrays indexed [parameter, seed, ...]):

    /                      attrs: format, format_version, jshear_version, model,
                           param_name, identity (JSON of everything that defines the
                           results), complete, chunks_done, warmup_chunks_done, and
                           every model parameter as its own attribute
    /<param_name>          [P]   the sweep axis (e.g. /delta, /vw)
    /seeds                 [S]
    /time                  [T]   model time at the end of each record interval
    /series/<name>         [P, S, T, ...]  full time series, for the names asked for
    /blocks/<name>         [P, S, B, ...]  sum of each record over each time block
    /blocks/count          [B]   records per block
    /blocks/start_time     [B]   time at the start of each block
    /frames/<name>         [P, S, F, ...]  snapshots (frames=True): after initialisation
                           and after each chunk; /frames/time [F], attr frames_done
    /packings/<leaf>       the prepared packings, one per seed (DEM); attrs seeds, meta
                           (JSON of the parameters that made them)
    /checkpoint/<leaf>     the batched state after the last finished chunk
    /timing                attrs: wall seconds by phase and the work done

Format versions: 2 stores the leaves of a saved state (checkpoint, packings) by key path
(`jshear.program.leaf_names`: "pos", "xi", ...; group attr `leaves`); 1 stored them by
leaf index ("0", "1", ...; group attr `n_leaves`). Both are read; a file of a newer
format is refused with its version. A chunk's records are written at fixed positions
before its checkpoint and counter are updated, so rerunning a chunk after an
interruption rewrites the same values.
"""

from __future__ import annotations

import json
import os
from typing import Iterable, Union

import h5py
import numpy as np

from jshear import models
from jshear._version import __version__
from jshear.program import leaf_names
from jshear.result import Result

FORMAT = "jshear-sweep"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)

# A file path, as `open` takes it.
FilePath = Union[str, "os.PathLike[str]"]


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


def check_out(path: FilePath | None) -> str | None:
    """Refuse an `out` path whose folder does not exist, before anything runs."""
    if path is None:
        return None
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"out={path!r}: the folder {folder!r} does not exist; create it "
                         f"first or choose another path")
    if os.path.isdir(path):
        raise ValueError(f"out={path!r} is a folder; give a file path such as "
                         f"{os.path.join(path, 'sweep.h5')!r}")
    return path


class SweepStore:
    """A sweep's file (or an in-memory HDF5 file when path is None)."""

    def __init__(self, f: h5py.File, program):
        self.f = f
        self.program = program

    # -- opening ---------------------------------------------------------------------
    @classmethod
    def open(cls, path, program, *, resume=True, overwrite=False):
        identity = json.dumps(program.identity(), sort_keys=True)
        if path is None:
            f = h5py.File(f"jshear-mem-{id(program)}", "w", driver="core", backing_store=False)
            store = cls(f, program)
            store._create(identity)
            return store
        path = check_out(path)
        if os.path.exists(path):
            existing, version = _read_identity(path)
            same = program.is_identity(existing)
            if same and resume:
                _check_version(path, version)
                f = h5py.File(path, "r+")
                _finish_commit(f)
                return cls(f, program)
            if not overwrite:
                if existing is None:
                    why = "is not a jshear sweep file"
                elif not same:
                    why = ("holds a sweep with other parameters ("
                           + _describe_difference(json.loads(existing), json.loads(identity)) + ")")
                else:
                    why = "exists and resume=False"
                raise ValueError(f"out={path!r} {why}; choose another path or pass overwrite=True")
        f = h5py.File(path, "w")
        store = cls(f, program)
        store._create(identity)
        return store

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def _create(self, identity: str):
        f, prog = self.f, self.program
        f.attrs.update(format=FORMAT, format_version=FORMAT_VERSION, jshear_version=__version__,
                       model=prog.model, param_name=prog.param_name, identity=identity,
                       complete=False, chunks_done=0, warmup_chunks_done=0,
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
        P, S, T, B = len(prog.param_values), len(prog.seeds), prog.n_records, prog.n_blocks
        f[prog.param_name] = np.asarray(prog.param_values)
        f["seeds"] = np.asarray(prog.seeds)
        f["time"] = (prog.n_warmup_records + np.arange(1, T + 1)) * prog.time_per_record
        f["blocks/count"] = prog.block_count()
        f["blocks/start_time"] = (prog.n_warmup_records + prog.block_edges()[:-1]) * prog.time_per_record
        for name in prog.record_names:
            shape, _ = prog.record_specs[name]
            f.create_dataset(f"blocks/{name}", shape=(P, S, B) + shape, dtype="f8",
                             fillvalue=np.nan)
        for name in prog.series_names:
            shape, dtype = prog.record_specs[name]
            chunk_t = max(1, min(T, prog.chunk_len))
            f.create_dataset(f"series/{name}", shape=(P, S, T) + shape, dtype=dtype,
                             chunks=(1, 1, chunk_t) + shape)
        f.create_group("timing")
        f.flush()

    # -- state -------------------------------------------------------------------------
    @property
    def complete(self) -> bool:
        return bool(self.f.attrs["complete"])

    @property
    def chunks_done(self) -> int:
        return int(self.f.attrs["chunks_done"])

    @property
    def warmup_chunks_done(self) -> int:
        return int(self.f.attrs["warmup_chunks_done"])

    @property
    def state(self):
        """The checkpointed batched state's leaves (`read_leaves`), or None before the
        first checkpoint."""
        if "checkpoint" not in self.f:
            return None
        return read_leaves(self.f["checkpoint"])

    @property
    def timing(self) -> dict:
        if not hasattr(self, "_timing"):
            self._timing = {k: _py(v) for k, v in self.f["timing"].attrs.items()}
        return self._timing

    def save_timing(self):
        if not self.f.id.valid or self.f.mode == "r":
            return
        self.f["timing"].attrs.update(self.timing)
        self.f.flush()

    def _write_leaves(self, name: str, tree):
        """The leaves of a pytree as datasets named by key path in a fresh group."""
        import jax
        if name in self.f:
            del self.f[name]
        group = self.f.create_group(name)
        names = leaf_names(tree)
        for leaf_name, leaf in zip(names, jax.tree_util.tree_leaves(tree)):
            group.create_dataset(leaf_name, data=np.asarray(leaf))
        group.attrs["leaves"] = np.asarray(names, dtype=h5py.string_dtype())
        return group

    def _write_checkpoint(self, state, **counts):
        """Replace the checkpoint by `state`, with the chunk counts (those not given
        stay) as its attributes, so that one move commits both (`_finish_commit`, which
        also completes a commit cut short when the file is opened again)."""
        counts = {**{k: int(self.f.attrs[k]) for k in COUNTS}, **counts}
        group = self._write_leaves(NEW_CHECKPOINT, state)
        group.attrs.update(counts)
        _finish_commit(self.f)

    def commit_init(self, state, packings=None):
        """Checkpoint the initial (prepared) state, before any chunk; keep the model's
        prepared packings `(tree, meta)` for reuse by other sweeps."""
        if packings is not None:
            tree, meta = packings
            group = self._write_leaves("packings", tree)
            group.attrs["seeds"] = np.asarray(self.program.seeds)
            group.attrs["meta"] = json.dumps(meta, sort_keys=True)
        self._write_checkpoint(state, warmup_chunks_done=0, chunks_done=0)
        self.save_timing()

    def commit_warmup(self, done: int, state):
        self._write_checkpoint(state, warmup_chunks_done=done)
        self.save_timing()

    def write_chunk(self, b0: int, block_sums: dict, r0: int, series: dict):
        """Block sums `[P, S, nb, ...]` from block b0 and series `[P, S, n, ...]` from
        record r0, at their fixed positions."""
        for name, sums in block_sums.items():
            self.f[f"blocks/{name}"][:, :, b0:b0 + sums.shape[2]] = sums
        for name, values in series.items():
            self.f[f"series/{name}"][:, :, r0:r0 + values.shape[2]] = values

    def write_frame(self, index: int, time: float, frame: dict):
        """Frame `index` (0: after initialisation, k + 1: after chunk k) of every
        member, `{name: [M, ...]}`, at a fixed position."""
        prog = self.program
        P, S = len(prog.param_values), len(prog.seeds)
        n_frames = prog.n_chunks + 1
        group = self.f.require_group("frames")
        if "time" not in group:
            group.create_dataset("time", shape=(n_frames,), dtype="f8", fillvalue=np.nan)
        for name, values in frame.items():
            values = np.asarray(values)
            values = values.reshape((P, S) + values.shape[1:])
            if name not in group:
                empty = 0 in values.shape[2:]  # e.g. no spins in a frictionless scene
                group.create_dataset(name, shape=(P, S, n_frames) + values.shape[2:],
                                     dtype=values.dtype,
                                     chunks=None if empty else (1, 1, 1) + values.shape[2:])
            group[name][:, :, index] = values
        group["time"][index] = time
        group.attrs["frames_done"] = max(index + 1, int(group.attrs.get("frames_done", 0)))

    def commit_chunk(self, done: int, state):
        self._write_checkpoint(state, chunks_done=done)
        self.save_timing()

    def finish(self):
        self.f.attrs["complete"] = True
        self.save_timing()

    def to_result(self) -> Result:
        return read_result(self.f)


NEW_CHECKPOINT = "checkpoint_new"
COUNTS = ("warmup_chunks_done", "chunks_done")


def _committed_counts(f: h5py.File) -> dict:
    """The chunk counts of the last committed checkpoint: a new checkpoint written in
    full (its leaf list is written last) is committed even where the process was
    stopped before it replaced the old one; the file's own attributes lag where it was
    stopped after. Files written before the counts travelled with the checkpoint have
    only the file's."""
    for name in (NEW_CHECKPOINT, "checkpoint"):
        group = f.get(name)
        if group is not None and "leaves" in group.attrs and all(k in group.attrs for k in COUNTS):
            return {k: int(group.attrs[k]) for k in COUNTS}
    return {k: int(f.attrs[k]) for k in COUNTS}


def _finish_commit(f: h5py.File) -> None:
    """Complete a checkpoint commit that a stopped process left half done (a file opened
    for writing): the new checkpoint replaces the old if it was written in full, else it
    is dropped; the file's counts follow the committed checkpoint."""
    new = f.get(NEW_CHECKPOINT)
    if new is not None:
        if "leaves" in new.attrs:
            if "checkpoint" in f:
                del f["checkpoint"]
            f.move(NEW_CHECKPOINT, "checkpoint")
        else:
            del f[NEW_CHECKPOINT]
    f.attrs.update(_committed_counts(f))
    f.flush()


def read_leaves(group):
    """A saved state's leaves: {key path: array} (format 2) or [array, ...] by leaf
    index (format 1); `jshear.program.tree_from_saved` makes the pytree."""
    if "leaves" in group.attrs:
        return {str(name): group[str(name)][()] for name in group.attrs["leaves"]}
    if "n_leaves" in group.attrs:
        return [group[str(i)][()] for i in range(int(group.attrs["n_leaves"]))]
    raise ValueError(f"{group.name} of {group.file.filename!r} lists no leaves: the file is "
                     f"damaged or not a jshear sweep file")


def _py(value):
    return value.item() if isinstance(value, np.generic) else value


def _check_version(path, version):
    if version not in READABLE_VERSIONS:
        raise ValueError(f"{path!r} is a jshear sweep file of format version {version}; this "
                         f"jshear ({__version__}) reads format versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))}: update jshear to read it")


def _read_identity(path: str):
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
    return _read_identity(os.fspath(path))[0] is not None


def holds_finished(path, program) -> bool:
    """Whether `path` holds this program's sweep, finished."""
    identity, _ = _read_identity(os.fspath(path))
    if not program.is_identity(identity):
        return False
    with _open_sweep_file(path) as f:
        return bool(f.attrs["complete"])


def _describe_difference(old: dict, new: dict) -> str:
    diffs = []
    flat_old = {**{k: v for k, v in old.items() if k != "config"}, **old.get("config", {})}
    flat_new = {**{k: v for k, v in new.items() if k != "config"}, **new.get("config", {})}
    for key in sorted(set(flat_old) | set(flat_new)):
        if flat_old.get(key) != flat_new.get(key):
            diffs.append(f"{key}: file {flat_old.get(key)!r}, asked {flat_new.get(key)!r}")
    return "; ".join(diffs[:5]) or "format"


def _open_sweep_file(path, what: str = "sweep file"):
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
        _check_version(path, int(f.attrs.get("format_version", 1)))
    except ValueError:
        f.close()
        raise
    return f


def read_packings(path: FilePath) -> tuple[dict | list, list[int], dict]:
    """The packings a sweep file keeps: (leaves, seeds, meta), or an error saying why."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"packings: no such sweep file: {path!r}")
    with _open_sweep_file(path) as f:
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
    data = {"time": f["time"][()]}
    frames = {}
    if "frames" in f:
        done = int(f["frames"].attrs.get("frames_done", 0))
        frames = {name: f[f"frames/{name}"][:, :, :done] if name != "time"
                  else f["frames/time"][:done] for name in f["frames"]}
    if "series" in f:
        for name in f["series"]:
            data[name] = f[f"series/{name}"][()]
    blocks = {name: f[f"blocks/{name}"][()] for name in f["blocks"]
              if name not in ("count", "start_time")}
    count = f["blocks/count"][()]
    chunks_done = _committed_counts(f)["chunks_done"]
    done_blocks = chunks_done * int(params.get("chunk_blocks", 1))
    n_recorded = int(count[:done_blocks].sum())
    if not bool(attrs["complete"]):
        count = count.copy()
        count[done_blocks:] = 0
    return Result(model=str(attrs["model"]), param_name=param_name,
                  param_values=f[param_name][()], seeds=f["seeds"][()], params=params,
                  data=data, blocks=blocks, block_count=count,
                  block_start=f["blocks/start_time"][()],
                  timing={k: _py(v) for k, v in f["timing"].attrs.items()},
                  complete=bool(attrs["complete"]), chunks_done=chunks_done,
                  time_per_record=float(attrs["time_per_record"]), n_recorded=n_recorded,
                  frames=frames,
                  warmup_time=int(attrs.get("n_warmup_records", 0)) * float(attrs["time_per_record"]),
                  phases=[str(p) for p in attrs["phases"]] if "phases" in attrs else None)


def load(path: FilePath) -> Result:
    """Read a sweep file written by `jshear.sweep(..., out=path)` into a Result.

    A file of an unfinished sweep loads too (`result.complete` is False); its unfinished
    records are NaN in the block sums and zeros in the series past `result.n_recorded`.
    Files of format versions 1 and 2 load.
    """
    with _open_sweep_file(path) as f:
        return read_result(f)


def as_result(source: Result | FilePath) -> Result:
    """A Result as it is, or loaded from a sweep file path."""
    if isinstance(source, Result):
        return source
    if isinstance(source, (str, os.PathLike)):
        return load(source)
    raise TypeError(f"expected a jshear Result or a sweep file path, got {type(source).__name__}")


# -- parts of a sweep ------------------------------------------------------------------
_SEED_AXIS = 1  # of series, blocks and frames: [P, S, ...]


def _part_of(path):
    """(identity without seeds, part (K, N), sweep seeds, seeds, complete) of a part file."""
    with _open_sweep_file(path) as f:
        if "part" not in f.attrs:
            raise ValueError(f"{path!r} is not a part of a sweep (it was not run with part='K/N')")
        identity = json.loads(str(f.attrs["identity"]))
        seeds = identity.pop("seeds")
        return (identity, tuple(int(v) for v in f.attrs["part"]),
                tuple(int(s) for s in f.attrs["sweep_seeds"]), seeds, bool(f.attrs["complete"]))


def merge(paths: Iterable[FilePath], out: FilePath, *, overwrite: bool = False) -> Result:
    """Join the files of the N parts of a sweep (`sweep(..., part="K/N")`) into one sweep
    file, equal to the one a single sweep of all seeds writes: records, block sums,
    frames and packings side by side along the seed axis, timing summed. The merged file
    is complete and loads as any other; it keeps no checkpoint (there is nothing left to
    run). Where a part's neighbour rows grew in its preparation (the DEM), the model
    widens the other parts' packings to match (its `pad_packings`): packings are never
    left out. Nothing is written at `out` unless the merge succeeds.

    Args:
      paths: the part files, in any order.
      out: the merged sweep file.
      overwrite: replace an existing file at `out`.

    Returns:
      The merged sweep's Result (`load(out)`).

    Raises:
      ValueError: parts of different sweeps, a part missing or given twice, a part not
        finished (naming the files and the parts), or packings of shapes that the model
        can't widen to one (naming the files and the shapes).
    """
    part_paths = [os.fspath(p) for p in paths]
    if not part_paths:
        raise ValueError("merge needs the part files of one sweep")
    out_path = check_out(out)
    if out_path is None:
        raise ValueError("out: merge needs a file path for the merged sweep, got None")
    if os.path.exists(out_path) and not overwrite:
        raise ValueError(f"out={out_path!r} exists; choose another path or pass overwrite=True")
    parts = [(p, _part_of(p)) for p in part_paths]
    first = part_paths[0]
    identity, (_, n), sweep_seeds, _, _ = parts[0][1]
    for p, (ident, (k, n_p), all_seeds, _, _) in parts:
        if ident != identity or n_p != n or all_seeds != sweep_seeds:
            why = _describe_difference(dict(identity, seeds=list(sweep_seeds)),
                                       dict(ident, seeds=list(all_seeds)))
            raise ValueError(f"{p!r} is a part of another sweep than {first!r} ({why}; parts "
                             f"{n_p} and {n})")
    by_k: dict[int, str] = {}
    seeds_of: dict[int, list] = {}
    for p, (_, (k, _), _, part_seeds, complete) in parts:
        if k in by_k:
            raise ValueError(f"part {k}/{n} is given twice: {by_k[k]!r} and {p!r}")
        if not complete:
            raise ValueError(f"part {k}/{n} in {p!r} is not finished: run its command again "
                             f"to resume it, then merge")
        by_k[k], seeds_of[k] = p, part_seeds
    missing = [k for k in range(1, n + 1) if k not in by_k]
    if missing:
        raise ValueError(f"parts {', '.join(f'{k}/{n}' for k in missing)} are missing (given: "
                         f"{', '.join(f'{k}/{n}' for k in sorted(by_k))})")
    ordered = [by_k[k] for k in range(1, n + 1)]
    seeds = [s for k in range(1, n + 1) for s in seeds_of[k]]
    if tuple(seeds) != sweep_seeds:
        raise ValueError(f"the parts hold seeds {seeds}, not the sweep's {list(sweep_seeds)}")
    files = [h5py.File(p, "r") for p in ordered]
    partial = f"{out_path}.merging"
    try:
        with h5py.File(partial, "w") as g:
            _write_merged(files, g, dict(identity, seeds=list(sweep_seeds)))
        os.replace(partial, out_path)
    finally:
        for f in files:
            f.close()
        if os.path.exists(partial):
            os.remove(partial)
    return load(out_path)


def _write_merged(files, g, identity: dict):
    f0 = files[0]
    for key, value in f0.attrs.items():
        if key not in ("part", "sweep_seeds"):
            g.attrs[key] = value
    g.attrs["identity"] = json.dumps(identity, sort_keys=True)
    g.attrs["seeds"] = np.asarray(identity["seeds"])
    g.attrs["complete"] = True
    for name in (str(f0.attrs["param_name"]), "time"):
        g[name] = f0[name][()]
    g["seeds"] = np.asarray(identity["seeds"])
    for group in ("series", "blocks", "frames"):
        if group not in f0:
            continue
        out = g.create_group(group)
        for key, value in f0[group].attrs.items():
            out.attrs[key] = value
        for name in f0[group]:
            if name in ("count", "start_time", "time"):  # the same in every part
                out[name] = f0[f"{group}/{name}"][()]
            else:
                out[name] = np.concatenate([f[f"{group}/{name}"][()] for f in files],
                                           axis=_SEED_AXIS)
    if "packings" in f0:
        _write_merged_packings(files, g, identity)
    timing = g.create_group("timing")
    totals: dict[str, float | int] = {}
    for f in files:  # seconds and work add up; a time span is the longest part's
        for key, value in f["timing"].attrs.items():
            value = _py(value)
            totals[key] = (max(totals.get(key, value), value) if key.endswith("_time_units")
                           else totals.get(key, 0) + value)
    timing.attrs.update(totals)


def _packing_leaves(f: h5py.File) -> dict[str, np.ndarray]:
    """A part's saved packings as {leaf name: [S, ...]} (format 1: names "0", "1", ...)."""
    if "packings" not in f:
        raise ValueError(f"{f.filename!r} holds no prepared packings, where the other parts "
                         f"of its sweep do: the file is damaged; run the part again")
    saved = read_leaves(f["packings"])
    return saved if isinstance(saved, dict) else {str(i): x for i, x in enumerate(saved)}


def _write_merged_packings(files: list[h5py.File], g: h5py.File, identity: dict) -> None:
    """The parts' packings side by side along the seed axis. Parts of one sweep hold
    packings of the same shapes, except where a part's neighbour rows grew during its
    preparation (the DEM's `partner` rows and the history sized by them): those leaves
    are widened to the widest part's by the model's `pad_packings(leaves, shapes)` (a
    part's leaves `{name: [S, ...]}`, the trailing shapes wanted), which adds only empty
    rows, so that every seed's packing stays what its part prepared.

    Raises:
      ValueError: the shapes differ and the model can't widen them (naming the files
        and the shapes), or the parts' packings hold different leaves.
    """
    f0 = files[0]
    leaves = [_packing_leaves(f) for f in files]
    names = list(leaves[0])
    layout = "leaves" if "leaves" in f0["packings"].attrs else "n_leaves"
    for f, lv in zip(files[1:], leaves[1:]):
        if list(lv) != names:
            raise ValueError(f"the packings of {f.filename!r} hold the leaves {list(lv)}, those "
                             f"of {f0.filename!r} {names}: not parts of one sweep")

    def differing() -> dict[str, list[tuple[int, ...]]]:
        return {k: [tuple(lv[k].shape[1:]) for lv in leaves] for k in names
                if len({lv[k].shape[1:] for lv in leaves}) > 1}
    shapes = differing()
    if shapes:
        model = str(f0.attrs["model"])
        pad = models.lookup(model, "pad_packings")
        ranks_agree = all(len(set(map(len, s))) == 1 for s in shapes.values())
        if pad is None or not callable(pad) or layout != "leaves" or not ranks_agree:
            detail = "; ".join(
                f"{k}: " + ", ".join(f"{list(s)} in {f.filename!r}" for s, f in zip(shp, files))
                for k, shp in shapes.items())
            why = (f"the {model!r} model can't widen them (it has no pad_packings)"
                   if pad is None or not callable(pad) else
                   "they are of format version 1, which can't be widened"
                   if layout != "leaves" else "their ranks differ")
            raise ValueError(f"merge: the parts' packings differ in shape (per seed: {detail}) "
                             f"and {why}; merging would lose them. Rerun the parts with "
                             f"rows wide enough for every seed (e.g. a larger max_neighbors)")
        target = {k: tuple(max(dims) for dims in zip(*shp)) for k, shp in shapes.items()}
        for i, lv in enumerate(leaves):
            want = {k: t for k, t in target.items() if lv[k].shape[1:] != t}
            if want:
                widened = pad(lv, want)
                leaves[i] = {k: np.asarray(widened[k]) for k in names}
        left = differing()
        if left:
            raise ValueError(f"merge: the {model!r} model's pad_packings left the packings' "
                             f"shapes unequal: {left}")
    pk = g.create_group("packings")
    for k in names:
        pk.create_dataset(k, data=np.concatenate([lv[k] for lv in leaves]))
    if layout == "leaves":
        pk.attrs["leaves"] = np.asarray(names, dtype=h5py.string_dtype())
    else:
        pk.attrs["n_leaves"] = len(names)
    pk.attrs["seeds"] = np.asarray(identity["seeds"])
    pk.attrs["meta"] = f0["packings"].attrs["meta"]


def add_timing(path: FilePath, **values) -> None:
    """Add entries to a sweep file's timing (e.g. the workers' wall time and the merge's)."""
    with h5py.File(os.fspath(path), "r+") as f:
        f["timing"].attrs.update(values)
