"""LAMMPS (PyPI `lammps[mpi]`, GRANULAR package) as a reference for the DEM engine.

`open_lammps()` is the library's `jshear.lammps.open_lammps`, or None where the optional
extra is absent or broken (its tests then skip; `--require=lammps` makes that a failure).
"""

from jshear.lammps import open_lammps as _open_lammps


def open_lammps(log="none"):
    """A LAMMPS instance (`jshear.lammps.open_lammps`), or None if it can't be opened."""
    try:
        return _open_lammps(log=log)
    except Exception:  # noqa: BLE001  (absent or broken optional extra: skip)
        return None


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
