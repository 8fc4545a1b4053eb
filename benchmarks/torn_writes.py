"""Crash safety of a sweep's files at every syscall of a commit, replayed from strace.

A meso sweep is run to a base (its folder: `sweep.h5` and `sweep.h5.commits/`), then a
child process resumes it for one chunk under strace, which records every file operation
(opens that create or truncate, pwrite64 with its bytes, ftruncate, fsync, rename,
unlink, mkdir, rmdir). Two captures: one recorded chunk (from 2 warm-up + 2 recorded
chunks done) and the last chunk with `finish()` (from 2 + 7). Every prefix of the
operations under the sweep's folder is replayed onto a copy of the base: the folder a
SIGKILL after that operation leaves; so is each write torn (its first half only). With
`--power-loss`, also the folders a power cut can leave: every operation before the last
completed fsync or rename is durable, a write after it may be lost (one write dropped,
in the longest prefix that ends before the next barrier). Each folder is checked:
h5py opens `sweep.h5`, `jshear.load` reads it and its committed records equal those of
an uninterrupted sweep, `jshear.sweep` resumes it from the commit before or after the
one in flight, and the finished file equals the uninterrupted sweep bit for bit.

    python benchmarks/torn_writes.py [--power-loss] [--publish]
"""

import argparse
import collections
import contextlib
import datetime
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from helpers import assert_same_result  # noqa: E402

import jshear  # noqa: E402
import jshear.run.driver as jdriver  # noqa: E402

ARGS = dict(delta=[0.05, 0.3, 0.7], seeds=3, L=24, steps=1200, burn_in=150, n_blocks=8,
            series=("stress", "n_sb"), progress=False)
# (label, commits done in the base): the child commits the next one (and finishes at 10)
CAPTURES = [("one recorded chunk (commit 5 of 10)", 4),
            ("last chunk + finish() (commit 10)", 9)]
TRACE = ("openat,write,pwrite64,pwritev,ftruncate,rename,renameat,renameat2,unlink,"
         "unlinkat,rmdir,fsync,fdatasync,mkdir,close")
CHILD = ("import json, sys, jshear; kw = json.loads(sys.argv[2]); "
         "kw['series'] = tuple(kw['series']); "
         "jshear.sweep('meso', out=sys.argv[1], max_chunks=1, **kw)")
OUTCOMES = ("unopenable", "load fails", "load wrong", "resume fails", "wrong start",
            "not bitwise", "left files", "fine")
SECTION = "torn-writes"

# The same replay of the in-place layout (commit aa3e6d5, /tmp/torn_experiment.py, its
# HDF5 sec2 captures via strace; no fsync there, so "drop" = any one write lost):
# (capture, crash, states, unopenable, load fails, load wrong, resume fails, not bitwise, fine)
OLD_LAYOUT = [
    ("one recorded chunk + its commit", "kill after each write", 63, 0, 4, 1, 1, 0, 57),
    ("one recorded chunk + its commit", "torn write", 62, 0, 5, 1, 1, 0, 55),
    ("one recorded chunk + its commit", "one write lost", 62, 1, 0, 41, 3, 3, 14),
    ("last chunk + finish()", "kill after each write", 72, 0, 13, 1, 0, 0, 58),
    ("last chunk + finish()", "torn write", 71, 1, 13, 1, 0, 0, 56),
    ("last chunk + finish()", "one write lost", 71, 1, 4, 41, 1, 0, 24),
]
OLD_SUMMARY = (
    "In place: a kill after the chunk counter's write (write 50 of 62) loaded as one chunk "
    "more, its records silently zero (records 264-392; 924-1049 in the last chunk); after "
    "writes 51-53 (51-55 in the last chunk) objects lay past the superblock's end of "
    "allocation (HDF5 `addr overflow ... eoa`), load and resume failed; after write 57 the "
    "resume failed (`attribute already exists`); in the last chunk, a kill in the timing's "
    "write (58-59) left `message not aligned` and one inside finish() (62-66 of 71) a file "
    "without its `complete` attribute; torn writes added corrupt attributes and an "
    "unopenable file; losing any one write (no fsync) gave silent zeros or NaN in 41 of 62 "
    "states.")


# -- the base and the captures ------------------------------------------------------
def build_base(folder: str, commits_done: int) -> str:
    """A sweep run to `commits_done` commits after its initialisation, in `folder`."""
    os.makedirs(folder)
    out = os.path.join(folder, "sweep.h5")
    jshear.sweep("meso", out=out, max_chunks=commits_done, **ARGS)
    return out


def snapshot(root: str) -> dict:
    """A folder's content: {relative path: bytes of a file, or None for a folder}."""
    state = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs:
            state[os.path.relpath(os.path.join(folder, name), root)] = None
        for name in files:
            path = os.path.join(folder, name)
            with open(path, "rb") as f:
                state[os.path.relpath(path, root)] = f.read()
    return state


def capture(base: str, work: str) -> list:
    """The file operations under the sweep's folder of a child process that resumes the
    base for one chunk, from strace; checked to rebuild the folder the child left."""
    root = os.path.join(work, "trace")
    shutil.copytree(base, root)
    root = os.path.realpath(root)
    log = os.path.join(work, "strace.log")
    subprocess.run(["strace", "-f", "-y", "-xx", "-s", str(1 << 24), "-o", log,
                    "-e", "trace=" + TRACE, sys.executable, "-c", CHILD,
                    os.path.join(root, "sweep.h5"), json.dumps(ARGS)],
                   check=True, cwd=work)
    with open(log) as f:
        ops = parse_strace(f, root, cwd=work)
    assert replay(snapshot(base), ops) == snapshot(root), "the replay differs from the child's"
    return ops


# -- parsing strace -------------------------------------------------------------------
HEX = r'"((?:\\x[0-9a-f]{2})*)"'  # a string argument, every byte as \xNN (strace -xx)
FD = r'(?:-?\d+|AT_FDCWD)<((?:\\x[0-9a-f]{2})*)>'  # a descriptor with its path (strace -y)
PATTERNS = {
    "openat": re.compile(rf"openat\({FD}, {HEX}, ([A-Z_|]+)(?:, \d+)?\) = \d+"
                         rf"<((?:\\x[0-9a-f]{{2}})*)>$"),
    "pwrite64": re.compile(rf"pwrite64\({FD}, {HEX}, (\d+), (\d+)\) = (\d+)$"),
    "ftruncate": re.compile(rf"ftruncate\({FD}, (\d+)\) = 0$"),
    "fsync": re.compile(rf"f(?:data)?sync\({FD}\) = 0$"),
    "rename": re.compile(rf"rename\({HEX}, {HEX}\) = 0$"),
    "renameat": re.compile(rf"renameat2?\({FD}, {HEX}, {FD}, {HEX}(?:, \w+)?\) = 0$"),
    "unlink": re.compile(rf"unlink\({HEX}\) = 0$"),
    "unlinkat": re.compile(rf"unlinkat\({FD}, {HEX}, (\w+)\) = 0$"),
    "rmdir": re.compile(rf"rmdir\({HEX}\) = 0$"),
    "mkdir": re.compile(rf"mkdir\({HEX}, 0?\d+\) = 0$"),
}
ALIASES = {"fdatasync": "fsync", "renameat2": "renameat"}
NOTHING = re.compile(r"(?!)")  # the pattern of a call that touches no file's content


def _text(hexed: str) -> str:
    return bytes.fromhex(hexed.replace("\\x", "")).decode(errors="surrogateescape")


def _joined(lines):
    """strace lines (pid prefix dropped), with each '<unfinished ...>' call joined to
    its '<... resumed>' rest."""
    pending = {}
    for line in lines:
        pid, call = line.rstrip("\n").split(None, 1)  # strace pads the pid with spaces
        if call.endswith(" <unfinished ...>"):
            pending[pid] = call[:-len(" <unfinished ...>")]
        elif call.startswith("<... "):
            yield pending.pop(pid) + call.split(" resumed>", 1)[1]
        else:
            yield call


def parse_strace(lines, root: str, cwd: str) -> list:
    """The successful file operations under `root`, in order, as tuples:
    ("create", path, truncate), ("write", path, offset, bytes), ("truncate", path, size),
    ("fsync", path), ("rename", old, new), ("unlink", path), ("rmdir", path),
    ("mkdir", path); paths relative to `root` ("." for the folder itself)."""
    def under(folder: str, name: str):
        path = os.path.normpath(os.path.join(folder, _text(name)))
        inside = path == root or path.startswith(root + os.sep)
        return os.path.relpath(path, root) if inside else None

    ops = []
    for call in _joined(lines):
        name = call.partition("(")[0]
        if " = -1 " in call or name == "close" or "\\x" not in call:
            continue
        m = PATTERNS.get(ALIASES.get(name, name), NOTHING).match(call)
        if m is None:  # fine unless its file or path (not the bytes it writes) is ours
            names = re.findall(r"<((?:\\x[0-9a-f]{2})+)>", call)
            if name not in ("write", "pwritev", "pwritev2"):
                names += re.findall(HEX, call)
            if any(under("/", n) is not None for n in names):
                raise ValueError(f"an operation on the sweep's folder not understood: {call[:300]}")
            continue
        if name == "openat":
            flags = m[3].split("|")
            op = (("create", under("/", m[4]), "O_TRUNC" in flags) if "O_CREAT" in flags else
                  ("truncate", under("/", m[4]), 0) if "O_TRUNC" in flags else None)
            if op is None:  # opened to read
                continue
        elif name == "pwrite64":
            data = bytes.fromhex(m[2].replace("\\x", ""))
            assert len(data) == int(m[3]) == int(m[5]), f"a short or cut write: {call[:300]}"
            op = ("write", under("/", m[1]), int(m[4]), data)
        elif name == "ftruncate":
            op = ("truncate", under("/", m[1]), int(m[2]))
        elif name in ("fsync", "fdatasync"):
            op = ("fsync", under("/", m[1]))
        elif name == "rename":
            op = ("rename", under(cwd, m[1]), under(cwd, m[2]))
        elif name in ("renameat", "renameat2"):
            op = ("rename", under(_text(m[1]), m[2]), under(_text(m[3]), m[4]))
        elif name == "unlinkat":
            op = ("rmdir" if "AT_REMOVEDIR" in m[3] else "unlink", under(_text(m[1]), m[2]))
        else:  # unlink, rmdir, mkdir
            op = (name, under(cwd, m[1]))
        paths = op[1:3] if op[0] == "rename" else op[1:2]
        if None in paths:
            if any(paths):
                raise ValueError(f"an operation across the sweep's folder: {call[:300]}")
            continue
        ops.append(op)
    return ops


# -- replaying ------------------------------------------------------------------------
def apply(state: dict, op: tuple, torn: bool = False) -> None:
    """Apply one operation to a folder's content (a write `torn`: its first half)."""
    kind, path = op[0], op[1]
    if kind == "create":
        if path not in state or op[2]:
            state[path] = b""
    elif kind == "write":
        data = op[3][:len(op[3]) // 2] if torn else op[3]
        old = state[path]
        old += b"\0" * max(0, op[2] - len(old))
        state[path] = old[:op[2]] + data + old[op[2] + len(data):]
    elif kind == "truncate":
        state[path] = state[path][:op[2]] + b"\0" * max(0, op[2] - len(state[path]))
    elif kind == "rename":
        assert state[path] is not None, "renaming a folder"
        state[op[2]] = state.pop(path)
    elif kind in ("unlink", "rmdir"):
        assert kind == "unlink" or not any(p.startswith(path + os.sep) for p in state)
        del state[path]
    elif kind == "mkdir":
        state[path] = None


def replay(base: dict, ops, torn_last: bool = False) -> dict:
    """The base folder's content after `ops` (the last one torn, if asked)."""
    state = dict(base)
    for i, op in enumerate(ops):
        apply(state, op, torn=torn_last and i == len(ops) - 1)
    return state


def materialise(state: dict, root: str) -> str:
    """Write a folder's content at `root` (replacing it); the sweep file's path."""
    shutil.rmtree(root, ignore_errors=True)
    os.makedirs(root)
    for path in sorted(state, key=lambda p: state[p] is not None):
        full = os.path.join(root, path)
        if state[path] is None:
            os.makedirs(full, exist_ok=True)
        else:
            os.makedirs(os.path.dirname(full), exist_ok=True)
            with open(full, "wb") as f:
                f.write(state[path])
    return os.path.join(root, "sweep.h5")


def kill_states(ops):
    """(model, index of the operation, ops replayed, last torn) of every SIGKILL point:
    after each operation, and inside each write (half its bytes)."""
    for i in range(len(ops) + 1):
        yield "kill after each operation", i, ops[:i], False
    for i, op in enumerate(ops):
        if op[0] == "write" and len(op[3]) > 1:
            yield "torn write (half its bytes)", i + 1, ops[:i + 1], True


def power_states(ops):
    """Power cuts: for each write, the longest prefix that ends before the next fsync
    or rename (the barrier that would make it durable), with that write lost."""
    barriers = [i for i, op in enumerate(ops) if op[0] in ("fsync", "rename")] + [len(ops)]
    for i, op in enumerate(ops):
        if op[0] == "write":
            end = next(b for b in barriers if b > i)
            yield "power loss: one write after the last barrier lost", i + 1, \
                ops[:i] + ops[i + 1:end], False


def describe(op: tuple) -> str:
    """One operation in words."""
    if op[0] == "write":
        return f"pwrite64 {op[1]} offset {op[2]} ({len(op[3])} bytes)"
    if op[0] == "create":
        return f"openat(O_CREAT{'|O_TRUNC' if op[2] else ''}) {op[1]}"
    if op[0] == "rename":
        return f"rename {op[1]} -> {op[2]}"
    return " ".join(str(x) for x in op)


# -- checking a folder ----------------------------------------------------------------
def short(err: BaseException) -> str:
    """An exception as one line of at most 300 characters."""
    return " ".join(f"{type(err).__name__}: {err}".split())[:300]


@contextlib.contextmanager
def resume_starts():
    """A list that notes, for each resumed run, the commits done (warm-up + recorded
    chunks) it starts from (`jshear.run.driver._drive`'s store)."""
    seen, real = [], jdriver._drive

    def spy(program, store, **kwargs):
        seen.append(store.warmup_chunks_done + store.chunks_done)
        return real(program, store, **kwargs)
    jdriver._drive = spy
    try:
        yield seen
    finally:
        jdriver._drive = real


def check_loaded(part, full, recorded: set) -> None:
    """A loaded unfinished sweep holds one of the `recorded` chunk counts and the
    uninterrupted sweep's records up to them (NaN block sums and zero series after); a
    finished one equals the uninterrupted sweep."""
    if part.complete:
        assert_same_result(full, part)
        return
    assert part.chunks_done in recorded, f"chunks_done={part.chunks_done}, not one of {recorded}"
    done = int(np.searchsorted(np.cumsum(full.block_count), part.n_recorded, side="right"))
    for name, values in full.blocks.items():
        want = values.copy()
        want[:, :, done:] = np.nan
        np.testing.assert_array_equal(part.blocks[name], want, err_msg=f"blocks/{name}")
    for name, values in full.data.items():
        if isinstance(values, np.ndarray) and values.ndim >= 3:
            want = values.copy()
            want[:, :, part.n_recorded:] = 0
            np.testing.assert_array_equal(part.data[name], want, err_msg=f"series/{name}")


def check(out: str, full, before: int, warmup: int) -> tuple:
    """(outcome, detail, start) of a folder left by a crash during commit `before` + 1:
    start is the commits done the resume began from ("finished" if none was left)."""
    try:
        h5py.File(out, "r").close()
    except Exception as err:  # noqa: BLE001 -- any failure is an outcome
        return "unopenable", short(err), None
    try:
        part = jshear.load(out)
        check_loaded(part, full, {before - warmup, before + 1 - warmup})
    except AssertionError as err:
        return "load wrong", short(err), None
    except Exception as err:  # noqa: BLE001 -- any failure is an outcome
        return "load fails", short(err), None
    with resume_starts() as starts:
        try:
            result = jshear.sweep("meso", out=out, **ARGS)
        except Exception as err:  # noqa: BLE001 -- any failure is an outcome
            return "resume fails", short(err), None
    start = starts[0] if starts else "finished"
    last = before + 1 == warmup + full.chunks_done
    if start not in (before, before + 1) and not (start == "finished" and last):
        return "wrong start", f"resumed from {start} commits done", start
    if not part.complete and start != warmup + part.chunks_done:
        return "wrong start", f"loaded {part.chunks_done} chunks, resumed from {start}", start
    try:
        assert_same_result(full, result)
        assert_same_result(full, jshear.load(out))
    except AssertionError as err:
        return "not bitwise", short(err), start
    left = sorted(os.listdir(os.path.dirname(out)))
    if left != ["sweep.h5"]:
        return "left files", f"after the resume the folder holds {left}", start
    return "fine", "", start


class Row:
    """The outcomes of one crash model in one capture."""

    def __init__(self, capture: str, model: str):
        self.capture, self.model = capture, model
        self.outcomes, self.starts = collections.Counter(), collections.Counter()
        self.distinct, self.failures = set(), []

    def add(self, key: str, outcome: str, start, failure: str) -> None:
        self.outcomes[outcome] += 1
        self.starts[start] += 1
        self.distinct.add(key)
        if outcome != "fine":
            self.failures.append(failure)


def control(final: dict, check_state) -> str:
    """The checker is not blind: the capture's last folder with its newest commit file
    removed (records that a committed state counts) must fail; its outcome."""
    records = sorted(p for p in final if re.search(r"commit-\d+\.h5$", p))
    if not records:
        return ""
    broken = {p: v for p, v in final.items() if p != records[-1]}
    outcome = check_state(broken)[0]
    assert outcome != "fine", "the checker passed a folder that lost a commit's records"
    return f"{records[-1]} removed from the last folder: {outcome}"


def run_capture(label: str, commits_done: int, full, work: str, power_loss: bool):
    """Build the base, capture the next commit, check every crash state: (Rows, the
    operations' kinds counted, the control's outcome)."""
    base = build_base(os.path.join(work, "base"), commits_done)
    warmup = commits_done - jshear.load(base).chunks_done
    ops = capture(os.path.dirname(base), work)
    kinds = collections.Counter(op[0] for op in ops)
    print(f"{label}: {len(ops)} operations under the sweep's folder: {dict(kinds)}", flush=True)
    base_state = snapshot(os.path.dirname(base))
    seen, rows = {}, {}

    def check_state(state):
        key = hashlib.sha256(repr(sorted(state.items())).encode()).hexdigest()
        if key not in seen:
            seen[key] = check(materialise(state, os.path.join(work, "state")), full,
                              commits_done, warmup)
        return seen[key] + (key,)

    states = list(kill_states(ops)) + (list(power_states(ops)) if power_loss else [])
    for model, index, replayed, torn in states:
        outcome, detail, start, key = check_state(replay(base_state, replayed, torn_last=torn))
        op = describe(ops[index - 1]) if index else "before the first operation"
        rows.setdefault(model, Row(label, model)).add(
            key, outcome, start,
            f"{label}, {model}, operation {index} of {len(ops)} ({op}): {outcome}: {detail}")
    checked = control(replay(base_state, ops), check_state)
    shutil.rmtree(os.path.join(work, "base"))
    shutil.rmtree(os.path.join(work, "trace"))
    return list(rows.values()), kinds, checked


# -- the report -----------------------------------------------------------------------
def table(rows: list) -> list:
    """Markdown lines of the new layout's outcomes."""
    lines = ["| capture | crash | states (distinct) | " + " | ".join(OUTCOMES)
             + " | resumed from (commits done: states) |",
             "|---" * (len(OUTCOMES) + 4) + "|"]
    for row in rows:
        starts = sorted((k, v) for k, v in row.starts.items() if isinstance(k, int))
        starts += [(k, v) for k, v in row.starts.items() if isinstance(k, str)]
        lines.append(f"| {row.capture} | {row.model} | {sum(row.outcomes.values())} "
                     f"({len(row.distinct)}) | "
                     + " | ".join(str(row.outcomes[o]) for o in OUTCOMES)
                     + " | " + ", ".join(f"{k}: {v}" for k, v in starts) + " |")
    return lines


def old_table() -> list:
    """Markdown lines of the in-place layout's outcomes (commit aa3e6d5)."""
    lines = ["| capture | crash | states | unopenable | load fails | load wrong (silent) | "
             "resume fails | not bitwise | fine |", "|---" * 9 + "|"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in OLD_LAYOUT]
    return lines


def section(results: list, args, seconds: float) -> list:
    """The RESULTS.md section, markers included."""
    from meso import machine
    rows = [row for rs, _, _ in results for row in rs]
    failures = [f for row in rows for f in row.failures]
    command = "python benchmarks/torn_writes.py" + " --power-loss" * args.power_loss
    lines = [f"<!-- {SECTION}:start -->",
             f"## Crash safety of the sweep's files at every syscall (`{command}`)", "",
             f"Machine: {machine()}, h5py {h5py.__version__}, HDF5 {h5py.version.hdf5_version}; "
             f"{datetime.date.today().isoformat()}, {seconds:.0f} s. The meso sweep "
             "(3 Delta x 3 seeds, L = 24, 1200 steps, 2 warm-up + 8 recorded chunks, series "
             "stress and n_sb) resumed for one chunk in a child process under strace; every "
             "prefix of its file operations under the sweep's folder (opens that create, "
             "pwrite64, ftruncate, fsync, rename, unlink, mkdir, rmdir) replayed onto the "
             "base folder, each write also torn in half; with --power-loss, each write lost "
             "from the longest prefix before the next fsync or rename. Each folder: h5py "
             "opens `sweep.h5`; `jshear.load` reads it with the committed records equal to "
             "an uninterrupted sweep's ('load wrong' otherwise); `jshear.sweep` resumes it "
             "from the commit before or after the one in flight ('wrong start' otherwise, "
             "0 included) and finishes bit for bit equal to the uninterrupted sweep, with "
             "nothing left beside `sweep.h5`. Equal folders are checked once.", ""]
    for (rs, kinds, _), (label, _) in zip(results, CAPTURES):
        lines.append(f"- {label}: {sum(kinds.values())} operations ("
                     + ", ".join(f"{v} {k}" for k, v in kinds.items()) + ")")
    lines += [""] + table(rows)
    lines += ["", "Failing states: " + ("none." if not failures else f"{len(failures)}:")]
    lines += [f"- {f}" for f in failures[:20]]
    lines += [""] + [f"Control (the checker catches a lost commit): {c}."
                     for _, _, c in results if c]
    lines += ["", "The same replay of the in-place layout it replaced (measured on commit "
              "aa3e6d5 with /tmp/torn_experiment.py, HDF5's own writes via strace; that "
              "layout had no fsync, so a power cut could lose any one write):", ""]
    lines += old_table()
    lines += ["", OLD_SUMMARY, "", f"<!-- {SECTION}:end -->"]
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--power-loss", action="store_true",
                        help="also check the folders a power cut can leave")
    parser.add_argument("--publish", action="store_true",
                        help="write the table into benchmarks/RESULTS.md")
    args = parser.parse_args()
    if shutil.which("strace") is None:
        sys.exit("torn_writes.py needs strace")
    t0 = time.perf_counter()
    full = jshear.sweep("meso", out=None, **ARGS)
    work = os.path.realpath(tempfile.mkdtemp(prefix="jshear-torn-"))
    try:
        results = [run_capture(label, done, full, work, args.power_loss)
                   for label, done in CAPTURES]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for rows, _, _ in results:
        for failure in (f for row in rows for f in row.failures):
            print("FAILING:", failure)
    lines = section(results, args, time.perf_counter() - t0)
    if args.publish:
        from meso import publish
        publish(SECTION, lines)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
