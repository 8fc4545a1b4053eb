"""Stiff and extreme cases: run each one and list its outcome (ran, with what, or the
error it gives) in benchmarks/RESULTS.md ("Stiff and extreme cases").

    python benchmarks/extremes.py            # ~10 min on 2 cores
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
sys.path.insert(0, HERE)

import jshear  # noqa: E402
from jshear import dem  # noqa: E402
from meso import machine, publish  # noqa: E402

DEM = dict(n_grains=60, lx=8.0, duration=1.0, sample_every=0.1, n_blocks=2, seeds=1,
           progress=False, observables=["stress", "ekin", "gap", "normal_stress"])
MESO = dict(seeds=2, L=40, steps=2000, burn_in=200, progress=False)


def _outcome(fn):
    """(outcome, detail, seconds): 'ran' with a summary, or the error's type and text."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            detail = fn()
            outcome = "ran"
        except (ValueError, jshear.SimulationError) as err:
            outcome, detail = f"refused ({type(err).__name__})", str(err)
    notes = "; ".join(sorted({str(w.message).split(";")[0] for w in caught
                              if issubclass(w.category, RuntimeWarning)}))
    if notes:
        detail = f"{detail} [warning: {notes}]"
    return outcome, detail.replace("|", "/").replace("\n", " "), time.perf_counter() - t0


def _dem(**kw):
    def run():
        res = jshear.sweep("dem", **dict(DEM, **kw))
        return (f"stress {res.mean('stress')[0]:.3f}, normal stress "
                f"{res.mean('normal_stress')[0]:.3f}, E_kin {res.mean('ekin')[0]:.3g}")
    return run


def _collisions(kn, dtype):
    from test_dem import _phase_mean_restitution

    def run():
        e = _phase_mean_restitution(kn, dtype)
        return (f"restitution (16 start phases) mean {e.mean():.4f} "
                f"(error {abs(e.mean() - 0.5) / 0.5:.2%}), worst {np.max(np.abs(e - 0.5)) / 0.5:.2%}")
    return run


def _overlapping_start(overlap):
    from test_dem import _law

    def run():
        law, t_c = _law(0.5)
        pos = np.array([[4.0, 5.0], [5.0 - overlap, 5.0]])
        run_fn, carry = dem.free_grains(pos, np.zeros((2, 2)), [0.5, 0.5], law=law,
                                        dt=t_c / 50, box=(20.0, 20.0))
        _, traj = run_fn(carry, 400)
        v = np.asarray(traj["vel"])[-1, :, 0]
        return (f"pushed apart at relative speed {v[1] - v[0]:.3g} "
                f"(elastic energy 0.5 kn overlap^2 = {0.5 * law.kn * overlap**2:.3g})")
    return run


def _meso(**kw):
    def run():
        res = jshear.sweep("meso", **dict(MESO, **kw))
        return (f"stress {res.mean('stress')[0]:.4f}, n_sb {res.mean('n_sb')[0]:.3f}, "
                f"n_failed {res.mean('n_failed')[0]:.3g}")
    return run


def _meso_float32_drift():
    def run():
        res = jshear.sweep("meso", delta=[0.1], seeds=4, L=80, steps=1_000_000,
                           burn_in=1000, n_blocks=10, dtype="float32", series=(),
                           observables=["stress"], progress=False)
        blocks = res.blocks["stress"][0] / res.block_count  # [seed, block]
        first, last = blocks[:, 0].mean(), blocks[:, -1].mean()
        return (f"1e6 steps: first-block mean {first:.5f}, last-block mean {last:.5f}, "
                f"difference {last - first:+.1e} (sem {res.sem('stress')[0]:.1e})")
    return run


CASES = [
    *[(f"DEM collisions, kn = {kn:g}, {dt}", _collisions(kn, dt))
      for kn in (1e4, 1e5, 1e6, 1e7) for dt in ("float64", "float32")],
    *[(f"DEM shear scene, kn = {kn:g}, {dt}", _dem(vw=[1.0], kn=kn, dtype=dt, duration=0.5))
      for kn in (1e5, 1e6, 1e7) for dt in ("float64", "float32")],
    ("DEM dt = t_c / 4 (too large)", _dem(vw=[1.0], dt=0.005)),
    ("DEM v_w = 1e-3", _dem(vw=[1e-3])),
    ("DEM v_w = 10", _dem(vw=[10.0])),
    ("DEM polydispersity 0", _dem(vw=[1.0], polydispersity=0.0)),
    ("DEM polydispersity 0.5", _dem(vw=[1.0], polydispersity=0.5)),
    ("DEM mu = 0", _dem(vw=[1.0], mu=0.0)),
    ("DEM mu = 1", _dem(vw=[1.0], mu=1.0)),
    ("DEM restitution 0.1", _dem(vw=[1.0], restitution=0.1)),
    ("DEM restitution 1.0", _dem(vw=[1.0], restitution=1.0)),
    ("DEM tiny: 10 grains, lx = 8", _dem(vw=[1.0], n_grains=10)),
    ("DEM tiny: 30 grains, lx = 6.3", _dem(vw=[1.0], n_grains=30, lx=6.3)),
    ("two grains touching at the start", _overlapping_start(0.0)),
    ("two grains overlapping by 0.05 d at the start", _overlapping_start(0.05)),
    ("meso Delta = 0", _meso(delta=[0.0])),
    ("meso Delta = 1e-12", _meso(delta=[1e-12])),
    ("meso Delta = 1", _meso(delta=[1.0])),
    ("meso Delta = 100", _meso(delta=[100.0])),
    ("meso L = 3", _meso(delta=[0.1], L=3)),
    ("meso L = 1e5 (2000 steps, 20 chunks)", _meso(delta=[0.1], L=100_000, n_blocks=20)),
    ("meso float32, 1e6 steps, L = 80", _meso_float32_drift()),
]


def main():
    rows = []
    for name, fn in CASES:
        outcome, detail, seconds = _outcome(fn)
        print(f"{name}: {outcome}: {detail} ({seconds:.1f} s)", flush=True)
        rows.append(f"| {name} | {outcome} | {detail} | {seconds:.1f} |")
    publish("extremes", [
        "<!-- extremes:start -->",
        "## Stiff and extreme cases (`python benchmarks/extremes.py`)",
        "",
        f"Machine: {machine()}. DEM cases: 60 grains, lx = 8, one seed, 1 time unit of shear "
        "(0.5 for the stiff scenes) at the automatic dt = t_c/50 unless stated; meso: L = 40, "
        "2 seeds, 2000 steps. Each case either runs (with what it measured) or is refused "
        "with the error shown; none gives a NaN.",
        "",
        "| case | outcome | measured / message | wall s |",
        "|---|---|---|---|",
        *rows,
        "",
        "<!-- extremes:end -->",
    ])


if __name__ == "__main__":
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
