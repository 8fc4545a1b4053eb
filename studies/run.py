"""The paper-scale study's runs: DEM sweeps at the paper's cell (lx = 40,
3200 grains) and at lx = 20 (800 grains), a wall-roughness series, and the mesoscopic
model, each a resumable `jshear.sweep` into `studies/data/` (not in git).

Every call runs chunks until its time budget is spent, then stops; the next call
resumes where it stopped, so the study spreads over several sittings. After every chunk
it appends the chunk's cost to `studies/costs.jsonl` and rewrites the small summary
(`studies/summary.json`, `studies/summarise.py`), both kept in git.

Usage (one process on every core; the sweep members are spread over them):
    python studies/run.py --hours 2 meso walls dem20 dem40
    python studies/run.py --list
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import layout  # noqa: E402  (studies/layout.py)



def groups() -> dict:
    """Names on the command line that stand for several parts: a split part stands for
    its packings and its units."""
    names = list(layout.parts())
    out = {"walls": [n for n in names if n.startswith("walls")],
           "meso": [n for n in names if n.startswith("meso")]}
    for name in layout.SPLIT:
        if name in names:
            out[name] = [f"{layout.packings_part(name)}/packings"] + layout.units(name)
    # The open questions' parts.
    out["sizes"] = [n for name in layout.SIZES for n in out.get(name, [])]
    out["long"] = out.get("long20", []) + out.get("long40", [])
    out["meso_sizes"] = [f"meso{L}_gap{gap}" for L in layout.MESO_L for gap in (2, 0)
                         if f"meso{L}_gap{gap}" in names]
    return out


def expand(names: list) -> list:
    """The parts and units that names on the command line stand for. A group leaves out
    the units already finished in units.json, whose files a later sitting may lack; a
    unit named on its own runs, finished or not."""
    import summarise
    done = {name for name, entry in summarise.load(layout.UNITS).items() if entry.get("complete")}
    by_group = groups()
    out = []
    for name in names:
        if name not in by_group:
            out.append(name)
            continue
        left = [n for n in by_group[name] if n not in done]
        if len(left) < len(by_group[name]):
            print(f"{name}: {len(by_group[name]) - len(left)} of its units are finished in "
                  "units.json and are not run again (name one to rerun it)", flush=True)
        out += left
    return out


def readable(path: str) -> bool:
    import h5py
    try:
        with h5py.File(path, "r"):
            return True
    except OSError:
        return False


def finished(path: str) -> bool:
    import h5py
    if not (os.path.exists(path) and readable(path)):
        return False
    with h5py.File(path, "r") as f:
        return bool(f.attrs.get("complete", False))


def run_part(name: str, deadline: float) -> bool | None:
    """Chunks of one part until it is complete (True) or the deadline has passed
    (False). A unit is not started, or not gone on with (None), where its chunks
    measured so far, in this sitting or an earlier one, say that it would not finish by
    the deadline: what a sitting leaves unfinished of a unit is lost with its data
    folder, and the next unit may fit."""
    import jshear
    model, kwargs, _ = layout.parts()[name]
    path = layout.path_of(name)
    if name.endswith("/packings"):
        if keep_packings(path):
            return True
    elif not fits(name, path, kwargs["n_blocks"], deadline):
        return None
    extend = start_from_base(name, path)
    while time.time() < deadline:
        start = time.time()
        res = jshear.sweep(model, out=path, max_chunks=1, progress=False, extend=extend,
                           **kwargs)
        wall = time.time() - start
        record = dict(part=name, wall_s=round(wall, 2), complete=bool(res.complete),
                      n_recorded=int(res.n_recorded), members=int(res.data["stress"].shape[0]
                                                                  * res.data["stress"].shape[1]),
                      timing={k: round(float(v), 3) for k, v in res.timing.items()
                              if isinstance(v, (int, float))},
                      devices=len(jshear.run.devices.resolve("auto")), when=time.strftime("%FT%T"))
        with open(layout.COSTS, "a") as f:
            f.write(json.dumps(record) + "\n")
        print(json.dumps(record), flush=True)
        if not name.endswith("/packings") and (res.complete or layout.part_of(name) is None
                                               or time.time() >= deadline):
            summarise_part(name, res)
        if res.complete:
            if name.endswith("/packings"):
                keep_packings(path)
            return True
        if not fits(name, path, kwargs["n_blocks"], deadline):
            return None   # its file stays, for a longer call on this machine
    return False


def start_from_base(name: str, path: str) -> bool:
    """Whether a unit goes on from a finished shorter unit (`layout.EXTENDS`): its file,
    where it has none yet, a copy of the base part's finished unit of the same v_w, when
    that is at hand; the first chunk then extends it (else the unit runs from its start,
    to the same records)."""
    part = layout.part_of(name)
    if part not in layout.EXTENDS:
        return False
    base = layout.path_of(name.replace(part, layout.EXTENDS[part], 1))
    if not os.path.exists(path) and finished(base):
        shutil.copy2(base, path)
        print(f"{name}: goes on from {os.path.basename(base)}", flush=True)
    return os.path.exists(path)


def fits(name: str, path: str, n_blocks: int, deadline: float) -> bool:
    """Whether a unit of a split part would finish by the deadline, as far as its
    chunks so far (`remaining_s`) tell; a whole part always goes on."""
    if layout.part_of(name) is None:
        return True
    need = remaining_s(name, path, n_blocks)
    if need is None or time.time() + need <= deadline:
        return True
    print(f"{name}: not started or gone on with; it needs ~{need / 60:.0f} more min (from its chunks so far, or "
          f"the cheapest unit's), {(deadline - time.time()) / 60:.0f} min are left", flush=True)
    return False


OWN_CHUNKS = 3   # a unit's own chunks that outweigh its first, compiling one


def remaining_s(name: str, path: str, n_blocks: int) -> float | None:
    """Wall seconds a unit needs to its end: its chunks left (one block each) times the
    median wall time of its chunks in costs.jsonl once it has run `OWN_CHUNKS`; before
    that, that of the cheapest unit of its part that has run, itself included (a guess
    from below: faster v_w cost more, and a sitting's first chunk carries its
    compilation, 27 s against 18 s at H ~ 160); None before any has."""
    import h5py
    from jshear.io.read import progress_of
    walls = {}
    for r in layout.read_costs():
        if layout.part_of(r["part"]) == layout.part_of(name) and not r["part"].endswith("/packings"):
            walls.setdefault(r["part"], []).append(r["wall_s"])
    if not walls:
        return None
    own = walls.get(name, [])
    chunk = np.median(own) if len(own) >= OWN_CHUNKS else min(map(np.median, walls.values()))
    done = 0
    if os.path.exists(path) and readable(path):
        # A running sweep's file is a header over its commits (format 3): its chunk count
        # is its last committed state's, not an attribute of the header.
        with h5py.File(path, "r") as f:
            done = int(progress_of(f)[0]["chunks_done"])
    return float(chunk) * (n_blocks - done)


def keep_packings(path: str) -> bool:
    """Whether a split part's packings are ready: prepared in this sitting, or in an
    earlier one and kept in git (KEPT), so that every sitting's units shear the same
    packings (a preparation on another machine could differ in its last bits) and none
    prepares them again (443-877 s of both cores at lx = 40, as measured)."""
    kept = os.path.join(layout.KEPT, os.path.basename(path))
    if not finished(path) and os.path.exists(kept):
        shutil.copy2(kept, path)
    if not finished(path):
        return False
    if not os.path.exists(kept):
        os.makedirs(layout.KEPT, exist_ok=True)
        strip_to_packings(path, kept + ".tmp")
        os.replace(kept + ".tmp", kept)
    return True


def strip_to_packings(path: str, out: str) -> None:
    """A sweep file's attributes and /packings alone, compressed (lx = 40: 8.3 MB ->
    the size kept in git), which serves as `packings=` as the whole file does."""
    import h5py
    with h5py.File(path, "r") as src, h5py.File(out, "w") as dst:
        dst.attrs.update(src.attrs)
        group = dst.create_group("packings")
        group.attrs.update(src["packings"].attrs)
        for key, data in src["packings"].items():
            group.create_dataset(key, data=data[()], compression="gzip", compression_opts=9,
                                 shuffle=True)


def summarise_part(name, res) -> None:
    """The summary after a chunk. summarise.py is read again when its file has changed
    since, so that it can be mended while a study runs; an error in it is reported
    without stopping the runs."""
    import importlib
    import traceback
    try:
        import summarise
        if os.path.getmtime(summarise.__file__) != summarise.MTIME:
            summarise = importlib.reload(summarise)
        summarise.summarise_part(name, res)
    except Exception:  # noqa: BLE001 - the runs go on; the summary can be redone
        traceback.print_exc()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("parts", nargs="*", help="parts to run, in order (or: walls, meso, dem40)")
    ap.add_argument("--hours", type=float, default=1.0, help="stop after this wall time "
                    "(the chunk in flight finishes)")
    ap.add_argument("--list", action="store_true", help="list the parts and stop")
    args = ap.parse_args(argv)
    if args.list:
        for name, (model, kw, discard) in layout.parts().items():
            print(name, model, kw, f"discard={discard}")
        return 0
    import jshear
    jshear.use_cpu_devices("auto")
    sys.path.insert(0, layout.HERE)
    os.makedirs(layout.DATA, exist_ok=True)
    names = expand(args.parts)
    unknown = [n for n in names if n not in layout.parts()]
    if unknown:
        ap.error(f"unknown part {unknown[0]!r}; parts are {', '.join(layout.parts())}")
    deadline = time.time() + 3600 * args.hours
    failed = []
    for name in names:
        try:
            outcome = run_part(name, deadline)
        except jshear.SimulationError as err:
            # A part's physics blew up (the status flags): say so and go on with the
            # others; its file keeps the chunks before the failing one.
            print(f"{name}: failed, not finished: {err}", flush=True)
            failed.append(name)
            continue
        if outcome is False:
            print(f"stopped in {name} at the time budget; rerun to resume", flush=True)
            break
    if failed:
        print(f"failed: {', '.join(failed)}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
