"""Where a DEM step's time goes at v_w = 1 and 10, and what the
compiled rebuild (`jshear.dem.compiled_rebuild`, csrc/dem_rebuild.cc) saves: `benchmarks/dem.py`'s sheared
packings (800 and 3200 grains), one member, float64, one core (`taskset`, one-thread
XLA), the cases interleaved (each round times every case once), best of REPEATS rounds;
process CPU time and wall time.

  * a rebuild alone, K in a scan, the positions nudged after each by a value XLA can't
    prove zero: without it XLA hoists the jax-md update (which reads only the positions)
    out of the loop, and a "rebuild" costs a tenth of one (benchmarks/dem_kernel.py's
    "rebuild (every step)", ~150 us on a quiet machine, was that hoisted one);
  * the JAX rebuild's parts: jax-md's update alone, and the rest (rows, pair list,
    history);
  * a rebuild inside a `lax.cond` in the scan (as in `batched_steps`);
  * the sweep's chunk (its record function, every default record) at v_w = 1 and 10,
    rebuilt by JAX or by the compiled handler, and with no rebuild at all (the step's
    rebuild test forced false): with the rebuilds counted (a separate run), the cost of
    a rebuild inside the chunk is (chunk - chunk without rebuilds) / rebuilds;
  * the rest of that chunk's step split: the compiled contact step alone on the chunk's
    state, the steps recording the stress only (the rest of the step), and the records.

    python benchmarks/dem_rebuild.py [--publish]     # all scenes; prints a section
    python benchmarks/dem_rebuild.py --worker N LX   # one scene (JSON)

--publish writes the section into benchmarks/RESULTS.md ("dem-rebuild"). The compiled
rebuild's handler comes from the contact kernel's object ($JSHEAR_KERNEL_LIB: another build).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA, SCENES  # noqa: E402

REPEATS = int(os.environ.get("DEM_REBUILD_REPEATS", 7))
K = int(os.environ.get("DEM_REBUILD_K", 20))               # rebuilds per timed scan
RECORDS = int(os.environ.get("DEM_REBUILD_RECORDS", 4))    # record intervals per chunk
CORE = os.environ.get("DEM_REBUILD_CORE", "0")
SECTION = "dem-rebuild"
PRESHEAR_VW = float(os.environ.get("DEM_REBUILD_PRESHEAR", 2.0))  # time units at each v_w
CFG = []  # the scene's SystemConfig (for grown)


def measure(n_grains, lx):
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax_md import dataclasses

    from dem import prepare
    from jshear import dem
    from jshear.dem import compiled_rebuild, pairs, step
    from jshear.dem.geometry import positions
    from jshear.dem.state import DemCarry
    assert compiled_rebuild.available(), compiled_rebuild.unavailable_reason()
    prog, carry, _ = prepare(n_grains, lx, "float64", "compiled")
    cfg = dem.DemParams(n_grains=n_grains, lx=lx, duration=1.0, dtype="float64",
                        contact_kernel="compiled").shear_system()
    CFG[:] = [cfg]

    def nudged(body):
        def b(c):
            c = body(c)
            s = c.state
            bump = jnp.where(s.status[:, None, None] > 12345, 1e-3, 0.0)  # never: 0
            return DemCarry(dataclasses.replace(s, pos=s.pos + bump), c.contacts)
        return b

    def scan_k(body):
        return jax.jit(lambda c: jax.lax.scan(lambda c, _: (body(c), None), c, length=K)[0])

    def update_only(c):
        pos = jax.vmap(lambda s: positions(cfg, s))(c.state)
        nbrs = jax.vmap(lambda p, nb: nb.update(p))(pos, c.contacts.candidates)
        return DemCarry(c.state, dataclasses.replace(c.contacts, candidates=nbrs))

    jax_rebuild = lambda c: pairs.jax_rebuild(cfg, c)  # noqa: E731
    native = lambda c: pairs.rebuild(cfg, c)  # noqa: E731

    def in_cond(f):  # a cond XLA can't resolve at compile time (always true)
        return lambda c: jax.lax.cond(c.state.time[0] > -1, f, lambda c: c, c)
    per_rebuild = {
        "rebuild, JAX": scan_k(nudged(jax_rebuild)),
        "rebuild, compiled": scan_k(nudged(native)),
        "jax-md update alone (JAX)": scan_k(nudged(update_only)),
        "rebuild in a cond, JAX": scan_k(nudged(in_cond(jax_rebuild))),
        "rebuild in a cond, compiled": scan_k(nudged(in_cond(native))),
        "rebuild hoisted (dem_kernel.py's), JAX": scan_k(jax_rebuild),
        "nudge alone": scan_k(nudged(lambda c: c)),
    }

    def paths(rebuild):
        """The program's paths of a chunk: XLA's steps around the compiled contact step
        with the compiled or the JAX rebuild, or none; or ("steps") the steps compiled
        too."""
        return dict(_compiled_rebuild=rebuild != "jax", _compiled_steps=rebuild == "steps")

    @contextlib.contextmanager
    def tracing(rebuild="native"):
        """While a chunk is traced: for rebuild="none", the rebuild test forced false."""
        old_drift = step.drift
        if rebuild == "none":
            def drift(*args):
                return old_drift(*args)[0], jnp.array(False)
            step.drift = drift
        try:
            yield
        finally:
            step.drift = old_drift

    def chunk(vw, rebuild, records=True, like=None):
        """The sweep's chunk (RECORDS intervals of its record function, every default
        record) at v_w, or (records=False) the same steps recording the stress only."""
        vws = jnp.full((1,), vw)
        n_sub = prog.steps_per_record
        on = paths(rebuild)
        if records:
            p = prepare(n_grains, lx, "float64", "compiled", paths=on)[0]
            body = lambda c: p.record_fn(c, vws)  # noqa: E731
        else:
            c_paths = cfg._replace(compiled_rebuild=on["_compiled_rebuild"],
                                   compiled_steps=on["_compiled_steps"])
            body = lambda c: step.batched_steps(c_paths, c, vws, 0.0, n_sub,  # noqa: E731
                                                lambda s, obs: obs["stress"])
        with tracing(rebuild):
            return jax.jit(lambda c: jax.lax.scan(lambda c, _: body(c), c, length=RECORDS)[0]
                           ).lower(carry if like is None else like).compile()

    def count_rebuilds(vw, start):
        counter = []
        original = step.rebuild

        def counted(cfg_, c, width=None):
            jax.debug.callback(lambda: counter.append(1))
            return original(cfg_, c, width)
        step.rebuild = counted
        try:
            jax.block_until_ready(chunk(vw, "native", like=start)(start))
        finally:
            step.rebuild = original
        return len(counter)

    def contact_alone(start):  # the compiled contact step on the chunk's state, K times
        lists = start.contacts
        vws = jnp.ones((1,))

        def body(s):
            force, torque, wall_force, xi, _ = jax.vmap(
                lambda s, v, ls: step.compiled_contact_step(cfg, s, v, ls))(s, vws, lists)
            return dataclasses.replace(s, pos=s.pos + 0.0 * force, xi=xi)
        return jax.jit(lambda s: jax.lax.scan(lambda s, _: (body(s), None), s,
                                              length=K * 10)[0])

    vws_all = (1.0, 10.0)
    # Each v_w's cases start from the packing sheared at that v_w for PRESHEAR_VW time
    # units (at v_w = 10 the packing dilates: fewer contacts, more rebuilds).
    starts = {}
    for vw in vws_all:
        f, c = chunk(vw, "native"), carry
        for _ in range(max(1, int(round(PRESHEAR_VW / (RECORDS * prog.time_per_record))))):
            c = f(c)
        starts[vw] = grown(c)
    chunks = {(vw, r): chunk(vw, r, like=starts[vw])
              for vw in vws_all for r in ("jax", "native", "none", "steps")}
    chunks.update({(vw, "none, stress only"): chunk(vw, "none", False, starts[vw])
                   for vw in vws_all})
    contacts = {vw: contact_alone(starts[vw]) for vw in vws_all}
    cases = {**{name: (f, carry) for name, f in per_rebuild.items()},
             **{f"chunk v_w={vw:g}, {r}": (f, starts[vw]) for (vw, r), f in chunks.items()},
             **{f"contact v_w={vw:g}": (f, starts[vw].state) for vw, f in contacts.items()}}
    for f, c in cases.values():
        jax.block_until_ready(f(c))
    best = {name: [np.inf, np.inf] for name in cases}
    for _ in range(REPEATS):
        for name, (f, c) in cases.items():
            t, cpu = time.perf_counter(), time.process_time()
            jax.block_until_ready(f(c))
            best[name][0] = min(best[name][0], time.perf_counter() - t)
            best[name][1] = min(best[name][1], time.process_time() - cpu)
    n_steps = RECORDS * prog.steps_per_record
    out = {"n": n_grains, "steps": n_steps, "width": int(carry.state.partner.shape[-2]),
           "ms_per_rebuild": {k: [v / K * 1e3 for v in best[k]] for k in per_rebuild},
           "us_per_step": {k: [v / n_steps * 1e6 for v in best[k]] for k in best
                           if k.startswith("chunk")},
           "us_contact": {f"{vw:g}": [v / (10 * K) * 1e6 for v in best[f"contact v_w={vw:g}"]]
                          for vw in vws_all},
           "rebuilds": {f"{vw:g}": count_rebuilds(vw, starts[vw]) for vw in vws_all},
           "pairs": {f"{vw:g}": pair_counts(cfg, starts[vw]) for vw in vws_all}}
    # the same carry, bit for bit (records and state), from both rebuilds
    for vw in vws_all:
        a, b = chunks[(vw, "jax")](starts[vw]), chunks[(vw, "native")](starts[vw])
        out[f"same carry v_w={vw:g}"] = all(
            np.asarray(x).tobytes() == np.asarray(y).tobytes()
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    return out


def grown(carry):
    """`carry` with its rows grown where the sheared packing overflowed them."""
    import numpy as np

    from jshear.dem.pairs import regrow
    return carry if not int(np.asarray(carry.state.status).max()) else regrow(CFG[0], carry)


def pair_counts(cfg, carry):
    """Listed pairs and touching pairs of the first member."""
    import numpy as np

    from jshear.dem.geometry import box, min_image, positions
    lists, s = carry.contacts, carry.state
    wn = s.partner.shape[-2] * cfg.n_grains
    valid = np.asarray(lists.pair_slot[0]) < wn
    i, j = np.asarray(lists.pair_i[0])[valid], np.asarray(lists.pair_j[0])[valid]
    pos = np.asarray(positions(cfg, jax_tree_first(s)))
    radius = np.concatenate([np.asarray(s.radius[0]),
                             np.full(pos.shape[0] - cfg.n_grains, cfg.wall_radius)])
    side = np.asarray(box(cfg))
    d = pos[i] - pos[j]
    d = np.stack([np.asarray(min_image(d[:, k], side[k])) for k in (0, 1)], -1)
    touching = np.sum(d * d, -1) < (radius[i] + radius[j]) ** 2
    return [int(valid.sum()), int(touching.sum())]


def jax_tree_first(tree):
    import jax
    return jax.tree_util.tree_map(lambda x: x[0], tree)


def section(results, machine, load):
    lines = [f"<!-- {SECTION}:start -->",
             "## The neighbour-list rebuild (`python benchmarks/dem_rebuild.py`)", "",
             f"Machine: {machine}; one core (`taskset -c {CORE}`, one-thread XLA), float64, "
             f"one member, cases interleaved, best of {REPEATS} rounds; process CPU time "
             f"(wall time in brackets). Load average (1 min) {load[0]:.2f} before, "
             f"{load[1]:.2f} after.", "",
             "Per rebuild (ms; K = {K} in a scan, the positions nudged between them):".format(K=K),
             "", "| grains | " + " | ".join(results[0]["ms_per_rebuild"]) + " |",
             "|---|" + "---|" * len(results[0]["ms_per_rebuild"])]
    for r in results:
        lines.append(f"| {r['n']} | " + " | ".join(
            f"{c:.3f} ({w:.3f})" for w, c in r["ms_per_rebuild"].values()) + " |")
    lines += ["", "The sweep's chunk at v_w = 1 and 10, per step (us of CPU time per step, wall "
              "time in brackets; each v_w from the packing sheared "
              f"{PRESHEAR_VW:g} time units at it; rebuilds counted in a separate run). "
              "contact step: the compiled contact step alone on the chunk's state; rest: the "
              "steps without rebuilds, recording the stress only, less the contact step "
              "(kicks, drift, the rebuild test, energies, status, the loop); records: the "
              "sweep's records (every default one) less the stress only; rebuilds: the chunk "
              "less the chunk with its rebuild test forced false. These are XLA's steps "
              "around the compiled contact step (a program made with `_compiled_steps=False`); "
              "compiled steps: the chunk as the sweep now runs it (`jshear.dem.compiled_steps`), "
              "and without "
              "its rebuilds (less rebuilds x the compiled rebuild's cost in the chunk):", "",
              "| grains | v_w | listed / touching pairs | rebuilds / 1000 steps | chunk, "
              "compiled rebuild | contact step | rest | records | rebuilds | ms per rebuild "
              "in the chunk | chunk, JAX rebuild | ms per JAX rebuild | compiled / JAX | "
              "same carry | chunk, compiled steps | without rebuilds |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for vw in ("1", "10"):
            us = {k.split(", ", 1)[1]: v for k, v in r["us_per_step"].items()
                  if k.startswith(f"chunk v_w={vw},")}
            count, steps = r["rebuilds"][vw], r["steps"]
            cpu = {k: v[1] for k, v in us.items()}
            contact = r["us_contact"][vw][1]
            per = {k: ((cpu[k] - cpu["none"]) * steps / count / 1e3 if count else
                       float("nan")) for k in ("jax", "native")}
            listed, touching = r["pairs"][vw]
            lines.append(
                f"| {r['n']} | {vw} | {listed} / {touching} | {1000 * count / steps:.1f} | "
                f"{cpu['native']:.1f} ({us['native'][0]:.1f}) | {contact:.1f} | "
                f"{cpu['none, stress only'] - contact:.1f} | "
                f"{cpu['none'] - cpu['none, stress only']:.1f} | "
                f"{cpu['native'] - cpu['none']:.1f} | {per['native']:.2f} | "
                f"{cpu['jax']:.1f} ({us['jax'][0]:.1f}) | {per['jax']:.2f} | "
                f"{cpu['jax'] / cpu['native']:.2f} | {r[f'same carry v_w={vw}']} | "
                f"{cpu['steps']:.1f} ({us['steps'][0]:.1f}) | "
                f"{cpu['steps'] - (cpu['native'] - cpu['none']):.1f} |")
    lines += ["", f"<!-- {SECTION}:end -->"]
    return lines


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        import jshear
        with jshear.x64():
            print(json.dumps(measure(int(sys.argv[2]), float(sys.argv[3]))))
        return
    from meso import machine, publish, run_json
    env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
    load_before = os.getloadavg()[0]
    results = []
    for n, lx in SCENES:
        results.append(run_json(["taskset", "-c", CORE, sys.executable,
                                 os.path.abspath(__file__), "--worker", str(n), str(lx)],
                                env=env))
        print(results[-1], flush=True)
    lines = section(results, machine(), (load_before, os.getloadavg()[0]))
    if "--publish" in sys.argv:
        publish(SECTION, lines)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
