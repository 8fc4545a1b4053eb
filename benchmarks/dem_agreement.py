"""How close the CPU path's trajectory stays to the pure-JAX reference over 2000 steps:
`benchmarks/dem.py`'s sheared packings (800 and 3200 grains), float64, v_w = 0.1 and 10,
the sweep's steps and records (`jshear.dem.compiled_steps.steps`) on three paths, each
against the pure-JAX one (`contact_kernel="jax"`): everything compiled (as a sweep runs
on a CPU), and the compiled contact step with XLA's steps (the CPU path before the
compiled steps). Prints, per case, the largest position difference and each record
row's largest difference relative to its largest value (the walls' force components,
ekin, ekin_rot, top_z). A chaotic packing grows the contact step's last-bit differences
(XLA contracts some products into FMAs, the kernel never does) by orders of magnitude
over 2000 steps: this measures by how much.

    python benchmarks/dem_agreement.py
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

ROWS = ("bottom fx", "bottom fz", "top fx", "top fz", "ekin", "ekin_rot", "top_z")


def main():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dem import SCENES, prepare
    from jshear import dem
    from jshear.dem import compiled_steps
    print("| grains | v_w | path | max abs position difference | " + " | ".join(ROWS) + " |")
    print("|---|---|---|---|" + "---|" * len(ROWS))
    for n, lx in SCENES:
        _, carry, _ = prepare(n, lx, "float64", "compiled")
        cfg = dem.DemParams(n_grains=n, lx=lx, duration=1.0, dtype="float64",
                            contact_kernel="compiled").shear_system()
        for vw in (0.1, 10.0):
            v = jnp.full((1,), vw)
            ref = jax.jit(lambda c: compiled_steps.reference_steps(
                cfg._replace(contact_kernel="jax"), 0.0, 2000, 12, c, v))(carry)
            paths = {"compiled (sweep's CPU path)": lambda c: compiled_steps.steps(
                         cfg, c, v, 0.0, 2000, 12),
                     "compiled contact step, XLA's steps": lambda c: compiled_steps.reference_steps(
                         cfg, 0.0, 2000, 12, c, v)}
            for name, fn in paths.items():
                got = jax.jit(fn)(carry)
                dpos = np.max(np.abs(np.asarray(got[0].state.pos) - np.asarray(ref[0].state.pos)))
                a, b = np.asarray(got[1]), np.asarray(ref[1])
                rel = np.max(np.abs(a - b), axis=(0, 1)) / np.max(np.abs(b), axis=(0, 1))
                print(f"| {n} | {vw:g} | {name} | {dpos:.1e} | "
                      + " | ".join(f"{x:.1e}" for x in rel) + " |", flush=True)


if __name__ == "__main__":
    import jshear
    with jshear.x64():
        main()
