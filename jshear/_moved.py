"""Module paths kept for one release after their module moved (the package's layout:
docs/design.md): `import jshear.driver` is `jshear.run.driver` itself (the same module
object, so that anything set on it is set on the new one), with a DeprecationWarning.
`import jshear` installs the finder."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

_RUNNER = ("driver", "program", "options", "sweeps", "workers", "stopping", "compilation",
           "devices")
MOVED = {**{f"jshear.{m}": f"jshear.run.{m}" for m in _RUNNER},
         "jshear.commits": "jshear.io.commits", "jshear.contact": "jshear.dem.contact",
         "jshear.formats": "jshear.lammps.formats"}


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """The old paths of MOVED, each loaded as its new module."""

    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec):
        warnings.warn(f"{spec.name} moved to {MOVED[spec.name]}: import it from there (the "
                      "old path goes in the next release)", DeprecationWarning, stacklevel=2)
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module):
        pass  # the new module, already imported


def install():
    """Put the finder on sys.meta_path (once)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.append(_Finder())
