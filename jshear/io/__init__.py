"""The sweep file: its HDF5 layout, written as the sweep goes, read back by `load`.

Everything that reads or writes the layout is in this package: `jshear.io.layout` (the
names and shapes), `jshear.io.store` (a running sweep's file), `jshear.io.read`
(`load`), `jshear.io.merging` (parts into one file), `jshear.io.extension` (a finished
sweep gone on to a longer run), `jshear.io.legacy` (formats 1 and 2) and
`jshear.io.lock` (one writer per file). The package exports `load`, `merge` and
`SweepLocked` (also `jshear.load`, `jshear.merge`, `jshear.SweepLocked`), `is_sweep_file`,
`FilePath` (a path, as `open` takes it), and `FORMAT_VERSION` (the format written) and
`READABLE_VERSIONS` (the formats read); the rest is in the submodules.

Layout of a sweep file (arrays indexed [parameter, seed, ...])::

    /                      attrs: format, format_version, jshear_version, model,
                           param_name, identity (JSON of everything that defines the
                           results), complete, chunks_done, warmup_chunks_done,
                           every model parameter as its own attribute, and, for a
                           sweep extended from a finished one, extensions (JSON list,
                           one entry per extension, oldest first)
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
laid out above; it has no `commits` attribute and no folder. The process that writes a
sweep file holds the lock of `<file>.lock` beside it (removed when it is done); a
second writer is refused with `SweepLocked`.

Format versions: 3 writes a running sweep as commits (above), never in place; 2 stored
the leaves of a saved state (checkpoint, packings) by key path
(`jshear.run.program.leaf_names`: "pos", "xi", ...; group attr `leaves`), and 1 by leaf
index ("0", "1", ...; group attr `n_leaves`), both written in place. All three are read,
and an unfinished file of format 1 or 2 is taken over as commits when it is resumed; a
file of a newer format is refused with its version.
"""

import importlib
import warnings

from jshear.io.layout import FORMAT_VERSION, READABLE_VERSIONS, FilePath
from jshear.io.lock import SweepLocked
from jshear.io.merging import merge
from jshear.io.read import is_sweep_file, load

# Not part of the interface: jshear's own modules, tests and benchmarks still reach these
# through the package; new code imports them from their submodule.
from jshear.io.layout import listing as _listing  # noqa: F401
from jshear.io.layout import record_bytes  # noqa: F401
from jshear.io.read import as_result, holds_finished, read_packings  # noqa: F401
from jshear.io.store import SweepStore, check_out  # noqa: F401

__all__ = ["FORMAT_VERSION", "READABLE_VERSIONS", "FilePath", "SweepLocked",
           "is_sweep_file", "load", "merge"]

# Names this package exported before; still importable from it, with a warning, for
# one release.
_MOVED = {"FORMAT": "layout", "COMMITS_ATTR": "layout", "COMMITS_SUFFIX": "layout",
          "COUNTS": "layout", "read_leaves": "layout", "NEW_CHECKPOINT": "legacy",
          "read_result": "read"}


def __getattr__(name):
    if name in _MOVED:
        module = f"jshear.io.{_MOVED[name]}"
        warnings.warn(f"jshear.io.{name} is deprecated; import it from {module}",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module 'jshear.io' has no attribute {name!r}")
