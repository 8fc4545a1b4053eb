"""Compile time, counted apart from the work, and compiled programs kept for reuse.

Every jax compilation in the process (tracing, lowering, XLA's compile) reports its
duration through `jax.monitoring`; `Stopwatch` subtracts what was spent compiling while it
ran, so that a sweep's phase times are their own work and `timing["compile_s"]` holds the
rest. `cached(key, build)` keeps a compiled program for the life of the process: a second
sweep with the same static configuration (other seeds, parameter values, out file) compiles
nothing. Across processes, jax's persistent compilation cache serves, where the user turns it on
(`enable_compilation_cache`).
"""

from __future__ import annotations

import collections
import os
import time

import jax

_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
           "/jax/core/compile/jaxpr_to_mlir_module_duration",
           "/jax/core/compile/backend_compile_duration")
_totals = {"seconds": 0.0, "compilations": 0}
# Compiled programs kept, the most recently used last; the oldest go beyond this many
# (a notebook that tries many configurations does not hold them all).
MAX_PROGRAMS = 64
_programs: collections.OrderedDict = collections.OrderedDict()


# The latest compile events as (start, end) on this clock, the outermost only: jax before
# 0.10 reports a trace nested in another trace (a scan's body in a jit) as an event of its
# own, inside the time of the one that holds it, which ends later; that time counts once.
_spans: collections.deque = collections.deque(maxlen=256)


def _listen(event: str, duration: float, **_):
    if event in _EVENTS:
        end = time.perf_counter()
        start = end - duration
        while _spans and _spans[-1][1] > start:  # held by this one: counted again in it
            held_start, held_end = _spans.pop()
            _totals["seconds"] -= held_end - held_start
            start = min(start, held_start)
        _spans.append((start, end))
        _totals["seconds"] += end - start
        if event == _EVENTS[-1]:
            _totals["compilations"] += 1


jax.monitoring.register_event_duration_secs_listener(_listen)


def totals() -> tuple:
    """(seconds spent compiling, XLA compilations) in this process so far."""
    return _totals["seconds"], _totals["compilations"]


class Stopwatch:
    """Times a phase into `timing`: `<phase>_s` gets the wall time less the compile time
    spent inside it, `compile_s` that compile time, `compilations` their count."""

    def __init__(self, timing: dict, phase: str):
        self.timing, self.phase = timing, phase

    def __enter__(self):
        self.t0, (self.c0, self.n0) = time.perf_counter(), totals()
        return self

    def __exit__(self, *exc):
        seconds, count = totals()
        compiling = seconds - self.c0
        t = self.timing
        t[f"{self.phase}_s"] = t.get(f"{self.phase}_s", 0.0) + time.perf_counter() - self.t0 - compiling
        t["compile_s"] = t.get("compile_s", 0.0) + compiling
        t["compilations"] = t.get("compilations", 0) + count - self.n0


def cached(key, build):
    """The program `build()` makes, kept under `key` in this process (None: not kept; the
    `MAX_PROGRAMS` most recently used are kept). The key must hold everything the program depends on: its static
    configuration and the shapes and dtypes of its arguments."""
    if key is None:
        return build()
    if key in _programs:
        _programs.move_to_end(key)
    else:
        _programs[key] = build()
        while len(_programs) > MAX_PROGRAMS:
            _programs.popitem(last=False)
    return _programs[key]


def shapes_of(*trees) -> tuple:
    """A hashable description of the structure, shapes and dtypes of pytrees."""
    out = []
    for tree in trees:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        out.append((str(treedef), tuple((tuple(x.shape), str(x.dtype)) for x in leaves)))
    return tuple(out)


def default_cache_folder() -> str:
    """$XDG_CACHE_HOME/jshear/jax (~/.cache/jshear/jax): the command line's cache."""
    return os.path.join(os.environ.get("XDG_CACHE_HOME")
                        or os.path.join(os.path.expanduser("~"), ".cache"), "jshear", "jax")


def enable_compilation_cache(path: str | os.PathLike | None = None) -> str | None:
    """Turn on jax's persistent compilation cache, so that a new process reuses what an
    earlier one compiled.

    This sets jax's global `jax_compilation_cache_dir` (and, where it is jax's default,
    `jax_persistent_cache_min_compile_time_secs` to 0, so that the many small programs
    of a sweep's setup are kept too), so jshear never calls it on its own: it is the
    user's opt-in, as is the environment variable JSHEAR_COMPILATION_CACHE=<folder>
    (read at import). The `jshear` command line calls it.

    Args:
      path: the cache folder; None: $JSHEAR_COMPILATION_CACHE (the word "off": no
        cache), else `default_cache_folder()`. Where jax already has a cache folder, it stands.

    Returns:
      The folder in use, or None where the default folder could not be made (no cache
      then).

    Raises:
      ValueError: `path` is not a path, or its folder can't be made.
    """
    if cache_folder():  # the user's own setting stands
        return cache_folder()
    if path is None:
        choice = os.environ.get("JSHEAR_COMPILATION_CACHE", "").strip()
        if cache_off(choice):
            return None
        folder = choice or default_cache_folder()
    else:
        try:
            folder = os.fspath(path)
        except TypeError:
            raise ValueError(f"path must be a folder's path (str or os.PathLike) or None, "
                             f"got {path!r}") from None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        if path is not None:  # asked for by name: say why it can't serve
            raise ValueError(f"path={folder!r}: can't make the cache folder ({err})") from None
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    if getattr(jax.config, "jax_persistent_cache_min_compile_time_secs") == 1.0:  # jax's default
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder


def cache_folder() -> str | None:
    """jax's persistent compilation cache folder in this process (None: no cache)."""
    return getattr(jax.config, "jax_compilation_cache_dir") or None


def cache_off(choice: str) -> bool:
    return choice.strip().lower() in ("off", "0", "false", "no")


def cache_from_env() -> str | None:
    """`enable_compilation_cache` where the user set JSHEAR_COMPILATION_CACHE to a folder
    (unset, empty or "off": nothing changes)."""
    choice = os.environ.get("JSHEAR_COMPILATION_CACHE", "")
    if not choice.strip() or cache_off(choice):
        return None
    return enable_compilation_cache(choice)
