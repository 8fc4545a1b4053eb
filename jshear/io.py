"""The sweep file: its HDF5 layout, written as the sweep goes, read back by `load`.

Everything that reads or writes the layout is in this module. Layout of a sweep file
(arrays indexed [parameter, seed, ...])::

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

While the sweep runs, the file holds no records of its own: it carries the attribute
`commits` (its commit folder, `<file>.commits`), its records' datasets are virtual
(mapped onto the folder's commit files) and its chunk counts, timing and checkpoint are
those of the folder's last state file (`SweepStore`). A finished file is one file, as
laid out above; it has no `commits` attribute and no folder.

Format versions: 3 writes a running sweep as commits (above), never in place; 2 stored
the leaves of a saved state (checkpoint, packings) by key path
(`jshear.program.leaf_names`: "pos", "xi", ...; group attr `leaves`), and 1 by leaf
index ("0", "1", ...; group attr `n_leaves`), both written in place. All three are read,
and an unfinished file of format 1 or 2 is taken over as commits when it is resumed; a
file of a newer format is refused with its version.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from typing import Iterable, Union

import h5py
import numpy as np

from jshear import commits, models
from jshear._version import __version__
from jshear.program import leaf_names
from jshear.result import Result

FORMAT = "jshear-sweep"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)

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
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"out={path!r}: the folder {folder!r} is not writable; make it "
                         f"writable or choose another path")
    return path


class SweepStore:
    """A sweep's file while the sweep runs, committed chunk by chunk so that a kill at
    any instant loses at most the chunk in flight (`jshear.commits`).

    The sweep file `out` is written whole and renamed into place, never changed in
    place: at the start, and again after the initialisation (with the frames and
    packings it made). Each commit writes new files into the folder `out + ".commits"`:
    `commit-C.h5` with the chunk's records and frame, then `state-C.h5` with the state
    after it and the chunk counts; the state's rename commits chunk C (and the older
    state goes). The records of `out`'s datasets are HDF5 virtual datasets mapped onto
    the commit files, so `out` reads (with h5py or `load`) as the chunks finished so
    far. When the sweep finishes, `finish` writes `out` anew as one file holding every
    record and the last state, and removes the folder. `out=None` keeps the files in a
    temporary folder, without the flushes to disk.
    """

    def __init__(self, path: str, program, *, durable: bool = True, temp: str | None = None):
        self.path, self.program, self.durable, self._temp = path, program, durable, temp
        self.folder = path + COMMITS_SUFFIX
        self.counts = {k: 0 for k in COUNTS}
        self.latest: int | None = None  # the index of the last committed state
        self.complete = False
        self.timing: dict = {}

    # -- opening ---------------------------------------------------------------------
    @classmethod
    def open(cls, path, program, *, resume=True, overwrite=False):
        if path is None:
            temp = tempfile.mkdtemp(prefix="jshear-sweep-")
            store = cls(os.path.join(temp, "sweep.h5"), program, durable=False, temp=temp)
            store._start()
            return store
        path = check_out(path)
        identity = json.dumps(program.identity(), sort_keys=True)
        store = cls(path, program)
        if os.path.exists(path):
            existing, version = _read_identity(path)
            same = program.is_identity(existing)
            if same and resume:
                _check_version(path, version)
                store._reopen()
                return store
            if not overwrite:
                if existing is None:
                    why = "is not a jshear sweep file"
                elif not same:
                    why = ("holds a sweep with other parameters ("
                           + _describe_difference(json.loads(existing), json.loads(identity)) + ")")
                else:
                    why = "exists and resume=False"
                raise ValueError(f"out={path!r} {why}; choose another path or pass overwrite=True")
        store._start()
        return store

    @property
    def in_memory(self) -> bool:
        """Whether the store is a temporary one (out=None), gone when closed."""
        return self._temp is not None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._temp is not None:
            shutil.rmtree(self._temp, ignore_errors=True)

    def _start(self):
        """A fresh sweep: no commits, the header written."""
        self._fresh_folder()
        self._write_header()

    def _fresh_folder(self):
        shutil.rmtree(self.folder, ignore_errors=True)
        try:
            os.makedirs(self.folder)
        except OSError as err:
            raise commits.write_error(f"making the commit folder {self.folder!r} failed: "
                                      f"{commits.describe(err)}", err, self.folder) from err

    def _reopen(self):
        """Resume from the last committed state; tidy what a stopped process left."""
        with h5py.File(self.path, "r") as f:
            self.complete = bool(f.attrs["complete"])
            own = COMMITS_ATTR in f.attrs
            if self.complete or not own:
                self.counts = _committed_counts(f)
                self.timing = {k: _py(v) for k, v in f["timing"].attrs.items()}
        if self.complete:  # a leftover of a process stopped after its last rename
            shutil.rmtree(self.folder, ignore_errors=True)
            return
        if not own:
            self._adopt()
            return
        if os.path.exists(self.path + commits.TEMP_SUFFIX):  # a header cut short
            os.remove(self.path + commits.TEMP_SUFFIX)
        os.makedirs(self.folder, exist_ok=True)
        states, commit_files = _listing(self.folder)
        last = _last_state(self.folder, states)
        if last is not None:
            self.latest, self.counts, self.timing = last
        for name in os.listdir(self.folder):
            if name.endswith(commits.TEMP_SUFFIX):
                os.remove(os.path.join(self.folder, name))
        for c in states:
            if c != self.latest:
                os.remove(self._state_path(c))
        for c in commit_files:
            if self.latest is None or c > self.latest:
                os.remove(self._commit_path(c))

    def _adopt(self):
        """Go on with an unfinished file of format 1 or 2, which was written in place:
        its committed chunks become commit files and its checkpoint the state; a header
        with the file's own attributes replaces it last, so that a process stopped
        before leaves the old file as it was (and the next run adopts it again)."""
        prog = self.program
        self._fresh_folder()
        with h5py.File(self.path, "r") as f:
            new = f.get(NEW_CHECKPOINT)
            saved = new if new is not None and "leaves" in new.attrs else f.get("checkpoint")
            if saved is None:  # stopped before its initial state was committed
                self._start()
                return
            attrs = {k: v for k, v in f.attrs.items() if k not in COUNTS}
            attrs.update(format_version=FORMAT_VERSION, jshear_version=__version__)
            state, frames = read_leaves(saved), _frame_specs(f)
            packings = None
            if "packings" in f:
                packings = (read_leaves(f["packings"]), json.loads(str(f["packings"].attrs["meta"])))
            counts = _committed_counts(f)
            M = len(prog.param_values) * len(prog.seeds)

            def frame(i):  # frame i as the driver hands it over ({name: [M, ...]})
                if not frames:
                    return {}
                return self._frame(i, {n: f[f"frames/{n}"][:, :, i].reshape(
                    (M,) + tuple(shape)) for n, (shape, _) in frames.items()})
            records_of = {0: frame(0)} if frames else {}
            for k in range(counts["chunks_done"]):
                (b0, b1), (r0, r1) = prog.chunk_blocks_of(k), prog.chunk_records(k)
                records_of[_chunk_commit(prog, k)] = {
                    **_chunk_records({n: f[f"blocks/{n}"][:, :, b0:b1] for n in prog.record_names},
                                     {n: f[f"series/{n}"][:, :, r0:r1] for n in prog.series_names}),
                    **frame(k + 1)}
            self.timing = {k: _py(v) for k, v in f["timing"].attrs.items()}
        for c, records in records_of.items():
            self._write_commit(c, records)
        self._write_state(counts, state)
        self._write_header(frames=frames, packings=packings, attrs=attrs)

    # -- state -----------------------------------------------------------------------
    @property
    def chunks_done(self) -> int:
        return self.counts["chunks_done"]

    @property
    def warmup_chunks_done(self) -> int:
        return self.counts["warmup_chunks_done"]

    @property
    def state(self) -> dict | None:
        """The last committed state's leaves `{name: array}`, or None before the
        initialisation was committed."""
        if self.latest is None:
            return None
        with h5py.File(self._state_path(self.latest), "r") as s:
            return read_leaves(s["checkpoint"])

    def _state_path(self, c: int) -> str:
        return os.path.join(self.folder, _state_name(c))

    def _commit_path(self, c: int) -> str:
        return os.path.join(self.folder, _commit_name(c))

    # -- commits ---------------------------------------------------------------------
    def _write_header(self, frames: dict | None = None, packings=None, attrs=None):
        """`out` as a running sweep: attributes (the program's, or `attrs`), axes, and
        the records as virtual datasets over the commit files; `frames` {name: (shape,
        dtype)} of one member's frame, `packings` ({leaf: array}, meta)."""
        prog = self.program

        def fill(f):
            if attrs is None:
                _write_attrs(f, prog)
            else:
                f.attrs.update(attrs)
            f.attrs[COMMITS_ATTR] = os.path.basename(self.folder)
            _write_axes(f, prog)
            for name, (shape, dtype, fill_value, maps) in _layout(prog, frames).items():
                if 0 in shape:
                    commits.dataset(f, name, shape=shape, dtype=dtype)
                    continue
                layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
                for region, c, source_shape in maps:
                    layout[region] = h5py.VirtualSource(
                        f"{os.path.basename(self.folder)}/{_commit_name(c)}", name,
                        shape=source_shape, dtype=dtype)
                commits.point(f"{os.path.basename(self.path)}: write {name}")
                group, _, leaf = name.rpartition("/")
                f.require_group(group).create_virtual_dataset(leaf, layout, fillvalue=fill_value)
            if packings is not None:
                _write_packings(f, prog, *packings)
            f.create_group("timing")
        commits.write_file(self.path, fill, durable=self.durable, what="the sweep file")

    def _commit(self, counts: dict, state: dict, *, records=None, frame=None, header=None):
        """Commit C = warm-up + recorded chunks done: its records and frame (if any),
        the header (the initialisation's), then the state, whose rename commits it."""
        c = counts["warmup_chunks_done"] + counts["chunks_done"]
        if records is not None or frame is not None:
            self._write_commit(c, {**(records or {}), **(frame or {})})
        if header is not None:
            self._write_header(**header)
        self._write_state(counts, state)

    def _write_commit(self, c: int, records: dict):
        def fill(f):
            f.attrs["commit"] = c
            for name, values in records.items():
                commits.dataset(f, name, values)
        commits.write_file(self._commit_path(c), fill, durable=self.durable,
                           what=f"the records of commit {c} to")

    def _write_state(self, counts: dict, state):
        """The state after commit C (`state`: {leaf: array}, or a list for format 1's
        leaves by index); its rename commits C, and the state before goes."""
        c = counts["warmup_chunks_done"] + counts["chunks_done"]

        def fill(f):
            _write_leaves(f.create_group("checkpoint"), state)
            commits.point(f"{_state_name(c)}: write attributes")
            f.attrs.update(counts)
            f.attrs["timing"] = json.dumps(self.timing, sort_keys=True)
        commits.write_file(self._state_path(c), fill, durable=self.durable,
                           what=f"the state after commit {c} to")
        before, self.latest, self.counts = self.latest, c, dict(counts)
        if before is not None and before != c:
            commits.remove(self._state_path(before))

    def commit_init(self, state: dict, frame: dict | None = None, packings=None):
        """Commit the initial (prepared) state, before any chunk, with frame 0
        `{name: [M, ...]}` and the model's prepared packings `({leaf: [S, ...]}, meta)`
        kept for reuse by other sweeps."""
        frame_specs = None
        if frame is not None:
            frame_specs = {name: (v.shape[1:], v.dtype) for name, v in frame.items()}
        self._commit(dict(warmup_chunks_done=0, chunks_done=0), state,
                     frame=None if frame is None else self._frame(0, frame),
                     header=dict(frames=frame_specs, packings=packings))

    def commit_warmup(self, done: int, state: dict):
        self._commit(dict(self.counts, warmup_chunks_done=done), state)

    def commit_chunk(self, k: int, block_sums: dict, series: dict, frame: dict | None,
                     state: dict):
        """Commit recorded chunk k: its block sums `{name: [P, S, nb, ...]}`, series
        `{name: [P, S, n, ...]}`, frame `{name: [M, ...]}` (or None) and the state
        after it."""
        self._commit(dict(self.counts, chunks_done=k + 1), state,
                     records=_chunk_records(block_sums, series),
                     frame=None if frame is None else self._frame(k + 1, frame))

    def _frame(self, index: int, frame: dict) -> dict:
        prog = self.program
        P, S = len(prog.param_values), len(prog.seeds)
        records = 0 if index == 0 else prog.chunk_records(index - 1)[1]
        out = {f"frames/{name}": np.asarray(v).reshape((P, S, 1) + np.shape(v)[1:])
               for name, v in frame.items()}
        out["frames/time"] = np.asarray(
            [(prog.n_warmup_records + records) * prog.time_per_record])
        return out

    def finish(self):
        """Write `out` as one finished file (every record, the last state) and remove
        the commit folder."""
        prog = self.program
        with h5py.File(self.path, "r") as src, \
                h5py.File(self._state_path(self.latest), "r") as state:
            frames_done = 1 + prog.n_chunks if "frames" in src else 0

            def fill(f):
                for key, value in src.attrs.items():
                    if key != COMMITS_ATTR:
                        f.attrs[key] = value
                f.attrs.update(complete=True, **self.counts)
                for name, (shape, dtype, fill_value, maps) in _layout(prog, _frame_specs(src)).items():
                    kwargs = dict(chunks=(1, 1, max(1, min(shape[2], prog.chunk_len))) + shape[3:]
                                  ) if name.startswith("series/") else {}
                    out = commits.dataset(f, name, shape=shape, dtype=dtype, fillvalue=fill_value,
                                          **kwargs)
                    if 0 in shape:
                        continue
                    for region, c, _ in maps:
                        with h5py.File(self._commit_path(c), "r") as part:
                            out[region] = part[name][()]
                if "frames" in src:
                    f["frames"].attrs["frames_done"] = frames_done
                for name in _AXES + (prog.param_name,):
                    src.copy(src[name], f, name=name)
                if "packings" in src:
                    src.copy(src["packings"], f, name="packings")
                commits.point(f"{os.path.basename(self.path)}: write checkpoint")
                state.copy(state["checkpoint"], f, name="checkpoint")
                f.create_group("timing").attrs.update(self.timing)
            commits.write_file(self.path, fill, durable=self.durable, what="the finished sweep file")
        self.complete = True
        commits.point(f"{os.path.basename(self.folder)}: remove")
        shutil.rmtree(self.folder, ignore_errors=True)

    def to_result(self) -> Result:
        with _open_sweep_file(self.path) as f:
            return read_result(f)


COMMITS_SUFFIX = ".commits"
COMMITS_ATTR = "commits"  # a running sweep file's attribute: its commit folder's name
COUNTS = ("warmup_chunks_done", "chunks_done")
NEW_CHECKPOINT = "checkpoint_new"  # format 2's in-place commits
_AXES = ("seeds", "time", "blocks/count", "blocks/start_time")


def _chunk_records(block_sums: dict, series: dict) -> dict:
    """A chunk's records as a commit file holds them, by dataset name."""
    return {**{f"blocks/{n}": v for n, v in block_sums.items()},
            **{f"series/{n}": v for n, v in series.items()}}


def _write_attrs(f: h5py.File, prog) -> None:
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


def _write_axes(f: h5py.File, prog) -> None:
    """The sweep axis, the seeds, the records' times and the blocks' counts and starts."""
    f[prog.param_name] = np.asarray(prog.param_values)
    f["seeds"] = np.asarray(prog.seeds)
    f["time"] = (prog.n_warmup_records + np.arange(1, prog.n_records + 1)) * prog.time_per_record
    f["blocks/count"] = prog.block_count()
    f["blocks/start_time"] = (prog.n_warmup_records + prog.block_edges()[:-1]) * prog.time_per_record


def _write_leaves(group: h5py.Group, leaves) -> None:
    """Saved leaves by name ({name: array}), or by index (a list: format 1's layout)."""
    if isinstance(leaves, dict):
        for name, leaf in leaves.items():
            commits.dataset(group, name, leaf)
        group.attrs["leaves"] = np.asarray(list(leaves), dtype=h5py.string_dtype())
    else:
        for i, leaf in enumerate(leaves):
            commits.dataset(group, str(i), leaf)
        group.attrs["n_leaves"] = len(leaves)


def _write_packings(f: h5py.File, prog, leaves, meta: dict) -> None:
    group = f.create_group("packings")
    _write_leaves(group, leaves)
    group.attrs["seeds"] = np.asarray(prog.seeds)
    group.attrs["meta"] = json.dumps(meta, sort_keys=True)


def _layout(prog, frames: dict | None) -> dict:
    """The records' datasets of a sweep file: {name: (shape, dtype, fill value, maps)},
    maps a list of (region, commit index, the region's shape) saying which commit
    holds which part (recorded chunk k is commit n_warmup_chunks + 1 + k; frame 0 is the
    initialisation's, commit 0)."""
    P, S, T, B = len(prog.param_values), len(prog.seeds), prog.n_records, prog.n_blocks
    every = slice(None)
    chunk_commit = [_chunk_commit(prog, k) for k in range(prog.n_chunks)]

    def by_chunk(span_of, shape):  # span_of(k): chunk k's (first, end) along axis 2
        return [((every, every, slice(a, b)), c, (P, S, b - a) + shape)
                for c, (a, b) in zip(chunk_commit, map(span_of, range(prog.n_chunks)))]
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
        frame_commit = [0] + chunk_commit
        F = len(frame_commit)
        for name, (shape, dtype) in frames.items():
            shape = tuple(shape)
            out[f"frames/{name}"] = ((P, S, F) + shape, np.dtype(dtype), 0,
                                     [((every, every, slice(i, i + 1)), c, (P, S, 1) + shape)
                                      for i, c in enumerate(frame_commit)])
        out["frames/time"] = ((F,), np.dtype("f8"), np.nan,
                              [((slice(i, i + 1),), c, (1,)) for i, c in enumerate(frame_commit)])
    return out


def _frame_specs(f: h5py.File) -> dict | None:
    """{name: (one member's frame shape, dtype)} of a sweep file's frames, or None."""
    if "frames" not in f:
        return None
    return {name: (f[f"frames/{name}"].shape[3:], f[f"frames/{name}"].dtype)
            for name in f["frames"] if name != "time"}


def _listing(folder: str) -> tuple[set, set]:
    """The indices of the committed states and commit files in a commit folder."""
    states, commit_files = set(), set()
    for name in os.listdir(folder) if os.path.isdir(folder) else ():
        match = _COMMIT_NAME.fullmatch(name)
        if match:
            (states if match[1] == "state" else commit_files).add(int(match[2]))
    return states, commit_files


_COMMIT_NAME = re.compile(r"(state|commit)-(\d{6,})\.h5")


def _state_name(c: int) -> str:
    return f"state-{c:06d}.h5"


def _commit_name(c: int) -> str:
    return f"commit-{c:06d}.h5"


def _last_state(folder: str, states: set) -> tuple[int, dict, dict] | None:
    """(index, chunk counts, timing) of the last committed state among `states`."""
    if not states:
        return None
    c = max(states)
    with h5py.File(os.path.join(folder, _state_name(c)), "r") as s:
        return c, {k: int(s.attrs[k]) for k in COUNTS}, json.loads(str(s.attrs["timing"]))


def _chunk_commit(prog, k: int) -> int:
    """The commit of recorded chunk k: after the initial state (0) and the warm-up."""
    return prog.n_warmup_chunks + 1 + k


def _committed_counts(f: h5py.File) -> dict:
    """The chunk counts of a finished file, or of format 2's in-place commits: a new
    checkpoint written in full (its leaf list is written last) is committed even where
    the process was stopped before it replaced the old one."""
    for name in (NEW_CHECKPOINT, "checkpoint"):
        group = f.get(name)
        if group is not None and "leaves" in group.attrs and all(k in group.attrs for k in COUNTS):
            return {k: int(group.attrs[k]) for k in COUNTS}
    return {k: int(f.attrs.get(k, 0)) for k in COUNTS}


def _progress(f: h5py.File) -> tuple[dict, dict, int]:
    """(chunk counts, timing, frames done) of a sweep file: a running one's from its
    last committed state."""
    folder = _commit_folder(f)
    if folder is not None:
        last = _last_state(folder, _listing(folder)[0])
        if last is None:
            return {k: 0 for k in COUNTS}, {}, 0
        _, counts, timing = last
        return counts, timing, 1 + counts["chunks_done"]
    frames_done = int(f["frames"].attrs.get("frames_done", 0)) if "frames" in f else 0
    return (_committed_counts(f), {k: _py(v) for k, v in f["timing"].attrs.items()},
            frames_done)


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
    (counts, timing, frames_done), complete = _progress(f), bool(attrs["complete"])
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
                  phases=[str(p) for p in attrs["phases"]] if "phases" in attrs else None)


def load(path: FilePath) -> Result:
    """Read a sweep file written by `jshear.sweep(..., out=path)` into a Result.

    A file of an unfinished sweep loads too (`result.complete` is False); its unfinished
    records are NaN in the block sums and zeros in the series past `result.n_recorded`,
    as far as its last committed chunk. Files of format versions 1, 2 and 3 load.
    """
    for attempt in range(_LOAD_TRIES):
        with _open_sweep_file(path) as f:
            folder = _commit_folder(f)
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


def _commit_folder(f: h5py.File) -> str | None:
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


def merge(paths: Iterable[FilePath], out: FilePath, *, overwrite: bool = False,
          timing: dict | None = None) -> Result:
    """Join the files of the N parts of a sweep (`sweep(..., part="K/N")`) into one sweep
    file, equal to the one a single sweep of all seeds writes: records, block sums,
    frames and packings side by side along the seed axis, timing summed (and the
    merge's own seconds, `merge_s`). The merged file
    is complete and loads as any other; it keeps no checkpoint (there is nothing left to
    run). Where a part's neighbour rows grew in its preparation (the DEM), the model
    widens the other parts' packings to match (its `pad_packings`): packings are never
    left out. Nothing is written at `out` unless the merge succeeds.

    Args:
      paths: the part files, in any order.
      out: the merged sweep file.
      overwrite: replace an existing file at `out`.
      timing: entries added to the merged file's timing (the workers' wall time).

    Returns:
      The merged sweep's Result (`load(out)`).

    Raises:
      ValueError: parts of different sweeps, a part missing or given twice, a part not
        finished (naming the files and the parts), or packings of shapes that the model
        can't widen to one (naming the files and the shapes).
    """
    start = time.perf_counter()
    part_paths = [os.fspath(p) for p in paths]
    if not part_paths:
        raise ValueError("merge needs the part files of one sweep")
    if timing is not None and not (isinstance(timing, dict) and all(
            isinstance(k, str) and isinstance(v, (int, float)) for k, v in timing.items())):
        raise ValueError(f"timing must be a dict of names to numbers (e.g. "
                         f"{{'workers': 2}}), got {timing!r}")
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
    try:
        commits.write_file(out_path, lambda g: _write_merged(
            files, g, dict(identity, seeds=list(sweep_seeds)), timing or {}, start),
            what="the merged sweep file")
    finally:
        for f in files:
            f.close()
    return load(out_path)


def _write_merged(files, g, identity: dict, extra_timing: dict, start: float):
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
    timing.attrs.update({**totals, **extra_timing, "merge_s": time.perf_counter() - start})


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
