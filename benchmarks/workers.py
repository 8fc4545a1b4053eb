"""The default sweeps (`python -m jshear sweep dem|meso`, their CLI defaults) three ways:
one process on one CPU device, one process on two CPU devices (`JSHEAR_CPU_DEVICES=2`,
members sharded by `jshear.run.devices`) and 2 worker processes (`workers=2`), each call in
a fresh process with jax's persistent compilation cache off (all pay their compilation)
and warm, in the same run; then a longer DEM sweep (100 time units), cache off. Writes a
section to benchmarks/RESULTS.md.

    python benchmarks/workers.py
"""

import json
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


MODES = {"1 device": {}, "2 devices": {"JSHEAR_CPU_DEVICES": "2"}, "2 workers": {}}
LONG_DEM = dict(duration=100.0)


def worker(model, mode, extra):
    import time

    import jax

    import jshear
    from jshear import models
    m = models.get(model)
    kw = {m.axis: list(m.cli_axis), "seeds": m.cli_seeds, "progress": False, **extra}
    out = os.path.join(tempfile.mkdtemp(), "s.h5")
    t0 = time.perf_counter()
    res = jshear.sweep(model, out=out, workers=2 if mode == "2 workers" else None, **kw)
    wall = time.perf_counter() - t0
    t = res.timing
    run_phase = res.phases[2]
    unit = [k for k in t if k.startswith(run_phase + "_") and not k.endswith("_s")][0]
    return dict(wall=wall, work=t[unit], merge=t.get("merge_s", 0.0),
                compile=t["compile_s"], run_s=t[run_phase + "_s"],
                devices=len(jax.devices()) if mode != "2 workers" else 1)


def contact_path() -> str:
    from jshear.dem import kernel
    return ("the compiled kernel" if kernel.available()
            else f"the pure-JAX step ({kernel.unavailable_reason()})")


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        print(json.dumps(worker(sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))))
        return
    from meso import machine, publish, run_json
    cache_dir = tempfile.mkdtemp(prefix="jshear-bench-cache-")
    rows = []
    cases = [(cache, model, "") for cache in ("off", "warm") for model in ("dem", "meso")]
    cases.append(("off", "dem", "long"))
    for cache, model, size in cases:
        extra = LONG_DEM if size else {}
        for mode, mode_env in MODES.items():
            env = dict(os.environ, **mode_env,
                       JSHEAR_COMPILATION_CACHE="off" if cache == "off" else cache_dir)
            if "JSHEAR_CPU_DEVICES" not in mode_env:
                env.pop("JSHEAR_CPU_DEVICES", None)
            for attempt in range(1 if cache == "off" else 2):  # warm: fill, then time
                r = run_json([sys.executable, os.path.abspath(__file__), "--worker", model,
                              mode, json.dumps(extra)], env=env)
            rows.append((model + (" (100 t.u.)" if size else ""), mode, cache, r))
            print(rows[-1], flush=True)
    lines = ["<!-- workers:start -->",
             "## One process on one or two devices, and two workers "
             "(`python benchmarks/workers.py`)", "",
             f"Machine: {machine()}. The CLI's default sweeps (DEM: 4 v_w x 2 seeds, 200 "
             "grains, 20 time units; meso: 16 Delta x 8 seeds, L = 80, 20000 steps) and the "
             "DEM one for 100 time units, each call in a fresh process: one process on one "
             "CPU device, one process on two (`JSHEAR_CPU_DEVICES=2`: the members sharded "
             "over the devices in one compiled program), two worker processes (one XLA "
             "thread each). jax's persistent compilation cache off (every process compiles) "
             "or warm (filled by the same call just before); one timed run each, in one "
             "session. `run s` is the recording phase alone (for workers: summed over "
             f"the parts). DEM contact step: `contact_kernel='auto'`, here {contact_path()}.",
             "",
             "| sweep | how | compilation cache | wall s (whole call) | throughput "
             "(work / wall) | vs 1 device | run s | compile s (summed over processes) | "
             "merge s |",
             "|---|---|---|---|---|---|---|---|---|"]
    base = {}
    for model, mode, cache, r in rows:
        rate = r["work"] / r["wall"]
        base.setdefault((model, cache), rate)
        lines.append(f"| {model} | {mode} | {cache} | {r['wall']:.1f} | {rate:.3g} | "
                     f"{rate / base[(model, cache)]:.2f}x | {r['run_s']:.1f} | "
                     f"{r['compile']:.1f} | {r['merge']:.3f} |")
    lines += ["", "<!-- workers:end -->"]
    publish("workers", lines)


if __name__ == "__main__":
    main()
