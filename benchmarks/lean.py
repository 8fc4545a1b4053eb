"""What carrying only what a scene needs saves: step time and state memory of the DEM
shear scene with and without friction state (mu = 0), with fixed or pressure-controlled
walls, with all observables or only the stress; and the mesoscopic model with all
records or only the stress. Writes the "lean" section of benchmarks/RESULTS.md.

    python benchmarks/lean.py            # ~5 min on 2 cores
"""

from __future__ import annotations

import os
import sys
import tempfile

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import jshear  # noqa: E402
from jshear import dem  # noqa: E402
from meso import machine, publish  # noqa: E402

SCENE = dict(n_grains=400, lx=14.0, vw=[1.0], seeds=4, duration=4.0, n_blocks=4)


def _state_bytes(prog, packings):
    """Bytes of one member's carried DEM state (neighbour list excluded)."""
    timing = {}
    keys = jax.numpy.zeros((len(prog.seeds) * len(prog.param_values), 2), jax.numpy.uint32)
    states = prog.init_fn(keys, None, timing).state
    leaves = jax.tree_util.tree_leaves(states)
    return sum(x.nbytes for x in leaves) // states.pos.shape[0]


def dem_rows(tmp):
    rows = []
    cases = [
        ("mu = 0.3, pressure walls, all observables (default)", dict(mu=0.3)),
        ("mu = 0.3, pressure walls, stress only", dict(mu=0.3, observables=["stress"])),
        ("mu = 0.3, fixed walls, all observables", dict(mu=0.3, walls="fixed")),
        ("mu = 0, friction state carried anyway", dict(mu=0.0, friction=True)),
        ("mu = 0, no friction state (default for mu = 0)", dict(mu=0.0)),
    ]
    packs = {}
    for name, kw in cases:
        mu = kw["mu"]
        if mu not in packs:
            packs[mu] = os.path.join(tmp, f"pack{mu}.h5")
            jshear.sweep("dem", **dict(SCENE, duration=0.2, n_blocks=2, mu=mu),
                         observables=["gap"], out=packs[mu], progress=False)
        params = dict(SCENE, packings=packs[mu], progress=False, **kw)
        res = jshear.sweep("dem", **params)
        rate = res.timing["shear_particle_steps"] / res.timing["shear_s"]
        prog = dem.program(**{k: v for k, v in params.items() if k != "progress"})
        rows.append((name, rate, _state_bytes(prog, packs[mu])))
        print(name, f"{rate:.3g}", flush=True)
    return rows


def meso_rows():
    rows = []
    for name, obs in (("all records", ("stress", "n_failed", "n_sb")), ("stress only", ("stress",))):
        res = jshear.sweep("meso", delta=[0.1], seeds=256, L=128, steps=20000, burn_in=1000,
                           observables=obs, series=(), progress=False)
        rows.append((name, res.timing["run_site_updates"] / res.timing["run_s"]))
    return rows


def main():
    with tempfile.TemporaryDirectory() as tmp:
        d_rows = dem_rows(tmp)
    m_rows = meso_rows()
    base = d_rows[0][1]
    lines = ["<!-- lean:start -->", "## Carrying only what the scene needs (`python benchmarks/lean.py`)",
             "", f"Machine: {machine()}. DEM: 400 grains, lx = 14, v_w = 1, a batch of 4 seeds "
             "on both cores, float64, 4 time units after a reused packing; state = one member's "
             "carried arrays (neighbour list excluded).", "",
             "| DEM scene | particle-steps/s | vs default | state bytes per member |",
             "|---|---|---|---|"]
    for name, rate, nbytes in d_rows:
        lines.append(f"| {name} | {rate:.3g} | {rate / base:.2f} | {nbytes:,} |")
    lines += ["", "| mesoscopic model (256 x L = 128) | site-updates/s |", "|---|---|"]
    for name, rate in m_rows:
        lines.append(f"| {name} | {rate:.3g} |")
    lines += ["", "<!-- lean:end -->"]
    publish("lean", lines)


if __name__ == "__main__":
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
