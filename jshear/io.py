"""HDF5 storage of sweeps: written as the sweep goes, resumable, read back by `load`.

Layout of a sweep file (all arrays indexed [parameter, seed, ...]):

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
    /packings/<i>          leaves of the prepared packings, one per seed (DEM); attrs
                           seeds, meta (JSON of the parameters that made them)
    /checkpoint/<i>        leaves of the batched state after the last finished chunk
    /timing                attrs: wall seconds by phase and the work done

A chunk's records are written at fixed positions before its checkpoint and counter are
updated, so rerunning a chunk after an interruption rewrites the same values.
"""

from __future__ import annotations

import json
import os

import h5py
import numpy as np

FORMAT = "jshear-sweep"
FORMAT_VERSION = 1


def _version() -> str:
    from jshear import __version__
    return __version__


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
        path = os.fspath(path)
        if os.path.exists(path):
            existing = _read_identity(path)
            if existing == identity and resume:
                return cls(h5py.File(path, "r+"), program)
            if not overwrite:
                if existing is None:
                    why = "is not a jshear sweep file"
                elif existing != identity:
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
        f.attrs.update(format=FORMAT, format_version=FORMAT_VERSION, jshear_version=_version(),
                       model=prog.model, param_name=prog.param_name, identity=identity,
                       complete=False, chunks_done=0, warmup_chunks_done=0,
                       time_per_record=prog.time_per_record,
                       steps_per_record=prog.steps_per_record,
                       n_warmup_records=prog.n_warmup_records)
        for key, value in prog.config.items():
            f.attrs[key] = _attr_value(value)
        f.attrs[prog.param_name] = np.asarray(prog.param_values)
        f.attrs["seeds"] = np.asarray(prog.seeds)
        P, S, T, B = len(prog.param_values), len(prog.seeds), prog.n_records, prog.n_blocks
        f[prog.param_name] = np.asarray(prog.param_values)
        f["seeds"] = np.asarray(prog.seeds)
        f["time"] = (prog.n_warmup_records + np.arange(1, T + 1)) * prog.time_per_record
        count = prog.block_count()
        f["blocks/count"] = count
        f["blocks/start_time"] = (prog.n_warmup_records + np.arange(B) * prog.block_len) * prog.time_per_record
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
        """Leaves of the checkpointed batched state, or None before the first one."""
        if "checkpoint" not in self.f:
            return None
        return _read_leaves(self.f["checkpoint"])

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
        """The leaves of a pytree as datasets 0, 1, ... of a fresh group `name`."""
        import jax
        if name in self.f:
            del self.f[name]
        group = self.f.create_group(name)
        leaves = jax.tree_util.tree_leaves(tree)
        for i, leaf in enumerate(leaves):
            group.create_dataset(str(i), data=np.asarray(leaf))
        group.attrs["n_leaves"] = len(leaves)
        return group

    def _write_checkpoint(self, state):
        self._write_leaves("checkpoint_new", state)
        if "checkpoint" in self.f:
            del self.f["checkpoint"]
        self.f.move("checkpoint_new", "checkpoint")

    def commit_init(self, state, packings=None):
        """Checkpoint the initial (prepared) state, before any chunk; keep the model's
        prepared packings `(tree, meta)` for reuse by other sweeps."""
        if packings is not None:
            tree, meta = packings
            group = self._write_leaves("packings", tree)
            group.attrs["seeds"] = np.asarray(self.program.seeds)
            group.attrs["meta"] = json.dumps(meta, sort_keys=True)
        self._write_checkpoint(state)
        self.save_timing()

    def commit_warmup(self, done: int, state):
        self._write_checkpoint(state)
        self.f.attrs["warmup_chunks_done"] = done
        self.save_timing()

    def write_chunk(self, k: int, b0: int, block_sums: dict, r0: int, series: dict):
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
        self._write_checkpoint(state)
        self.f.attrs["chunks_done"] = done
        self.save_timing()

    def finish(self):
        self.f.attrs["complete"] = True
        self.save_timing()

    def to_result(self):
        from jshear.result import Result
        return Result.from_h5(self.f)


def _read_leaves(group) -> list:
    return [group[str(i)][()] for i in range(int(group.attrs["n_leaves"]))]


def _py(value):
    return value.item() if isinstance(value, np.generic) else value


def _read_identity(path: str):
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT:
                return None
            return str(f.attrs["identity"])
    except OSError:
        return None


def _describe_difference(old: dict, new: dict) -> str:
    diffs = []
    flat_old = {**{k: v for k, v in old.items() if k != "config"}, **old.get("config", {})}
    flat_new = {**{k: v for k, v in new.items() if k != "config"}, **new.get("config", {})}
    for key in sorted(set(flat_old) | set(flat_new)):
        if flat_old.get(key) != flat_new.get(key):
            diffs.append(f"{key}: file {flat_old.get(key)!r}, asked {flat_new.get(key)!r}")
    return "; ".join(diffs[:5]) or "format"


def read_packings(path):
    """The packings a sweep file keeps: (leaves, seeds, meta), or an error saying why."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"packings: no such sweep file: {path!r}")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT or "packings" not in f:
            raise ValueError(f"packings: {path!r} holds no prepared packings (a DEM sweep "
                             f"file written by jshear has them once its preparation ran)")
        group = f["packings"]
        return _read_leaves(group), [int(s) for s in group.attrs["seeds"]], json.loads(str(group.attrs["meta"]))


def load(path):
    """Read a sweep file written by `jshear.sweep(..., out=path)` into a Result.

    A file of an unfinished sweep loads too (`result.complete` is False); its unfinished
    records are NaN in the block sums and zeros in the series past `result.n_recorded`.
    """
    from jshear.result import Result
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such sweep file: {path!r}")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path!r} is not a jshear sweep file (no format={FORMAT!r} attribute)")
        return Result.from_h5(f)
