"""The LAMMPS side of the comparison: a prepared packing as a LAMMPS data file and input
script that reproduce jshear's shear scene (the source study's section 2.1), run
through LAMMPS's Python module (the optional extra `lammps`:
``pip install 'jshear[lammps]'``), and LAMMPS's time series read back as a
`jshear.Result` with jshear's record names (stress, stress_top, stress_bottom,
normal_stress, ekin, ekin_rot, gap, inertial_number, velocity_profile), so that `.mean`,
`.sem` and the plots work on both.

Axes: jshear's (x, z) plane is LAMMPS's 2D (x, y) plane; jshear's z is LAMMPS's y and
jshear's omega is LAMMPS's omega_z. Particles keep jshear's order: bulk grains are atoms
1..n (type 1), then the bottom wall's grains (type 2) and the top wall's (type 3): the
atom types of `jshear.lammps.formats`, whose `read_dump` reads the dumps LAMMPS writes.

The scene in LAMMPS, and why:

* Contacts: ``pair_style gran/hooke/history kn kt gamma_n gamma_t mu 1 limit_damping``
  with jshear's own gamma_n (`DemParams.collision`): jshear chooses gamma_n so that a
  head-on collision of two mean grains has exactly the restitution e *with* the
  attractive end of the contact cut (limit_damping). The textbook formula
  gamma_n = -2 ln(e) omega_0 / sqrt(pi^2 + ln(e)^2) ignores the cut and gives a smaller
  gamma_n (68.8 instead of 81.5 at e = 0.5, k_n = 1e4), i.e. a higher real restitution
  (~7 % more E_kin in steady shear with it, measured). The script writes
  jshear's value.
* The wall-contact effective mass. jshear takes m_eff = m_i for a grain-wall contact:
  the walls are driven at +-v_w whatever the grains do, so in x they are infinitely
  heavy, and in z the top wall recoils as one body of mass M = `wall_mass` (a row of
  ~lx wall grains, M ~ 30 m_i by default), never as the single glued grain it touches.
  m_eff = m_i is that limit (M -> inf); it makes a grain's restitution against a wall
  the same as against an immovable obstacle and independent of the wall grains'
  diameter. This is the convention the paper's scene needs (walls "move with constant
  velocities", held together by the confining stress): the grain-wall damping must not
  depend on the mass LAMMPS happens to give a wall grain (4/3 pi r^3 rho = 1.44 from a
  data file's density, which a hand-made bridge would use). LAMMPS's
  granular pair styles take m_eff = m_i exactly where j is in the group of `fix freeze`
  (only one such fix is allowed), and m_i m_j / (m_i + m_j) otherwise, with m_j the
  *rigid body's* mass where j belongs to a `fix rigid` body. So:
  - the top wall's grains are the `fix freeze` group (m_eff = m_i exactly). freeze
    zeroes their forces after recording the sum; the sum drives the wall:
    ``fix addforce top 0 v_fz 0`` with fz = (f_freeze[2] - P lx) / n_wall puts the
    same force on each of its grains, whose masses are M / n_wall, so that all of them
    accelerate by (F_grains - P lx) / M, jshear's rigid top wall; ``fix move linear
    -v_w 0 NULL`` moves them at -v_w in x and integrates z as nve (velocity Verlet,
    the same half kicks as jshear's `kick_drift` / `force_kick`).
  - the bottom wall's grains have mass 2^66 (HEAVY_MASS): m_i 2^66 / (m_i + 2^66) is
    m_i exactly in float64 (the sum rounds to 2^66, and scaling by a power of two is
    exact); ``fix move linear v_w 0 0`` drives them (it ignores their mass).
  `fix rigid` for the top wall does not fit: the pair style would take m_eff =
  m_i M / (m_i + M) with the body's mass M (whatever the grains' own masses), 2.6 %
  below m_i by default. `fix aveforce` + `fix setforce` on grains of their own mass
  (the bridge's first design) has the same problem with the grain mass.
* Tangential history: a data file can't carry it, so it starts at zero on both sides
  (`jshear.lammps.compare.start_state` zeroes the state's history; LAMMPS starts every
  contact at zero). The forces before the first step are those of the initial
  positions and velocities with zero history, as LAMMPS's setup computes them (its
  setup does not advance the history); jshear's start takes the same
  (`jshear.dem.setup.setup_forces`).
* Integrator: nve/sphere (disc, I = m r^2 / 2) for the bulk, which orders a step as
  jshear does: half kick with the last forces, drift, forces at the new positions with
  the half-step velocities (also in the dashpots, walls included), second half kick.
* Records: `fix ave/time` over each record interval of the per-step values (as jshear's
  window averages); the velocity profile by `fix ave/chunk` over bins that follow the
  top wall, as `jshear.observables.profile_sums` (grains outside go to the end bins).

LAMMPS's `read_data` gives a sphere atom the mass 4/3 pi r^3 rho even in 2D, so the
script sets every mass from a per-atom file (jshear's rho pi r^2).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import tempfile
import time as _time

import jax
import jax.numpy as jnp
import numpy as np

from jshear import _x64
from jshear import io as jio
from jshear import params as jparams
from jshear.dem.config import scene_geometry
from jshear.dem.geometry import positions
from jshear.lammps.formats import BOTTOM, BULK, TOP, read_dump
from jshear.lammps.formats import float_text as _num
from jshear.lammps.packing import Packing, read_packing
from jshear.result import Result

EXTRA_HINT = "pip install 'jshear[lammps]'"
# A bottom-wall grain's mass: m 2^66 / (m + 2^66) == m exactly for any grain mass m.
HEAVY_MASS = 2.0**66
RECORDS = ("stress", "stress_top", "stress_bottom", "normal_stress", "ekin", "ekin_rot",
           "gap", "inertial_number")
FILES = dict(data="packing.data", masses="masses.txt", input="in.shear",
             series="series.txt", profile="profile.txt", dump="frames.dump",
             log="log.lammps")


def open_lammps(log: str = "none", screen: str = "none"):
    """A LAMMPS instance from the `lammps` Python module (with the GRANULAR package).

    Args:
      log, screen: LAMMPS's -log and -screen (a file name, or "none").

    Raises:
      ImportError: the module is not installed (naming the extra), or it has no GRANULAR.
    """
    # The PyPI wheel links libmpi from the environment's lib folder, which the dynamic
    # loader does not search: preload it.
    lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if os.path.exists(lib):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
    try:
        import lammps
    except ImportError as err:
        raise ImportError(f"jshear.lammps needs LAMMPS's Python module with the GRANULAR "
                          f"package, the optional extra 'lammps': {EXTRA_HINT}") from err
    lmp = lammps.lammps(cmdargs=["-log", log, "-screen", screen, "-nocite"])
    if not lmp.has_package("GRANULAR"):
        lmp.close()
        raise ImportError(f"this LAMMPS has no GRANULAR package (gran/hooke/history); the "
                          f"extra 'lammps' installs one that has: {EXTRA_HINT}")
    return lmp


def _particles(packing: Packing, vw: float):
    """Positions `[N, 2]`, velocities `[N, 2]`, omega `[N]`, radius, mass, type of every
    particle (bulk, bottom wall, top wall) as LAMMPS gets them."""
    params, st = packing.params, packing.state
    cfg = params.system()
    n, nw = params.n_grains, params.n_wall
    pos = np.asarray(positions(cfg, jax.tree_util.tree_map(jnp.asarray, st)), float)
    top_vz = 0.0 if params.walls == "fixed" else float(st.top_vz)
    vel = np.concatenate([np.asarray(st.vel, float),
                          np.tile([vw, 0.0], (nw, 1)), np.tile([-vw, top_vz], (nw, 1))])
    omega = np.zeros(n + 2 * nw)
    if np.asarray(st.omega).shape[0]:
        omega[:n] = np.asarray(st.omega, float)
    radius = np.concatenate([np.asarray(st.radius, float), np.full(2 * nw, params.wall_radius)])
    mass = np.concatenate([np.asarray(st.mass, float), np.full(nw, HEAVY_MASS),
                           np.full(nw, params.wall_mass / nw)])
    types = np.concatenate([np.full(n, BULK), np.full(nw, BOTTOM), np.full(nw, TOP)])
    return pos, vel, omega, radius, mass, types


@_x64.scoped
def write_data(path, packing: Packing, vw: float):
    """The packing as a LAMMPS data file (atom_style sphere, 2D, walls as atom types 2
    and 3), velocities included (walls at +-vw). Masses in it are approximate (LAMMPS
    takes 4/3 pi r^3 density); the script sets them exactly (`write_masses`)."""
    params = packing.params
    pos, vel, omega, radius, mass, types = _particles(packing, vw)
    _, _, box_z = scene_geometry(params.scene())
    lines = [f"jshear packing (seed {packing.seed}): n = {params.n_grains} bulk grains, "
             f"{params.n_wall} grains per wall; jshear's z is y", "",
             f"{len(types)} atoms", "3 atom types", "",
             f"0.0 {_num(params.lx)} xlo xhi", f"0.0 {_num(box_z)} ylo yhi",
             "-0.5 0.5 zlo zhi", "", "Atoms # sphere", ""]
    density = mass / (4.0 / 3.0 * math.pi * radius**3)
    for i in range(len(types)):
        lines.append(f"{i + 1} {types[i]} {_num(2 * radius[i])} {_num(density[i])} "
                     f"{_num(pos[i, 0])} {_num(pos[i, 1])} 0.0")
    lines += ["", "Velocities", ""]
    for i in range(len(types)):
        lines.append(f"{i + 1} {_num(vel[i, 0])} {_num(vel[i, 1])} 0.0 0.0 0.0 "
                     f"{_num(omega[i])}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


@_x64.scoped
def write_masses(path, packing: Packing):
    """Every particle's mass as a LAMMPS atomfile (`variable mass atomfile`): bulk rho pi
    r^2, bottom wall HEAVY_MASS, top wall wall_mass / n_wall."""
    mass = _particles(packing, 0.0)[4]
    with open(path, "w") as f:
        f.write(f"# jshear masses\n{len(mass)}\n")
        f.write("".join(f"{i + 1} {_num(m)}\n" for i, m in enumerate(mass)))


def input_script(packing: Packing, vw: float, duration: float, *,
                 sample_every: float | None = None, dump_every: int | None = None) -> str:
    """The LAMMPS input script of the scene (see the module docstring), reading
    `packing.data` and `masses.txt` and writing `series.txt`, `profile.txt` (and
    `frames.dump` every `dump_every` steps) in the folder it runs in."""
    p = packing.params
    law = p.law()
    n_sub, n_rec = p.record_counts(duration, sample_every)
    n_bins = p.profile_bins()[0]
    rw, nw = p.wall_radius, p.n_wall
    z_bottom = p.system().z_bottom
    z_lo = z_bottom + rw
    load = p.pressure * p.lx
    stress_scale = p.lx * p.pressure
    damping = " limit_damping" if p.limit_damping else ""
    fixed = p.walls == "fixed"
    top_z_move = "0" if fixed else "NULL"
    inertial = 2.0 / math.sqrt(p.pressure / p.density) * vw
    lines = [
        f"# jshear plane shear scene (paper section 2.1), written by jshear.lammps",
        f"# seed {packing.seed}, v_w = {vw}, {n_rec} records of {n_sub} steps; jshear's z is y",
        "units           lj",
        "dimension       2",
        "atom_style      sphere",
        "boundary        p f p",
        "atom_modify     map array",
        "comm_modify     vel yes",
        f"read_data       {FILES['data']}",
        f"variable        mass atomfile {FILES['masses']}",
        "set             group all mass v_mass",
        f"group           bulk type {BULK}",
        f"group           bottom type {BOTTOM}",
        f"group           top type {TOP}",
        f"neighbor        {_num(p.skin)} bin",
        "neigh_modify    delay 0 every 1 check yes exclude type 2 2 exclude type 3 3 "
        "exclude type 2 3",
        f"pair_style      gran/hooke/history {_num(law.kn)} {_num(law.kt)} "
        f"{_num(law.gamma_n)} {_num(law.gamma_t)} {_num(law.mu)} 1{damping}",
        "pair_coeff      * *",
        f"timestep        {_num(p.dt)}",
        "# bulk: velocity Verlet for discs (I = m r^2 / 2)",
        "fix             bulk_nve bulk nve/sphere disc",
        "# bottom wall: driven at +v_w (its grains' mass 2^66: m_eff = m_i exactly)",
        f"fix             bottom_move bottom move linear {_num(vw)} 0 0",
        "# top wall: the freeze group (m_eff = m_i); the grains' force on it plus the load",
        "# -P lx, shared by its grains (mass wall_mass / n_wall each): one rigid body in y",
        "fix             top_freeze top freeze",
    ]
    if not fixed:
        lines += [
            f"variable        top_fy equal (f_top_freeze[2]-{_num(load)})/{nw}",
            "fix             top_load top addforce 0.0 v_top_fy 0.0",
        ]
    lines += [
        f"fix             top_move top move linear {_num(-vw)} {top_z_move} 0",
        "fix             plane all enforce2d",
        "# records: averages over each interval of the per-step values",
        "compute         bottom_f bottom reduce sum fx fy",
        f"variable        stress_top equal f_top_freeze[1]/{_num(stress_scale)}",
        f"variable        stress_bottom equal -c_bottom_f[1]/{_num(stress_scale)}",
        "variable        stress equal 0.5*(v_stress_top+v_stress_bottom)",
        f"variable        normal_stress equal 0.5*(f_top_freeze[2]-c_bottom_f[2])/{_num(p.lx)}",
        "compute         ke_atom bulk ke/atom",
        "compute         ekin bulk reduce sum c_ke_atom",
        "compute         spin bulk property/atom omegaz",
        "variable        erot_atom atom 0.25*mass*radius*radius*c_spin*c_spin",
        "compute         ekin_rot bulk reduce sum v_erot_atom",
        f"variable        gap equal bound(top,ymin)-{_num(z_bottom)}",
        f"variable        inertial_number equal {_num(inertial)}/v_gap",
        f"fix             series all ave/time 1 {n_sub} {n_sub} v_stress v_stress_top "
        f"v_stress_bottom v_normal_stress c_ekin c_ekin_rot v_gap v_inertial_number "
        f"file {FILES['series']} format ' %.17g'",
        "# velocity profile: bins between the walls' inner surfaces, following the top wall",
        f"variable        bin_raw atom floor((y-{_num(z_lo)})/(bound(top,ymin)-{_num(rw)}"
        f"-{_num(z_lo)})*{n_bins})",
        f"variable        bin atom 1+v_bin_raw*(v_bin_raw>=0)*(v_bin_raw<={n_bins - 1})"
        f"+{n_bins - 1}*(v_bin_raw>{n_bins - 1})",
        f"compute         bins bulk chunk/atom v_bin nchunk once limit {n_bins} exact "
        "ids every compress no",
        f"fix             profile bulk ave/chunk 1 {n_sub} {n_sub} bins vx norm all "
        f"file {FILES['profile']} format ' %.17g'",
    ]
    if dump_every:
        lines += [
            f"dump            frames all custom {int(dump_every)} {FILES['dump']} id type "
            "x y z radius vx vy vz omegaz",
            "dump_modify     frames sort id format float %.17g time yes",
        ]
    lines += ["thermo_style    custom step time", "thermo          0",
              f"run             {n_sub * n_rec}"]
    return "\n".join(lines) + "\n"


@_x64.scoped
def write_inputs(folder, packing: Packing, vw: float, duration: float, *,
                 sample_every: float | None = None, dump_every: int | None = None) -> str:
    """The data file, masses and input script of the scene in `folder` (created);
    returns the script's path. Run it there: ``lmp -in in.shear``."""
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    write_data(os.path.join(folder, FILES["data"]), packing, vw)
    write_masses(os.path.join(folder, FILES["masses"]), packing)
    script = os.path.join(folder, FILES["input"])
    with open(script, "w") as f:
        f.write(input_script(packing, vw, duration, sample_every=sample_every,
                             dump_every=dump_every))
    return script


@contextlib.contextmanager
def _cwd(folder):
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(old)


@_x64.scoped
def run(packing: Packing, vw: float, duration: float, *, folder=None,
        sample_every: float | None = None, n_blocks: int = 10,
        dump_every: int | None = None) -> Result:
    """Shear a packing in LAMMPS (`write_inputs`, then the script through the `lammps`
    module) and read the records back (`read_output`).

    Args:
      packing: `Packing` (`read_packing`, or a DemState with its DemParams).
      vw: wall speed (bottom +vw, top -vw). duration: shear time recorded.
      folder: where the files go (default: a temporary folder, removed afterwards
        unless given).
      sample_every: record interval (default the packing's params.sample_every).
      n_blocks: time blocks of the Result's errors.
      dump_every: also dump every this many steps (`Result.frames`, `read_dump`).

    Returns:
      Result (model "dem", one vw, one seed), with timing["total_s"] LAMMPS's wall time.
    """
    tmp = tempfile.TemporaryDirectory(prefix="jshear-lammps-") if folder is None else None
    folder = tmp.name if tmp is not None else os.fspath(folder)
    try:
        write_inputs(folder, packing, vw, duration, sample_every=sample_every,
                     dump_every=dump_every)
        t0 = _time.perf_counter()
        with _cwd(folder):
            lmp = open_lammps(log=FILES["log"])
            try:
                lmp.file(FILES["input"])
            finally:
                lmp.close()
        wall = _time.perf_counter() - t0
        return read_output(folder, packing, vw, duration, sample_every=sample_every,
                           n_blocks=n_blocks, wall_s=wall)
    finally:
        if tmp is not None:
            tmp.cleanup()


@_x64.scoped
def sweep(path, vw, duration: float, *, seeds=None, folder=None, n_blocks: int = 10,
          sample_every: float | None = None, **overrides) -> Result:
    """The packings of a sweep file sheared in LAMMPS at every vw, one run each
    (`run`), stacked into one Result `[P, S, ...]` as `jshear.sweep(..., packings=path)`
    labels it.

    Args:
      path: a DEM sweep file with /packings. vw: wall speeds. seeds: which (default all
        the file holds). folder: keep each run's files in folder/vw<i>_seed<s>.
      overrides: DemParams fields (see `read_packing`).
    """
    vws = np.atleast_1d(np.asarray(vw, float))
    if seeds is None:
        seeds = jio.read_packings(path)[1]
    packs = [read_packing(path, int(s), **overrides) for s in seeds]
    runs = [[run(pk, float(v), duration, n_blocks=n_blocks, sample_every=sample_every,
                 folder=None if folder is None
                 else os.path.join(os.fspath(folder), f"vw{i}_seed{pk.seed}"))
             for pk in packs] for i, v in enumerate(vws)]
    return stack(runs)


def stack(runs) -> Result:
    """Results of single members `runs[p][s]` (same durations) as one Result."""
    first = runs[0][0]

    def grid(get):
        return np.concatenate([np.concatenate([get(r) for r in row], axis=1) for row in runs])
    data = {k: (v if k == "time" else grid(lambda r: r.data[k])) for k, v in first.data.items()}
    blocks = {k: grid(lambda r: r.blocks[k]) for k in first.blocks}
    params = dict(first.params, vw=[float(row[0].param_values[0]) for row in runs],
                  seeds=[int(r.seeds[0]) for r in runs[0]])
    return Result(model=first.model, param_name=first.param_name,
                  param_values=params["vw"], seeds=params["seeds"], params=params,
                  data=data, blocks=blocks, block_count=first.block_count,
                  block_start=first.block_start,
                  timing={"total_s": float(sum(r.timing["total_s"] for row in runs
                                               for r in row))},
                  complete=True, chunks_done=1, time_per_record=first.time_per_record,
                  n_recorded=first.n_recorded, phases=first.phases)


# -- reading LAMMPS's output ------------------------------------------------------------

def _read_profile(path, n_bins: int) -> np.ndarray:
    """`[T, n_bins]` of a fix ave/chunk file (rows: chunk, count, value)."""
    rows = []
    with open(path) as f:
        lines = [ln for ln in f if ln.strip() and not ln.startswith("#")]
    i = 0
    while i < len(lines):
        n = int(lines[i].split()[1])
        block = np.array([ln.split() for ln in lines[i + 1:i + 1 + n]], float)
        values = np.zeros(n_bins)
        values[block[:, 0].astype(int) - 1] = block[:, 2]
        rows.append(values)
        i += 1 + n
    return np.array(rows)


def read_output(folder, packing: Packing, vw: float, duration: float, *,
                sample_every: float | None = None, n_blocks: int = 10,
                wall_s: float = float("nan")) -> Result:
    """The records of a LAMMPS run of `write_inputs`'s script in `folder` as a Result
    with jshear's names, series and block sums (as a one-vw, one-seed DEM sweep)."""
    folder = os.fspath(folder)
    p = packing.params
    n_sub, n_rec = p.record_counts(duration, sample_every)
    n_bins = p.profile_bins()[0]
    table = np.loadtxt(os.path.join(folder, FILES["series"]), comments="#", ndmin=2)
    if table.shape[0] < n_rec:
        raise ValueError(f"{folder}: LAMMPS wrote {table.shape[0]} of {n_rec} records (see "
                         f"{FILES['log']} there)")
    series = {name: table[:n_rec, 1 + k] for k, name in enumerate(RECORDS)}
    series["velocity_profile"] = _read_profile(os.path.join(folder, FILES["profile"]),
                                               n_bins)[:n_rec]
    n_blocks = max(1, min(int(n_blocks), n_rec))
    edges = (np.arange(n_blocks + 1) * n_rec) // n_blocks
    tpr = n_sub * p.dt
    data = {"time": np.arange(1, n_rec + 1) * tpr}
    blocks = {}
    for name, values in series.items():
        data[name] = values[None, None]
        blocks[name] = np.add.reduceat(values, edges[:-1], axis=0)[None, None]
    names = list(series)
    config = dict(jparams.stored(p), **p.derived(), duration=n_rec * tpr,
                  sample_every=tpr, steps_per_record=n_sub, n_blocks=n_blocks,
                  chunk_blocks=n_blocks, seed=packing.seed, observables=names,
                  records=names, series=names, weights={}, source="lammps",
                  vw=[float(vw)], seeds=[packing.seed])
    frames = {}
    dump = os.path.join(folder, FILES["dump"])
    if os.path.exists(dump):
        fr = read_dump(dump)
        frames = {k: (fr[k] if k == "time" else fr[k][None, None])
                  for k in ("time", "pos", "radius", "vel", "omega")}
    return Result(model="dem", param_name="vw", param_values=[float(vw)],
                  seeds=[packing.seed if packing.seed is not None else 0], params=config,
                  data=data, blocks=blocks, block_count=np.diff(edges),
                  block_start=edges[:-1] * tpr, timing={"total_s": wall_s, "shear_s": wall_s},
                  complete=True, chunks_done=1, time_per_record=tpr, n_recorded=n_rec,
                  frames=frames, phases=("prepare", "warmup", "shear"))
