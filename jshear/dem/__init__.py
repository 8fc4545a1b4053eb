"""2D DEM plane shear between rough walls (the scene of the source study's section 2).

Bulk discs (diameters uniform in [1 - p, 1 + p], p = `polydispersity`) between two rough
walls made of one row of glued grains of diameter `wall_grain_diameter` at random x,
periodic in x (length `lx`). The bottom wall moves at +v_w in x and is fixed in z; the
top wall moves at -v_w in x and is one rigid body in z under the grains' force and the
external load -pressure * lx. Contacts (grain-grain and grain-wall grain) follow
`jshear.dem.contact` (LAMMPS gran/hooke/history with limit_damping). Velocity Verlet as
LAMMPS's nve/sphere (discs: I = m r^2 / 2).

One module per concept:

* `config`: `DemParams` (the parameters, validated in one place) and the static
  `SystemConfig`, `SceneConfig`, `ProfileConfig` derived from them;
* `state`: `DemState` (one system) and `DemCarry` (state and contacts of a batch);
* `geometry`: the periodic box, minimum image, wrap, particle positions;
* `pairs`: neighbour rows, the pair list, history remap, capacity growth;
* `step`: kick, drift, the contact step, status, `batched_steps`;
* `kernel`: the compiled contact step (C++ through XLA's FFI, CPU) and the choice of path;
* `compiled_rebuild`: the neighbour-list rebuild as compiled C++ (csrc/dem_rebuild.cc),
  where the contact step takes the kernel;
* `compiled_steps`: a sweep's steps between two rebuilds as one compiled call
  (csrc/dem_steps.cc);
* `scene`: deposition, walls, compression and relaxation;
* `records`: what a record interval measures (window averages, profile, bands), frames;
* `packings`: prepared packings and saved states read back;
* `model`: the sweep model (`build`, `program`, `MODEL`);
* `setup`: the forces before the first step, as LAMMPS's setup computes them;
* `free`: free grains (no walls), for collision tests and LAMMPS checks;
* `system`: `system(cfg)`, the functions of one system with the config bound.

The compiled code is one shared object, `_contact_kernel*.so` (csrc/, built by setup.py),
holding the three handlers.
"""

# The public names, each imported from its module when first asked for (PEP 562), so
# that `jshear.dem.config` (DemParams) imports without the engine: a sweep checks its
# parameters before jax-md and the steps are imported.
_HOMES = {
    "config": ("DemParams", "ProfileConfig", "SceneConfig", "SystemConfig", "carries_friction",
               "grain_area", "n_wall_grains"),
    "free": ("free_grains",),
    "model": ("MODEL", "build", "program"),
    "pairs": ("Lists", "attach_list", "pair_capacity", "regrow"),
    "records": ("OBSERVABLES", "STEP_RECORDS"),
    "setup": ("setup_forces",),
    "state": ("DemCarry", "DemState"),
    "system": ("System", "system"),
}
_HOME_OF = {name: module for module, names in _HOMES.items() for name in names}

__all__ = ["DemParams", "SystemConfig", "SceneConfig", "ProfileConfig", "DemState", "DemCarry",
           "Lists", "System", "system", "program", "build", "MODEL", "free_grains",
           "attach_list", "regrow", "pair_capacity", "setup_forces", "carries_friction", "grain_area",
           "n_wall_grains", "OBSERVABLES", "STEP_RECORDS"]


def __getattr__(name):
    if name in _HOME_OF:
        import importlib
        value = getattr(importlib.import_module(f"jshear.dem.{_HOME_OF[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jshear.dem' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
