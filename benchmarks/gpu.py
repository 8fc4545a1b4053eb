"""The GPU check: the DEM's pure-JAX path (the GPU's) at 800 grains x 64 members and 3200
grains x 16, float32 and float64, all members vmapped (the GPU's member group), and its
agreement with the CPU path (the compiled kernel where it is built) over ~1000 steps.

    python benchmarks/gpu.py            # on the GPU machine: one command, < 8 minutes
    python benchmarks/gpu.py --small    # a tiny size, on any device (tests/test_gpu.py)

Prints, per case, particle-steps per second on the default device (compile excluded,
best of 3 runs of `--steps` steps) and, for member 0, the largest difference from the
CPU path after ~1000 steps of the same start: positions (at the minimum image, in
grain diameters) and the top wall's shear force (relative to its largest value). The
last line is a JSON list of the cases, for RESULTS.md. The packings: 3200 grains from
the study's kept packings (studies/packings), 800 prepared here (one seed, a few
seconds), every member a copy of it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CASES = [(800, 20.0, 64), (3200, 40.0, 16)]  # (grains, lx, members)
SMALL = [(60, 8.0, 2)]
STUDY_PACKINGS = os.path.join(ROOT, "studies", "packings", "dem40_packings.h5")


def packings(n_grains, lx):
    """A packings file of one seed of the scene (the study's at 3200 grains)."""
    import jshear
    if n_grains == 3200 and os.path.exists(STUDY_PACKINGS):
        return STUDY_PACKINGS
    path = os.path.join(tempfile.gettempdir(), f"jshear-gpu-packings-{n_grains}-{lx:g}.h5")
    if not os.path.exists(path):
        jshear.sweep("dem", vw=[1.0], seeds=1, n_grains=n_grains, lx=lx, duration=0.1,
                     sample_every=0.1, n_blocks=1, out=path + ".part", progress=False)
        os.replace(path + ".part", path)
    return path


def chunk(n_grains, lx, members, dtype, kernel, steps, device):
    """(program, start carry of `members` copies of seed 0, the compiled chunk of
    ~`steps` steps) on `device`."""
    import jax
    import jax.numpy as jnp

    from jshear import dem
    from jshear.run.program import member_keys, member_params
    prog = dem.program(vw=[1.0], seeds=1, n_grains=n_grains, lx=lx, duration=1.0,
                       n_blocks=1, dtype=dtype, contact_kernel=kernel,
                       packings=packings(n_grains, lx))
    with jax.default_device(device):
        carry = prog.init_fn(member_keys(prog), member_params(prog, jnp.dtype(dtype)), {})
        carry = jax.tree_util.tree_map(lambda x: jnp.repeat(x, members, axis=0), carry)
        vws = jnp.ones((members,), jnp.dtype(dtype))
    carry = jax.device_put(carry, device)
    n_rec = max(1, round(steps / prog.steps_per_record))
    run = jax.jit(lambda c: jax.lax.scan(lambda c, _: prog.record_fn(c, vws), c,
                                         length=n_rec))
    return prog, carry, run, n_rec * prog.steps_per_record


def rate(n_grains, lx, members, dtype, steps):
    """Particle-steps per second of the pure-JAX path on the default device."""
    import jax
    import numpy as np
    device = jax.devices()[0]
    _, carry, run, n_steps = chunk(n_grains, lx, members, dtype, "jax", steps, device)
    out, _ = jax.block_until_ready(run(carry))  # compiles
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        out, _ = jax.block_until_ready(run(out))
        best = min(best, time.perf_counter() - t)
    status = int(np.asarray(out.state.status).max())
    return n_grains * members * n_steps / best, status


def agreement(n_grains, lx, dtype, steps):
    """The pure-JAX path on the default device against the CPU's path (the compiled
    kernel where built), one member, the same start: (largest position difference in d
    at the minimum image, largest top-wall shear force difference relative to its
    largest value, steps)."""
    import jax
    import numpy as np
    ours = jax.devices()[0]
    cpu = jax.devices("cpu")[0]
    prog, carry, run, n_steps = chunk(n_grains, lx, 1, dtype, "jax", steps, ours)
    a, rows_a = jax.block_until_ready(run(carry))
    _, carry_c, run_c, _ = chunk(n_grains, lx, 1, dtype, "auto", steps, cpu)
    b, rows_b = jax.block_until_ready(run_c(carry_c))
    d = np.asarray(a.state.pos, float) - np.asarray(b.state.pos, float)
    d[..., 0] -= lx * np.round(d[..., 0] / lx)
    wall_a = np.asarray(a.state.wall_force, float)[..., 1, 0]
    wall_b = np.asarray(b.state.wall_force, float)[..., 1, 0]
    scale = max(float(np.max(np.abs(wall_b))), 1e-300)
    return float(np.max(np.abs(d))), float(np.max(np.abs(wall_a - wall_b)) / scale), n_steps


def main(argv=None):
    import jax
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="a tiny size (the tests')")
    ap.add_argument("--steps", type=int, default=1000, help="steps a timed run (~)")
    args = ap.parse_args(argv)
    cases = SMALL if args.small else CASES
    steps = 50 if args.small else args.steps
    device = jax.devices()[0]
    print(f"device: {device.platform} ({device.device_kind}), jax {jax.__version__}",
          flush=True)
    results = []
    for n_grains, lx, members in cases:
        for dtype in ("float32", "float64"):
            t0 = time.perf_counter()
            r, status = rate(n_grains, lx, members, dtype, steps)
            dpos, dwall, n_steps = agreement(n_grains, lx, dtype, 50 if args.small else 1000)
            results.append(dict(grains=n_grains, members=members, dtype=dtype, rate=r,
                                status=status, agreement_steps=n_steps, max_dpos=dpos,
                                max_dwall_rel=dwall, wall_s=time.perf_counter() - t0))
            print(f"{n_grains} grains x {members} members, {dtype}: {r:.3g} particle-steps/s"
                  f" (status {status}); against the CPU path after {n_steps} steps: "
                  f"positions {dpos:.2e} d, top-wall shear force {dwall:.2e} relative "
                  f"({results[-1]['wall_s']:.0f} s)", flush=True)
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    import jshear
    with jshear.x64():  # float64 cases need it; float32 ones are asked for by dtype
        main()
