"""The paper-scale study's layout: its parts and units, their sweep files, and the cost
log. `run.py` runs them and `summarise.py` summarises them; both read this module (and
neither imports the other at module level).
"""

from __future__ import annotations

import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.environ.get("JSHEAR_STUDY_DATA", os.path.join(HERE, "data"))
COSTS = os.path.join(HERE, "costs.jsonl")
SUMMARY = os.path.join(HERE, "summary.json")
UNITS = os.path.join(HERE, "units.json")   # the split parts' units' summaries
KEPT = os.path.join(HERE, "packings")      # the split parts' packings, kept in git

# v_w over 0.03-10, dense around the paper's n_sb maximum (0.3) and stress minimum.
VW = [0.03, 0.1, 0.2, 0.3, 0.5, 1.0, 3.0, 10.0]
# The discarded transient: 200 time units at every v_w (the LAMMPS reference's choice);
# summarise.py checks it (the first recorded block after it against the rest).
DISCARD = 200.0
# Parts whose transient is at least DISCARD and longer where a v_w is still settling
# (summarise.settling); the wall-roughness parts keep the LAMMPS reference's fixed 100.
ADAPTIVE_DISCARD = ("dem40", "dem20", "long20", "long40", "h20", "h40", "h80", "h160",
                    "h160long", "timed40")
# skin 0.6: fewer rebuilds at large v_w. Chosen when rebuilds were costly (800 grains,
# v_w = 3 and 10, 2 devices: 0.3 -> 9.1e6, 0.6 -> 1.33e7 particle-steps/s) and kept by
# the compiled steps' measure of 2026-12-24 (one core, the near list, 3200 grains x 2:
# 1-6 % faster than the default 0.3 at v_w = 1 and 10, with the wall fixed and as the
# sweep runs; docs/performance-work.md, "The near list, and the two measures against LAMMPS"). The trajectory doesn't depend on it.
# One member at a time (the CPU default): 1.6-1.8e7 against 1.4e7 for vmapped pairs at
# 3200 grains.
DEM = dict(seeds=4, mu=0.3, sample_every=0.1, skin=0.6, max_neighbors=12)
# A part longer than a sitting runs as one sweep per v_w (a "unit", all its seeds), since
# only git carries anything from one sitting to the next and its sweep files are too big
# for git (211 MB per unit at lx = 40): a sitting finishes whole units (lx = 40, 2 cores:
# 43 min measured at v_w <= 0.2, 52 at 0.3 and 3, 64 at 0.5, ~53 at 1, 87 at 10), keeps their
# summaries in git (units.json) and summarise.py joins the finished ones into the part's
# entry. Every unit shears the part's packings ("<part>/packings", kept in git), so the
# joined entry is that of the one sweep from those packings (tests/test_study.py).
SPLIT = ("dem40", "long20", "long40", "h20", "h40", "h80", "h160", "h160long", "timed40")
# A split part that shears another's packings (the same scene and seeds): its units
# start from those, and it prepares none of its own.
PACKINGS_OF = {"long40": "dem40", "timed40": "dem40", "h160long": "h160"}
# A split part whose units go on from another's finished units of the same v_w, where
# their files are at hand (`jshear.sweep(..., extend=True)`): the same records as a
# unit run to the longer length from the start, which it runs where they are not.
EXTENDS = {"h160long": "h160"}

# The open questions (`open_questions.ipynb`): the default skin and neighbour
# slots, as a user runs the faster DEM.
OPEN = dict(seeds=4, mu=0.3, sample_every=0.1)
# The long runs also keep the grains per profile bin (profile_count), for E_kin's split
# into the mean flow's part and the fluctuations' (summarise.ekin_split).
LONG_RECORDS = dict(
    observables=("stress", "stress_top", "stress_bottom", "normal_stress", "ekin", "ekin_rot",
                 "gap", "inertial_number", "velocity_profile", "profile_count", "n_sb",
                 "avalanche_sizes"),
    series=("stress", "ekin", "ekin_rot", "gap", "inertial_number", "velocity_profile",
            "profile_count", "n_sb", "plastic_events"))
# System size at a fixed width lx = 20: H ~ 20, 80, 160 d (H ~ 40 is dem20), n_grains from
# H at the packed fraction (800 grains give H ~ 40). Durations in strain: each keeps at
# least the lx = 40 study's kept strain at every v_w (1300 t.u. at H ~ 79, so 1300 H / 79),
# after a transient of 200 H / 79 (>= 100) t.u.; H ~ 20 keeps 1000 t.u., since it is cheap.
VW_SIZE = [0.1, 0.2, 0.3, 0.5, 1.0, 3.0]
# Around the n_sb maximum (v_w = 1 at H ~ 40-160), the v_w that locate it by data.
VW_PEAK = [0.7, 1.4, 2.0]
# (h20 at v_w = 10, I ~ 0.9, blew up within 25 t.u.: a grain escaped the walls.)
# h40 is dem20's scene and length with these parts' list settings, the v_w of VW_PEAK
# added.
SIZES = {"h20": dict(n_grains=400, vw=sorted(VW_SIZE + VW_PEAK), duration=1100.0, n_blocks=44,
                     discard=100.0),
         "h40": dict(n_grains=800, vw=sorted(VW_SIZE + VW_PEAK), duration=1200.0, n_blocks=48,
                     discard=200.0),
         "h80": dict(n_grains=1600, vw=sorted(VW_SIZE + VW_PEAK), duration=1500.0, n_blocks=60,
                     discard=200.0),
         "h160": dict(n_grains=3200, vw=sorted(VW_SIZE + VW_PEAK), duration=3000.0, n_blocks=60,
                      discard=400.0)}
# h160 at v_w = 3 (not settled by MSER at 3000 t.u.) run on to 6000.
LONGER = {"h160long": dict(SIZES["h160"], vw=[3.0], duration=6000.0, n_blocks=120)}
# The model at L = 20-640 (40 and 78 are the paper study's meso40 / meso78).
MESO_L = (20, 80, 160, 320, 640)


def parts() -> dict:
    """Name -> (model, sweep keyword arguments, discarded transient) of every run of the
    study."""
    runs = {
        # Strain 2 v_w t / H >= 1 at v_w = 0.03 after the transient: 1300 t.u. at H ~ 78.
        "dem40": ("dem", dict(DEM, vw=VW, n_grains=3200, lx=40.0, duration=DISCARD + 1300,
                              n_blocks=60), DISCARD),
        "dem20": ("dem", dict(DEM, vw=VW, n_grains=800, lx=20.0, duration=DISCARD + 1000,
                              n_blocks=48), DISCARD),
        # The lx = 40 study at 1000 time units on the final code, timed end to end from
        # dem40's packings (its numbers against dem40's 1500).
        "timed40": ("dem", dict(DEM, vw=VW, n_grains=3200, lx=40.0, duration=DISCARD + 800,
                                n_blocks=40), DISCARD),
    }
    # Wall roughness: the LAMMPS reference's size, 2 seeds x 300 t.u. (100 discarded).
    for spacing in (1.05, 1.25, 1.45):
        runs[f"walls{spacing:.2f}"] = ("dem", dict(
            DEM, seeds=2, vw=[0.1, 0.3, 1.0, 3.0], n_grains=800, lx=20.0, duration=300.0,
            n_blocks=6, wall_spacing=spacing), 100.0)
    # The model at the DEM's heights (one site per d): L = 78 and 40; and L = 20-640.
    delta = [0.001, 0.01, 0.03, 0.06, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9,
             1.0, 1.2]
    for L in (78, 40) + MESO_L:
        for gap in (2, 0):
            runs[f"meso{L}_gap{gap}"] = ("meso", dict(delta=delta, seeds=16, L=L,
                                                      steps=100000, burn_in=5000,
                                                      merge_gap=gap, n_blocks=10), 0.0)
    runs.update(open_parts())
    return with_units(runs)


def open_parts() -> dict:
    """The open questions' DEM parts: long runs for Fig. 6, and the height H
    at a fixed width."""
    runs = {
        # E_kin / v_w^2 at large v_w over 10^4 t.u. (lx = 20) and 5000 (lx = 40, 2 seeds).
        "long20": ("dem", dict(OPEN, vw=[1.0, 3.0, 10.0], n_grains=800, lx=20.0,
                               duration=10000.0, n_blocks=100, **LONG_RECORDS), DISCARD),
        "long40": ("dem", dict(OPEN, seeds=2, vw=[1.0, 3.0, 10.0], n_grains=3200, lx=40.0,
                               duration=5000.0, n_blocks=50, **LONG_RECORDS), DISCARD),
    }
    for name, size in {**SIZES, **LONGER}.items():
        kw = {k: v for k, v in size.items() if k != "discard"}
        runs[name] = ("dem", dict(OPEN, lx=20.0, **kw), size["discard"])
    return runs


def with_units(runs: dict) -> dict:
    """`runs` and, for each part named in SPLIT, its shared packings and its v_w units."""
    runs = dict(runs)
    for name in SPLIT:
        if name not in runs:
            continue
        model, kw, discard = runs[name]
        if name not in PACKINGS_OF:
            runs[f"{name}/packings"] = (model, dict(kw, vw=kw["vw"][:1],
                                                    duration=kw["sample_every"], n_blocks=1),
                                        discard)
        packings = path_of(f"{packings_part(name)}/packings")
        for v in kw["vw"]:
            runs[unit_name(name, v)] = (model, dict(kw, vw=[v], packings=packings), discard)
    return runs


def packings_part(part: str) -> str:
    """The split part whose packings `part`'s units shear (its own, or PACKINGS_OF's)."""
    return PACKINGS_OF.get(part, part)


def unit_name(part: str, vw: float) -> str:
    return f"{part}/vw{vw:g}"


def part_of(name: str) -> str | None:
    """The split part a unit (or the part's packings) belongs to; None for a part."""
    part = name.split("/")[0]
    return part if "/" in name and part in SPLIT else None


def units(part: str) -> list:
    """The v_w units of a split part, in v_w order."""
    return [unit_name(part, v) for v in parts()[part][1]["vw"]] if part in SPLIT else []


def path_of(name: str) -> str:
    """The sweep file of a part or unit."""
    return os.path.join(DATA, name.replace("/", "_") + ".h5")


def read_costs() -> list:
    """The rows of costs.jsonl, one per chunk run."""
    if not os.path.exists(COSTS):
        return []
    with open(COSTS) as f:
        return [json.loads(line) for line in f if line.strip()]
