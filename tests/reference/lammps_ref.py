"""LAMMPS (PyPI `lammps[mpi]`, GRANULAR package) as a reference for the DEM engine.

`open_lammps()` returns a LAMMPS instance or None if the optional extra is absent. The
PyPI wheel links libmpi from the environment's lib folder, which the dynamic loader does
not search by default, so it is preloaded here.
"""

import ctypes
import os
import sys


def open_lammps(log="none"):
    try:
        lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
        if os.path.exists(lib):
            ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
        import lammps
        lmp = lammps.lammps(cmdargs=["-log", log, "-screen", "none", "-nocite"])
    except Exception:  # noqa: BLE001  (absent or broken optional extra: skip)
        return None
    if not lmp.has_package("GRANULAR"):
        lmp.close()
        return None
    return lmp


def law_commands(law, dt):
    """The pair style, integrator and time step matching a jshear ContactLaw."""
    damp = " limit_damping" if law.limit_damping else ""
    return [
        f"pair_style gran/hooke/history {float(law.kn)!r} {float(law.kt)!r} {float(law.gamma_n)!r} {float(law.gamma_t)!r} "
        f"{float(law.mu)!r} 1{damp}",
        "pair_coeff * *",
        "comm_modify vel yes",
        f"timestep {float(dt)!r}",
    ]
