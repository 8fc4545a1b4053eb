"""The study's own work with today's code: the first chunks of lx = 40 units (3200 grains,
4 seeds, the study's settings: studies/run.py's DEM) at v_w = 0.1 and 10, both cores as
two devices, from the study's kept packings, against the same chunks' wall times in
studies/costs.jsonl (run by the code of that sitting). Each unit sweeps into a temporary
folder, one chunk a call as the study runner does; the first chunk's compile is counted
apart (as costs.jsonl's first chunks counted theirs).

    python benchmarks/study_chunks.py [--chunks 5] [--publish]

--publish writes the "study-chunks" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
STUDIES = os.path.join(HERE, "..", "studies")
sys.path.insert(0, HERE)
sys.path.insert(0, STUDIES)
SECTION = "study-chunks"
UNITS = ("dem40/vw0.1", "dem40/vw10")


def stored_walls(name: str, k: int) -> list:
    """The wall seconds of the first k chunks of a unit in studies/costs.jsonl."""
    rows = [json.loads(line) for line in open(os.path.join(STUDIES, "costs.jsonl"))]
    return [r["wall_s"] for r in rows if r["part"] == name][:k]


def run_unit(name: str, k: int, folder: str) -> dict:
    import jshear
    import layout as study
    model, kwargs, _ = study.parts()[name]
    kept = os.path.join(study.KEPT, os.path.basename(study.path_of(f"{name.split('/')[0]}"
                                                                   "/packings")))
    packings = os.path.join(folder, os.path.basename(kept))
    shutil.copy2(kept, packings)
    kwargs = dict(kwargs, packings=packings)
    out = os.path.join(folder, name.replace("/", "_") + ".h5")
    walls, timings = [], []
    for _ in range(k):
        start = time.time()
        res = jshear.sweep(model, out=out, max_chunks=1, progress=False, **kwargs)
        walls.append(time.time() - start)
        timings.append({key: float(v) for key, v in res.timing.items()
                        if isinstance(v, (int, float))})
    return dict(walls=walls, timing=timings[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--publish", action="store_true")
    args = ap.parse_args()
    import jshear
    jshear.use_cpu_devices("auto")
    from meso import machine, publish
    load_before = os.getloadavg()[0]
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        for name in UNITS:
            results[name] = run_unit(name, args.chunks, folder)
            print(name, results[name]["walls"], flush=True)
    lines = [f"<!-- {SECTION}:start -->",
             "## The study's chunks with today's code (`python benchmarks/study_chunks.py`)",
             "", f"Machine: {machine()}; both cores as two devices, the study's settings "
             "(studies/run.py: 3200 grains, lx = 40, 4 seeds, skin 0.6, max_neighbors 12, "
             "sample_every 0.1, one chunk = one of 60 blocks), from its kept packings; "
             f"the first {args.chunks} chunks of each unit, one sweep call a chunk. Stored: "
             "the same chunks in studies/costs.jsonl (the code of 2026-12-15/16). Load "
             f"average (1 min): {load_before:.2f} before, {os.getloadavg()[0]:.2f} after.",
             "", "| unit | chunk walls now (s) | stored (s) | median now | median stored | "
             "stored / now |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        stored = stored_walls(name, args.chunks)
        now_m, old_m = float(np.median(r["walls"][1:])), float(np.median(stored[1:]))
        lines.append(f"| {name} | {', '.join(f'{w:.1f}' for w in r['walls'])} | "
                     f"{', '.join(f'{w:.1f}' for w in stored)} | {now_m:.1f} | {old_m:.1f} | "
                     f"{old_m / now_m:.2f} |")
    lines += ["", "Medians leave out the first chunk (its compile).", "",
              f"<!-- {SECTION}:end -->"]
    if args.publish:
        publish(SECTION, lines)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
