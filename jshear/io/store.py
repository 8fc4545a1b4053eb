"""The running sweep's file (`SweepStore`): opened (fresh, resumed, or an old format
taken over) under the file's lock, then committed chunk by chunk and finished as one
file."""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import h5py

from jshear.io import commits
from jshear.io import extension, legacy, lock
from jshear.io.layout import (AXES, COMMITS_ATTR, COMMITS_SUFFIX, COUNTS, EXTENSIONS_ATTR,
                              FilePath, check_version, chunk_records, commit_name, datasets,
                              frame_records, frame_specs, last_state, listing, py,
                              read_leaves, state_name, write_attrs, write_axes,
                              write_leaves, write_packings)
from jshear.io.read import describe_difference, open_sweep_file, read_identity, read_result
from jshear.result import Result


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
    any instant loses at most the chunk in flight (`jshear.io.commits`).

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
        self._lock: lock.Lock | None = None

    # -- opening ---------------------------------------------------------------------
    @classmethod
    def open(cls, path, program, *, resume=True, overwrite=False, extend=False):
        """The store of `path` (None: a temporary one), under the file's lock: resumed
        where it holds this sweep unfinished (its leftovers tidied), else started; with
        `extend`, a finished shorter sweep in `path` goes on as this longer one
        (`jshear.io.extension`).

        Raises:
          SweepLocked: another process writes `path` (nothing was touched).
          ValueError: `path` holds something else and not overwrite (or resume=False);
            with extend, `path` holds no sweep this one can go on from.
        """
        if extend and (path is None or not os.path.exists(path)):
            raise ValueError(f"extend=True goes on from a finished sweep's file, and out="
                             f"{path!r} {'is not given' if path is None else 'does not exist'}")
        if path is None:
            temp = tempfile.mkdtemp(prefix="jshear-sweep-")
            store = cls(os.path.join(temp, "sweep.h5"), program, durable=False, temp=temp)
            store._start()
            return store
        path = check_out(path)
        store = cls(path, program)
        store._lock = lock.acquire(path)  # before anything is written or removed
        try:
            store._open(resume, overwrite, extend)
        except BaseException:
            store.close()
            raise
        return store

    def _open(self, resume: bool, overwrite: bool, extend: bool):
        path, program = self.path, self.program
        if os.path.exists(path):
            existing, version = read_identity(path)
            same = program.is_identity(existing)
            if same and resume:
                check_version(path, version)
                self._reopen()
                return
            if extend and existing is not None:
                check_version(path, version)
                self._extend()
                return
            if not overwrite:
                identity = json.dumps(program.identity(), sort_keys=True)
                if existing is None:
                    why = "is not a jshear sweep file"
                elif not same:
                    why = ("holds a sweep with other parameters ("
                           + describe_difference(json.loads(existing), json.loads(identity)) + ")")
                else:
                    why = "exists and resume=False"
                raise ValueError(f"out={path!r} {why}; choose another path or pass overwrite=True")
        self._start()

    @property
    def in_memory(self) -> bool:
        """Whether the store is a temporary one (out=None), gone when closed."""
        return self._temp is not None

    def close(self):
        """Release the file's lock (a temporary store's files go)."""
        if self._temp is not None:
            shutil.rmtree(self._temp, ignore_errors=True)
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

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
                self.counts = legacy.committed_counts(f)
                self.timing = {k: py(v) for k, v in f["timing"].attrs.items()}
        if self.complete:  # a leftover of a process stopped after its last rename
            shutil.rmtree(self.folder, ignore_errors=True)
            return
        if not own:
            self._adopt()
            return
        if os.path.exists(self.path + commits.TEMP_SUFFIX):  # a header cut short
            os.remove(self.path + commits.TEMP_SUFFIX)
        os.makedirs(self.folder, exist_ok=True)
        states, commit_files = listing(self.folder)
        last = last_state(self.folder, states)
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
        self._fresh_folder()
        old = legacy.read_in_place(self.path, self.program)
        if old is None:  # stopped before its initial state was committed
            self._start()
            return
        self.timing = old.timing
        for c, records in old.commits.items():
            self._write_commit(c, records)
        self._write_state(old.counts, old.state)
        self._write_header(frames=old.frames, packings=old.packings, attrs=old.attrs)

    def _extend(self):
        """Go on from the finished shorter sweep in the file as this longer one: its
        chunks become this sweep's first commits and its last state the state to resume
        from; the header, renamed over the finished file last, records the extension.
        A process stopped before that leaves the finished file as it was."""
        finished = extension.read_finished(self.path)
        extension.check(self.path, finished, self.program)
        self._fresh_folder()
        old = legacy.read_in_place(self.path, self.program)
        self.timing = old.timing
        for c, records in old.commits.items():
            self._write_commit(c, records)
        self._write_state(old.counts, old.state)
        self._write_header(frames=old.frames, packings=old.packings,
                           extensions=extension.record(finished, self.program))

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
        return os.path.join(self.folder, state_name(c))

    def _commit_path(self, c: int) -> str:
        return os.path.join(self.folder, commit_name(c))

    # -- commits ---------------------------------------------------------------------
    def _write_header(self, frames: dict | None = None, packings=None, attrs=None,
                      extensions: list | None = None):
        """`out` as a running sweep: attributes (the program's, or `attrs`), axes, and
        the records as virtual datasets over the commit files; `frames` {name: (shape,
        dtype)} of one member's frame, `packings` ({leaf: array}, meta), `extensions`
        the record of the extensions of a finished sweep this one goes on from."""
        prog = self.program

        def fill(f):
            if attrs is None:
                write_attrs(f, prog)
            else:
                f.attrs.update(attrs)
            if extensions:
                f.attrs[EXTENSIONS_ATTR] = json.dumps(extensions, sort_keys=True)
            f.attrs[COMMITS_ATTR] = os.path.basename(self.folder)
            write_axes(f, prog)
            for name, (shape, dtype, fill_value, maps) in datasets(prog, frames).items():
                if 0 in shape:
                    commits.dataset(f, name, shape=shape, dtype=dtype)
                    continue
                layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
                for region, c, source_shape in maps:
                    layout[region] = h5py.VirtualSource(
                        f"{os.path.basename(self.folder)}/{commit_name(c)}", name,
                        shape=source_shape, dtype=dtype)
                commits.point(f"{os.path.basename(self.path)}: write {name}")
                group, _, leaf = name.rpartition("/")
                f.require_group(group).create_virtual_dataset(leaf, layout, fillvalue=fill_value)
            if packings is not None:
                write_packings(f, prog, *packings)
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
            write_leaves(f.create_group("checkpoint"), state)
            commits.point(f"{state_name(c)}: write attributes")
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
        specs = None
        if frame is not None:
            specs = {name: (v.shape[1:], v.dtype) for name, v in frame.items()}
        self._commit(dict(warmup_chunks_done=0, chunks_done=0), state,
                     frame=None if frame is None else frame_records(self.program, 0, frame),
                     header=dict(frames=specs, packings=packings))

    def commit_warmup(self, done: int, state: dict):
        self._commit(dict(self.counts, warmup_chunks_done=done), state)

    def commit_chunk(self, k: int, block_sums: dict, series: dict, frame: dict | None,
                     state: dict):
        """Commit recorded chunk k: its block sums `{name: [P, S, nb, ...]}`, series
        `{name: [P, S, n, ...]}`, frame `{name: [M, ...]}` (or None) and the state
        after it."""
        self._commit(dict(self.counts, chunks_done=k + 1), state,
                     records=chunk_records(block_sums, series),
                     frame=None if frame is None else frame_records(self.program, k + 1, frame))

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
                for name, (shape, dtype, fill_value, maps) in datasets(prog, frame_specs(src)).items():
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
                for name in AXES + (prog.param_name,):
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
        with open_sweep_file(self.path) as f:
            return read_result(f)

