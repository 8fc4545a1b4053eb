"""Where one DEM record interval's time goes, per compiled XLA operation (a profiling aid,
not a benchmark table).

Runs one record interval (`program.record_fn`, ~250 steps) of one member of
`benchmarks/dem.py`'s sheared packing under `jax.profiler` on one core, then prints the
operations that run in every step, by time, each with its output shape and the jshear
source lines it was compiled from (from the optimised HLO's stack frames). The profiler
adds ~0.3 us to each operation: read the times relative to each other.

    python benchmarks/dem_trace.py [800|3200] [--top 40]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from dem import ONE_CORE_XLA, SCENES  # noqa: E402

SOURCES = ("step.py", "pairs.py", "records.py", "geometry.py", "contact.py", "observables.py")


def source_lines(hlo: str):
    """{instruction name: (output shape, [jshear file:function:line, ...])}."""
    def table(head, tail, pattern):
        return re.findall(pattern, hlo.split(head)[1].split(tail)[0], re.M)
    files = dict(table("FileNames", "FunctionNames", r'^(\d+) "([^"]*)"'))
    funcs = dict(table("FunctionNames", "FileLocations", r'^(\d+) "([^"]*)"'))
    locs = {a: (os.path.basename(files[f]), funcs[g], line) for a, f, g, line in table(
        "FileLocations", "StackFrames",
        r"^(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)")}
    frames = {a: (loc, parent) for a, loc, parent in re.findall(
        r"^(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)", hlo.split("StackFrames")[1],
        re.M)}

    def where(frame):
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            loc, frame = frames[frame]
            name, func, line = locs[loc]
            if name in SOURCES:
                out.append(f"{name[:-3]}:{func.split('.')[-1]}:{line}")
        return out[:2]
    found = {}
    for line in hlo.split("\n"):
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+) ", line)
        if m:
            frame = re.search(r"stack_frame_id=(\d+)", line)
            found[m.group(1)] = (m.group(2), where(frame.group(1)) if frame else [])
    return found


def trace(n_grains, lx, top):
    import jax
    import jax.numpy as jnp

    from dem import prepare
    prog, carry, _ = prepare(n_grains, lx, "float64")
    vw = jnp.ones((1,), jnp.float64)
    f = jax.jit(lambda c: jax.lax.scan(lambda c, _: prog.record_fn(c, vw), c, length=1)[0])
    jax.block_until_ready(f(carry))
    ops = source_lines(f.lower(carry).compile().as_text())
    with tempfile.TemporaryDirectory(prefix="jshear-trace-") as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            jax.block_until_ready(f(carry))
        (path,) = glob.glob(f"{folder}/**/perfetto_trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in ops:
            total[e["name"]] += e["dur"]
            count[e["name"]] += 1
    steps = prog.steps_per_record
    every_step = {k: v for k, v in total.items() if count[k] >= 0.7 * steps}
    print(f"{n_grains} grains, one record interval of {steps} steps, one core; "
          f"us per step (profiled) of the {len(every_step)} operations run in every step, "
          f"{sum(every_step.values()) / steps:.1f} us in all:")
    for name, us in sorted(every_step.items(), key=lambda kv: -kv[1])[:top]:
        shape, where = ops[name]
        print(f"{us / steps:7.2f}  {name:38s} {shape[:26]:26s} {', '.join(where)}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("grains", nargs="?", type=int, default=800, choices=[n for n, _ in SCENES])
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    lx = dict(SCENES)[args.grains]
    if args.worker:
        trace(args.grains, lx, args.top)
        return
    env = dict(os.environ, XLA_FLAGS=ONE_CORE_XLA)
    subprocess.run(["taskset", "-c", "0", sys.executable, os.path.abspath(__file__),
                    str(args.grains), "--top", str(args.top), "--worker"], env=env, check=True)


if __name__ == "__main__":
    import jshear
    with jshear.x64():  # it calls jshear's lower-level functions in float64
        main()
