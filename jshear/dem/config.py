"""The DEM's parameters (`DemParams`, validated in one place) and the static
configuration derived from them: `SystemConfig` (one system's shapes and contact law),
`SceneConfig` (the scene and its preparation), `ProfileConfig` (velocity profile, bands).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from typing import NamedTuple

import numpy as np

from jshear._checks import check_bool, check_choice, check_dtype, check_float, check_int
from jshear.dem.contact import ContactLaw, collision
from jshear.dem.kernel import CONTACT_KERNELS
from jshear.params import normalise, param

WALLS = ("pressure", "fixed")
# Packing fraction of a relaxed sheared packing: the estimate of a packing's height
# (`packed_height`), for the profile's bin count and the check that it is high enough.
PACKED_FRACTION = 0.82
# The least estimated height of a packing (in d) that DemParams accepts.
MIN_LAYERS = 4
# An overlap above this (in d) is flagged as EXCESS_OVERLAP (a blow-up, or dt too large).
MAX_OVERLAP = 0.2
# Defaults shared by DemParams and SystemConfig (one value each).
PRESSURE = 1.0
POLYDISPERSITY = 0.2
WALL_GRAIN_DIAMETER = 1.4
SKIN = 0.3
# The near list's margin (jshear.dem.compiled_steps), by `python benchmarks/dem.py
# --margins` (benchmarks/RESULTS.md, "The near list's margin").
NEAR_MARGIN = 0.04
MAX_NEIGHBORS = 8


def bottom_wall_z(wall_radius: float) -> float:
    """z of the bottom wall grains' centre line in the scene's box: 2 + 2 r_w."""
    return 2.0 + 2 * wall_radius


def max_grain_radius(polydispersity: float) -> float:
    """The largest bulk grain radius, (1 + p) / 2."""
    return 0.5 * (1 + polydispersity)


class SystemConfig(NamedTuple):
    """Static configuration of a system (everything that fixes shapes or the law).

    The defaults are those of `DemParams().system()`, except wall_mass (DemParams
    derives it from lx and the density: the mass of the top wall's grains).

    Attributes:
      n_grains: bulk grains n. n_wall: grains per wall (0: no walls, free grains).
      lx: periodic length in x. box_z: height of the (z-periodic, never reached) box.
      law: ContactLaw. dt: time step. pressure: load on the top wall (per length).
      wall_mass: mass of the top wall. wall_radius: radius of the wall grains.
      z_bottom: z of the bottom wall grains' centres (`bottom_wall_z`).
      skin: neighbour-list skin; rebuild when any particle moved more than skin/2.
      max_neighbors: neighbour slots per grain. max_overlap: an overlap above this
        distance (in d, not a fraction of a radius) is flagged EXCESS_OVERLAP.
      max_radius: the largest bulk grain radius (for the neighbour cutoff).
      dtype: float dtype.
      friction: carry tangential history and rotation; None: only where mu > 0 (with
        mu = 0 the state has xi `[0, P]` and omega, torque, inertia `[0]`).
      fixed_top: the top wall does not move in z (volume-controlled shear): no wall
        dynamics are integrated.
      contact_kernel: the contact step's path, "auto", "compiled" or "jax"
        (`jshear.dem.kernel`).
      compiled_rebuild, compiled_steps: where the contact step is compiled, whether the
        neighbour-list rebuild (`jshear.dem.compiled_rebuild`) and the steps between
        rebuilds (`jshear.dem.compiled_steps`) are too (default True; False, for
        comparisons in tests and benchmarks, keeps the JAX rebuild or XLA's steps:
        `jshear.dem.program(_compiled_rebuild=False, _compiled_steps=False)`). Static,
        so every compiled program is keyed on them.
      near_margin: the compiled steps' near list (`jshear.dem.compiled_steps`): pairs of
        the neighbour list within r_i + r_j + near_margin, refreshed before any
        particle can have moved near_margin / 2; 0 tests every listed pair each step.
        The results don't depend on it (private: `jshear.dem.program(_near_margin=)`).
    """

    n_grains: int
    n_wall: int
    lx: float
    box_z: float
    law: ContactLaw
    dt: float
    pressure: float = PRESSURE
    wall_mass: float = 1.0
    wall_radius: float = WALL_GRAIN_DIAMETER / 2
    z_bottom: float = bottom_wall_z(WALL_GRAIN_DIAMETER / 2)
    skin: float = SKIN
    max_neighbors: int = MAX_NEIGHBORS
    max_overlap: float = MAX_OVERLAP
    max_radius: float = max_grain_radius(POLYDISPERSITY)
    dtype: str = "float64"
    friction: bool | None = None
    fixed_top: bool = False
    contact_kernel: str = "auto"
    compiled_rebuild: bool = True
    compiled_steps: bool = True
    near_margin: float = NEAR_MARGIN


class SceneConfig(NamedTuple):
    """Static parameters of the scene and its preparation (see `DemParams`)."""

    n_grains: int
    lx: float
    polydispersity: float
    wall_grain_diameter: float
    wall_spacing: float
    pressure: float
    density: float
    packing_start: float
    prep_drag: float
    relax_ekin: float
    relax_time_max: float
    relax_check_every: int


class ProfileConfig(NamedTuple):
    """Static configuration of the binned velocity profile and the shear-band count.

    Attributes:
      n_bins: z bins between the walls' inner surfaces (the bins follow the top wall).
      span_bins: bins over which the local strain rate is taken (band_span / bin width).
      cap: gamma_m is limited to cap * gamma_a. plastic_drop: a record window counts for
        n_sb when its wall stress falls by more than this (`observables.window_drop`).
    """

    n_bins: int
    span_bins: int
    cap: float
    plastic_drop: float


def carries_friction(cfg: SystemConfig) -> bool:
    """Whether a system carries tangential history and rotation: not for mu = 0, where
    the tangential force is exactly zero (unless cfg.friction forces it)."""
    return cfg.law.mu > 0 if cfg.friction is None else bool(cfg.friction)


# Mean spacing of the wall grains (d): spacings uniform in [2/3, 4/3] of it, [0.7, 1.4] d.
WALL_SPACING = 1.05


def n_wall_grains(lx: float, spacing: float = WALL_SPACING) -> int:
    """Grains per wall at a mean spacing (d), at least 3."""
    return max(3, int(round(lx / spacing)))


def max_wall_spacing(wall_grain_diameter: float, polydispersity: float) -> float:
    """The largest mean wall spacing whose widest gap (4/3 of the mean spacing, less a
    wall grain's diameter) stays below the smallest bulk grain's diameter."""
    return 0.75 * (wall_grain_diameter + 1 - polydispersity)


def grain_area(n_grains: int, polydispersity: float) -> float:
    """Total area of n discs with diameters uniform in [1 - p, 1 + p]: n pi E[d^2] / 4."""
    return n_grains * math.pi / 4 * (1 + polydispersity**2 / 3)


def packed_height(n_grains: int, polydispersity: float, lx: float) -> float:
    """Estimated height (d) of a relaxed sheared packing: its grains' area over
    lx PACKED_FRACTION."""
    return grain_area(n_grains, polydispersity) / (lx * PACKED_FRACTION)


def scene_geometry(sc: SceneConfig):
    """Heights of the deposition strip, the bottom wall's centre line and the box."""
    area = grain_area(sc.n_grains, sc.polydispersity)
    rw = sc.wall_grain_diameter / 2
    h0 = area / (sc.lx * sc.packing_start) + 2 * rw
    z_bottom = bottom_wall_z(rw)
    box_z = z_bottom + h0 + 2.0 + 4 * rw
    return h0, z_bottom, box_z


@dataclasses.dataclass(frozen=True)
class DemParams:
    """Parameters of the DEM shear scene, validated on construction (each error names
    the parameter and its allowed range). Derived defaults are resolved here: `dt`
    (None: t_c / 50), `wall_mass` (None: the top wall's grains' mass) and `sample_every`
    (rounded to whole steps).

    Attributes:
      n_grains: bulk grains.
      lx: periodic length (>= 3 cutoffs).
      duration: shear time recorded.
      sample_every: record interval (rounded to whole steps); records are averages over
        the interval, as LAMMPS fix ave/time.
      polydispersity: diameters uniform in [1 - p, 1 + p].
      wall_grain_diameter: diameter of the wall grains (1.4).
      wall_spacing: mean x spacing of a wall's grains (d, default 1.05): each wall has
        round(lx / wall_spacing) grains at random x, spacings uniform in [2/3, 4/3] of
        it, rescaled to fill lx. The walls' roughness: at most
        3/4 (wall_grain_diameter + 1 - polydispersity), so that no bulk grain fits
        through a gap.
      pressure: confining stress P on the top wall.
      density: rho (mass per area).
      mu: the Coulomb friction coefficient.
      kn: the normal stiffness.
      restitution: e_n of a mean pair (gamma_n is set so that a head-on collision of two
        mean grains has exactly this restitution with limit_damping;
        `jshear.dem.contact.collision`).
      kt_ratio: k_t / k_n (2/7).
      gamma_t_ratio: gamma_t / gamma_n (LAMMPS's 0.5).
      limit_damping: no attractive normal force (as LAMMPS `limit_damping`).
      wall_mass: mass of the top wall; None: the mass of its grains (rho pi r_w^2 each).
      dt: time step; None: t_c / 50 (t_c the collision time of a mean pair). Must be
        <= t_c / 5.
      skin: neighbour-list skin.
      max_neighbors: contact-candidate slots per grain (pairs closer than
        r_i + r_j + skin; a sheared dense packing has 5-6, at most 7 or 8), grown by
        1.5x on overflow.
      dtype: "float64" (default) or "float32".
      profile_bin: nominal z bin width of the velocity profile (d). The bins divide the
        space between the walls' inner surfaces (wall-grain centre lines +- r_wall) into
        n_bins = round(estimated height / profile_bin) equal parts and follow the top
        wall; `Result.profile_z()` gives their centres from the measured gap.
      band_span: the z distance (d) of the velocity difference that defines the local
        strain rate (5 d in the paper).
      band_cap: gamma_m is limited to band_cap gamma_a.
      plastic_drop: a record window has a plastic event when its wall stress falls by
        more than this (sigma_xz / P): the mean over the window's second half is below
        the mean over its first half by more than plastic_drop (half-window means, so
        that single collisions with the wall don't count). Only those windows count for
        n_sb. 0 (default): any fall; a large negative value (e.g. -1e30): every window.
      frames: save a frame of every member (grain positions, radii, velocities, spins;
        wall grains after the bulk) at the start of shear and after every chunk.
      packing_start: packing fraction of the deposition.
      prep_drag: viscous drag (1/time) during preparation only (its default chosen by
        measurement: docs/performance-work.md).
      relax_ekin: kinetic energy per grain (P d^2) under which a packing counts as
        relaxed.
      relax_time_max: give up relaxing after this time (a warning names the members).
      walls: "pressure" (the top wall is a rigid body under the load, the paper's
        scene) or "fixed" (volume-controlled shear: after the preparation at the
        pressure, the top wall keeps its height; normal_stress is then measured).
      friction: carry tangential history and rotation; None: where mu > 0 (mu = 0 needs
        neither: its tangential force is exactly zero). True with mu = 0 runs the full
        frictional code path (the same trajectory; for benchmarks).
      packings: path of an earlier DEM sweep file whose prepared packings to shear
        instead of preparing new ones; its packing parameters (`packing=True` fields)
        and base seed must equal these (dt, dtype and skin may differ), and it must hold
        every seed asked for.
      contact_kernel: the contact step's path: "compiled" (the C++ kernel through XLA's
        FFI, CPU only; a sweep raises a ValueError saying why where it is unavailable:
        the parameters themselves are valid on any machine, so a file's are read back
        anywhere), "jax" (the pure-JAX step: the reference, the GPU path) or "auto"
        (default: compiled on a CPU where the kernel is built, JAX otherwise, with one
        warning where a CPU run falls back). Both agree to rounding; derivatives are the
        pure-JAX step's.
    """

    n_grains: int = param(200, "bulk grains", packing=True)
    lx: float = param(10.0, "periodic length in x (d)", packing=True)
    duration: float = param(20.0, "shear time recorded")
    sample_every: float = param(0.1, "record interval (rounded to whole steps)")
    polydispersity: float = param(POLYDISPERSITY, "diameters uniform in [1 - p, 1 + p]",
                                  packing=True)
    wall_grain_diameter: float = param(WALL_GRAIN_DIAMETER, "diameter of the wall grains",
                                       packing=True)
    wall_spacing: float = param(WALL_SPACING, "mean x spacing of the wall grains (d)",
                                packing=True)
    pressure: float = param(PRESSURE, "confining stress on the top wall", packing=True)
    density: float = param(1.0, "grain density (mass per area)", packing=True)
    mu: float = param(0.3, "Coulomb friction coefficient", packing=True)
    kn: float = param(1e4, "normal stiffness", packing=True)
    restitution: float = param(0.5, "normal restitution of a mean pair", packing=True)
    kt_ratio: float = param(2.0 / 7.0, "k_t / k_n", stored=False, packing=True)
    gamma_t_ratio: float = param(0.5, "gamma_t / gamma_n", stored=False, packing=True)
    limit_damping: bool = param(True, "no attractive normal force", packing=True)
    wall_mass: float | None = param(None, "top wall mass (default: its grains' mass)",
                                    kind="optional float", packing=True)
    dt: float | None = param(None, "time step (default t_c / 50)", kind="optional float")
    skin: float = param(SKIN, "neighbour-list skin")
    max_neighbors: int = param(MAX_NEIGHBORS, "contact-candidate slots per grain (grown on "
                                              "overflow)")
    dtype: str = param("float64", "float dtype", choices=("float64", "float32"))
    profile_bin: float = param(1.0, "nominal velocity-profile bin width (d)")
    band_span: float = param(5.0, "z span of the local strain rate (d)")
    band_cap: float = param(3.0, "gamma_m is capped at band_cap gamma_a")
    plastic_drop: float = param(0.0, "stress fall within a window that counts as a "
                                     "plastic event")
    frames: bool = param(False, "save snapshots of every member after every chunk")
    packing_start: float = param(0.45, "packing fraction of the deposition", packing=True)
    prep_drag: float = param(0.1, "viscous drag during preparation (1/time)", packing=True)
    relax_ekin: float = param(1e-6, "kinetic energy per grain of a relaxed packing",
                              packing=True)
    relax_time_max: float = param(400.0, "give up relaxing after this time", packing=True)
    walls: str = param("pressure", "top wall: under the load, or fixed in z", choices=WALLS)
    friction: bool | None = param(None, "carry history and rotation (default: where mu > 0)",
                                  kind="optional bool")
    packings: str | None = param(None, "sweep file whose packings to reuse", kind="path")
    # (files written before it existed ran "auto"'s JAX path: Program.config_since)
    contact_kernel: str = param("auto", "contact step: compiled C++ kernel (CPU), pure JAX, "
                                        "or auto", choices=CONTACT_KERNELS)

    def __post_init__(self):
        check_int("n_grains", self.n_grains, minimum=2)
        floats = dict(
            lx=check_float("lx", self.lx, minimum=0, min_open=True),
            pressure=check_float("pressure", self.pressure, minimum=0, min_open=True),
            density=check_float("density", self.density, minimum=0, min_open=True),
            mu=check_float("mu", self.mu, minimum=0),
            kn=check_float("kn", self.kn, minimum=0, min_open=True),
            restitution=check_float("restitution", self.restitution, minimum=0, maximum=1,
                                    min_open=True),
            polydispersity=check_float("polydispersity", self.polydispersity, minimum=0,
                                       maximum=0.5),
            wall_grain_diameter=check_float("wall_grain_diameter", self.wall_grain_diameter,
                                            minimum=0.5, maximum=3.0),
            kt_ratio=check_float("kt_ratio", self.kt_ratio, minimum=0),
            gamma_t_ratio=check_float("gamma_t_ratio", self.gamma_t_ratio, minimum=0),
            skin=check_float("skin", self.skin, minimum=0, min_open=True, maximum=1.0),
            packing_start=check_float("packing_start", self.packing_start, minimum=0.05,
                                      maximum=0.5),
            prep_drag=check_float("prep_drag", self.prep_drag, minimum=0),
            relax_ekin=check_float("relax_ekin", self.relax_ekin, minimum=0, min_open=True),
            relax_time_max=check_float("relax_time_max", self.relax_time_max, minimum=0,
                                       min_open=True),
            profile_bin=check_float("profile_bin", self.profile_bin, minimum=0, min_open=True),
            band_cap=check_float("band_cap", self.band_cap, minimum=1.0),
            plastic_drop=check_float("plastic_drop", self.plastic_drop, minimum=-math.inf),
            duration=check_float("duration", self.duration, minimum=0, min_open=True),
        )
        normalise(self, **floats)
        normalise(self, wall_spacing=check_float(
            "wall_spacing", self.wall_spacing, minimum=0.5, maximum=max_wall_spacing(
                self.wall_grain_diameter, self.polydispersity)))
        normalise(self, band_span=check_float("band_span", self.band_span,
                                              minimum=self.profile_bin))
        check_int("max_neighbors", self.max_neighbors, minimum=4)
        normalise(self, dtype=check_dtype(self.dtype).name,
                  limit_damping=check_bool("limit_damping", self.limit_damping),
                  frames=check_bool("frames", self.frames),
                  walls=check_choice("walls", self.walls, WALLS))
        if self.friction is not None:
            normalise(self, friction=check_bool("friction", self.friction))
        if self.packings is not None:
            normalise(self, packings=os.fspath(self.packings))
        # The value only: whether the compiled kernel can run here is the machine's
        # business, checked where a sweep is built (`jshear.dem.model.build`), so that a
        # file's parameters are read back on any machine.
        normalise(self, contact_kernel=check_choice("contact_kernel", self.contact_kernel,
                                                    CONTACT_KERNELS))

        gamma_n, t_c = self.collision()
        dt = t_c / 50 if self.dt is None else self.dt
        dt = check_float("dt", dt, minimum=0, min_open=True)
        if dt > t_c / 5:
            raise ValueError(f"dt must be in (0, t_c/5 = {t_c / 5:.4g}] for stable contacts "
                             f"(t_c = {t_c:.4g} is the collision time of a mean pair), got {dt}")
        r_max = max_grain_radius(self.polydispersity)
        cutoff = 2 * max(r_max, self.wall_radius) + self.skin
        if self.lx < 3 * cutoff:
            raise ValueError(f"lx must be >= 3 neighbour cutoffs = {3 * cutoff:.3g} "
                             f"(cutoff = 2 r_max + skin), got {self.lx}")
        layers = packed_height(self.n_grains, self.polydispersity, self.lx)
        if layers < MIN_LAYERS:
            least = MIN_LAYERS * PACKED_FRACTION * self.lx / grain_area(1, self.polydispersity)
            raise ValueError(f"n_grains too small for lx = {self.lx}: the packing would be "
                             f"{layers:.2f} diameters high (at packing fraction "
                             f"{PACKED_FRACTION}), at least {MIN_LAYERS} are needed; need "
                             f"n_grains >= {int(math.ceil(least))}")
        wall_mass = self.wall_mass
        if wall_mass is None:
            wall_mass = self.n_wall * self.density * math.pi * self.wall_radius**2
        wall_mass = check_float("wall_mass", wall_mass, minimum=0, min_open=True)
        sample_every = check_float("sample_every", self.sample_every, minimum=0, min_open=True)
        n_sub = max(1, int(round(sample_every / dt)))
        normalise(self, dt=dt, wall_mass=wall_mass, sample_every=n_sub * dt)
        if self.n_records < 1:
            raise ValueError(f"duration must hold at least one sample of {self.sample_every:.4g}, "
                             f"got duration = {self.duration}")
        n_bins, span_bins = self.profile_bins()
        if n_bins < span_bins + 2:
            height = n_bins * self.profile_bin
            raise ValueError(f"profile_bin = {self.profile_bin} and band_span = {self.band_span} "
                             f"leave too few bins in the estimated height {height:.3g}: need "
                             f"profile_bin <= {height / 3:.3g} and band_span <= "
                             f"{(n_bins - 2) * self.profile_bin:.3g}")
        _check_resolution(self.dtype, self.kn, self.pressure,
                          max(self.lx, scene_geometry(self.scene())[2]))

    # -- derived -----------------------------------------------------------------------
    @property
    def wall_radius(self) -> float:
        return self.wall_grain_diameter / 2

    @property
    def n_wall(self) -> int:
        return n_wall_grains(self.lx, self.wall_spacing)

    @property
    def steps_per_record(self) -> int:
        return max(1, int(round(self.sample_every / self.dt)))

    @property
    def n_records(self) -> int:
        return int(round(self.duration / self.sample_every))

    def collision(self):
        """(gamma_n, t_c) of a mean pair at the restitution (`contact.collision`)."""
        mass_mean = self.density * math.pi / 4
        return collision(self.kn, mass_mean / 2, self.restitution, self.limit_damping)

    def law(self) -> ContactLaw:
        gamma_n, _ = self.collision()
        return ContactLaw(kn=self.kn, kt=self.kt_ratio * self.kn, gamma_n=gamma_n,
                          gamma_t=self.gamma_t_ratio * gamma_n, mu=self.mu,
                          limit_damping=self.limit_damping)

    def scene(self) -> SceneConfig:
        return SceneConfig(self.n_grains, self.lx, self.polydispersity,
                           self.wall_grain_diameter, self.wall_spacing, self.pressure, self.density,
                           self.packing_start, self.prep_drag, self.relax_ekin,
                           self.relax_time_max,
                           relax_check_every=max(50, int(round(0.5 / self.dt))))

    def system(self) -> SystemConfig:
        _, z_bottom, box_z = scene_geometry(self.scene())
        return SystemConfig(n_grains=self.n_grains, n_wall=self.n_wall, lx=self.lx,
                            box_z=box_z, law=self.law(), dt=self.dt, pressure=self.pressure,
                            wall_mass=self.wall_mass, wall_radius=self.wall_radius,
                            z_bottom=z_bottom, skin=self.skin,
                            max_neighbors=self.max_neighbors,
                            max_radius=max_grain_radius(self.polydispersity), dtype=self.dtype,
                            friction=self.friction, contact_kernel=self.contact_kernel)

    def shear_system(self) -> SystemConfig:
        """The SystemConfig of the shear: the preparation always compresses at the
        pressure, the shear holds the top wall in z for walls="fixed"."""
        cfg = self.system()
        return cfg._replace(fixed_top=True) if self.walls == "fixed" else cfg

    def record_counts(self, duration: float | None = None,
                      sample_every: float | None = None) -> tuple:
        """(steps per record, records) of `duration` recorded every `sample_every`
        (default: this sweep's), rounded to whole steps as this sweep rounds them."""
        if duration is None and sample_every is None:
            return self.steps_per_record, self.n_records
        other = dataclasses.replace(
            self, duration=self.duration if duration is None else duration,
            sample_every=self.sample_every if sample_every is None else sample_every)
        return other.steps_per_record, other.n_records

    def profile_bins(self):
        """(n_bins, span_bins) of the velocity profile."""
        height = packed_height(self.n_grains, self.polydispersity, self.lx)
        return (int(round(height / self.profile_bin)),
                max(1, int(round(self.band_span / self.profile_bin))))

    def profile(self) -> ProfileConfig:
        n_bins, span_bins = self.profile_bins()
        return ProfileConfig(n_bins, span_bins, self.band_cap, self.plastic_drop)

    def derived(self) -> dict:
        """The derived constants kept in a sweep file's config beside the parameters."""
        gamma_n, t_c = self.collision()
        law = self.law()
        n_bins, span_bins = self.profile_bins()
        return dict(kt=law.kt, gamma_n=gamma_n, gamma_t=law.gamma_t, t_c=t_c,
                    n_wall=self.n_wall, z_bottom=self.system().z_bottom,
                    n_profile_bins=n_bins, span_bins=span_bins)


def _check_resolution(dtype: str, kn: float, pressure: float, coordinate: float):
    """Refuse (or warn about) a float dtype that can't resolve the contact overlaps.

    Contacts under the confining pressure overlap by about P d / kn; positions of size
    `coordinate` are rounded to eps * coordinate. Measured in float32: a lost fraction of
    a few % at kn = 1e4 (the default, so float32 is not), and at kn = 1e7 the head-on
    restitution's phase mean is off by 2 % (6.5 % worst phase) against 0.95 % in float64
    (benchmarks/RESULTS.md, "Stiff and extreme cases")."""
    eps = float(np.finfo(np.dtype(dtype)).eps)
    overlap = pressure / kn
    lost = eps * coordinate / overlap
    if lost > 1.0:
        raise ValueError(
            f"dtype={dtype!r} cannot resolve the contacts: positions up to {coordinate:.3g} "
            f"are rounded to {eps * coordinate:.2g}, more than the overlap under the "
            f"pressure, P d / kn = {overlap:.2g} (kn = {kn:g}); use dtype='float64' or a "
            f"softer kn (<= {pressure / (eps * coordinate):.3g})")
    if lost > 0.01:
        warnings.warn(f"dtype={dtype!r}: position rounding ({eps * coordinate:.2g}) is "
                      f"{lost:.0%} of the contact overlap under the pressure "
                      f"({overlap:.2g}); float64 resolves it", RuntimeWarning, stacklevel=7)
