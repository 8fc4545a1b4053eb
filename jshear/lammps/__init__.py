"""LAMMPS interop: a prepared packing sheared in LAMMPS and in jshear from the same start.

A prepared packing (a sweep file's /packings, any seed; or a `DemState`) becomes a LAMMPS
data file and an input script that reproduce jshear's shear scene; `run` runs them
through LAMMPS's Python module (the optional extra `lammps`:
``pip install 'jshear[lammps]'``) and reads LAMMPS's records back as a `jshear.Result`
with jshear's record names, so that `.mean`, `.sem` and the plots work on both.

One module per job:

* `packing`: `Packing` and `read_packing` (a prepared packing from a sweep file), what
  both sides start from;
* `scene`: the LAMMPS side: `open_lammps`, the scene's files (`write_data`,
  `write_masses`, `input_script`, `write_inputs`; the module docstring says what the
  scene is in LAMMPS, and why), `run`, `sweep`, and LAMMPS's output read back
  (`read_output`, `stack`);
* `compare`: jshear's side: `start_state` (LAMMPS's start) and `jshear_trajectory`.

Frames as LAMMPS dumps and extended XYZ need no LAMMPS: they are `jshear.lammps.formats`
(`frames_of`, `write_dump`, `write_xyz`, `read_dump`), re-exported here.

Every function here that runs jax code does so in float64 within its own call
(`jshear._x64`), whatever the caller's jax settings.
"""

from jshear.lammps.formats import BOTTOM, BULK, TOP, frames_of, read_dump, write_dump, write_xyz
from jshear.lammps.compare import jshear_trajectory, start_state
from jshear.lammps.packing import Packing, read_packing
from jshear.lammps.scene import (EXTRA_HINT, FILES, HEAVY_MASS, RECORDS, input_script,
                                 open_lammps, read_output, run, stack, sweep, write_data,
                                 write_inputs, write_masses)

__all__ = ["Packing", "read_packing", "start_state", "jshear_trajectory", "open_lammps",
           "write_data", "write_masses", "input_script", "write_inputs", "run", "sweep",
           "stack", "read_output", "frames_of", "write_dump", "write_xyz", "read_dump",
           "EXTRA_HINT", "FILES", "HEAVY_MASS", "RECORDS", "BULK", "BOTTOM", "TOP"]
