"""The default sweeps (`python -m jshear sweep dem|meso`, their CLI defaults) in one
process against 2 worker processes (`workers=2`), each in a fresh process with jax's
persistent compilation cache off (both pay their compilation) and warm, in the same run.
Writes a section to benchmarks/RESULTS.md.

    python benchmarks/workers.py
"""

import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def worker(model, workers):
    import time

    import jshear
    from jshear import models
    m = models.get(model)
    kw = {m.axis: list(m.cli_axis), "seeds": m.cli_seeds, "progress": False}
    out = os.path.join(tempfile.mkdtemp(), "s.h5")
    t0 = time.perf_counter()
    res = jshear.sweep(model, out=out, workers=None if workers == 1 else workers, **kw)
    wall = time.perf_counter() - t0
    t = res.timing
    unit = [k for k in t if k.startswith(res.phases[2] + "_") and not k.endswith("_s")][0]
    return dict(wall=wall, work=t[unit], merge=t.get("merge_s", 0.0),
                compile=t["compile_s"], parts_wall=t.get("parts_wall_s", wall))


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        print(json.dumps(worker(sys.argv[2], int(sys.argv[3]))))
        return
    from meso import machine, publish
    cache_dir = tempfile.mkdtemp(prefix="jshear-bench-cache-")
    rows = []
    for cache in ("off", "warm"):
        env = dict(os.environ, JSHEAR_COMPILATION_CACHE="off" if cache == "off" else cache_dir)
        for model in ("dem", "meso"):
            for workers in (1, 2):
                for attempt in range(1 if cache == "off" else 2):  # warm: fill, then time
                    run = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker",
                                          model, str(workers)], capture_output=True, text=True,
                                         env=env)
                    if run.returncode != 0:
                        raise RuntimeError(run.stderr[-3000:])
                r = json.loads(run.stdout.strip().splitlines()[-1])
                rows.append((model, workers, cache, r))
                print(model, workers, cache, r, flush=True)
    lines = ["<!-- workers:start -->",
             "## One process against two workers (`python benchmarks/workers.py`)", "",
             f"Machine: {machine()}. The CLI's default sweeps (DEM: 4 v_w x 2 seeds, 200 "
             "grains, 20 time units; meso: 16 Delta x 8 seeds, L = 80, 20000 steps), each "
             "call in a fresh process; jax's persistent compilation cache off (every "
             "process compiles, one XLA thread in each worker) or warm (filled by the same "
             "call just before); one timed run each, in one session.", "",
             "| model | workers | compilation cache | wall s (whole call) | throughput "
             "(work / wall) | vs 1 worker | compile s (summed over processes) | merge s |",
             "|---|---|---|---|---|---|---|---|"]
    base = {}
    for model, workers, cache, r in rows:
        rate = r["work"] / r["wall"]
        base.setdefault((model, cache), rate)
        lines.append(f"| {model} | {workers} | {cache} | {r['wall']:.1f} | {rate:.3g} | "
                     f"{rate / base[(model, cache)]:.2f}x | {r['compile']:.1f} | "
                     f"{r['merge']:.3f} |")
    lines += ["", "<!-- workers:end -->"]
    publish("workers", lines)


if __name__ == "__main__":
    main()
