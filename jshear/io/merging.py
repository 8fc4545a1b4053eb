"""Joining the part files of a sweep (`sweep(..., part="K/N")`) into one sweep file
(`merge`), equal to the one a single sweep of all seeds writes."""

from __future__ import annotations

import json
import os
import time
from typing import Iterable

import h5py
import numpy as np

from jshear import models
from jshear.io import commits
from jshear.io import lock
from jshear.io.layout import FilePath, py, read_leaves
from jshear.io.read import describe_difference, load, open_sweep_file
from jshear.io.store import check_out
from jshear.result import Result

_SEED_AXIS = 1  # of series, blocks and frames: [P, S, ...]


def _part_of(path):
    """(identity without seeds, part (K, N), sweep seeds, seeds, complete) of a part file."""
    with open_sweep_file(path) as f:
        if "part" not in f.attrs:
            raise ValueError(f"{path!r} is not a part of a sweep (it was not run with part='K/N')")
        identity = json.loads(str(f.attrs["identity"]))
        seeds = identity.pop("seeds")
        return (identity, tuple(int(v) for v in f.attrs["part"]),
                tuple(int(s) for s in f.attrs["sweep_seeds"]), seeds, bool(f.attrs["complete"]))


def merge(paths: Iterable[FilePath], out: FilePath, *, overwrite: bool = False,
          timing: dict | None = None) -> Result:
    """Join the files of the N parts of a sweep (`sweep(..., part="K/N")`) into one sweep
    file, equal to the one a single sweep of all seeds writes: records, block sums,
    frames and packings side by side along the seed axis, timing summed (and the
    merge's own seconds, `merge_s`). The merged file
    is complete and loads as any other; it keeps no checkpoint (there is nothing left to
    run). Where a part's neighbour rows grew in its preparation (the DEM), the model
    widens the other parts' packings to match (its `pad_packings`): packings are never
    left out. Nothing is written at `out` unless the merge succeeds.

    Args:
      paths: the part files, in any order.
      out: the merged sweep file.
      overwrite: replace an existing file at `out`.
      timing: entries added to the merged file's timing (the workers' wall time).

    Returns:
      The merged sweep's Result (`load(out)`).

    Raises:
      ValueError: parts of different sweeps, a part missing or given twice, a part not
        finished (naming the files and the parts), or packings of shapes that the model
        can't widen to one (naming the files and the shapes).
      SweepLocked: another process writes `out`.
    """
    start = time.perf_counter()
    part_paths = [os.fspath(p) for p in paths]
    if not part_paths:
        raise ValueError("merge needs the part files of one sweep")
    if timing is not None and not (isinstance(timing, dict) and all(
            isinstance(k, str) and isinstance(v, (int, float)) for k, v in timing.items())):
        raise ValueError(f"timing must be a dict of names to numbers (e.g. "
                         f"{{'workers': 2}}), got {timing!r}")
    out_path = check_out(out)
    if out_path is None:
        raise ValueError("out: merge needs a file path for the merged sweep, got None")
    with lock.hold(out_path):  # one writer of out
        if os.path.exists(out_path) and not overwrite:
            raise ValueError(f"out={out_path!r} exists; choose another path or pass overwrite=True")
        ordered, identity = _ordered_parts(part_paths)
        files = [h5py.File(p, "r") for p in ordered]
        try:
            commits.write_file(out_path, lambda g: _write_merged(
                files, g, identity, timing or {}, start), what="the merged sweep file")
        finally:
            for f in files:
                f.close()
        return load(out_path)


def _ordered_parts(part_paths: list[str]) -> tuple[list[str], dict]:
    """The part files in the order of their parts, and the whole sweep's identity; or
    an error saying why they aren't the finished parts of one sweep."""
    parts = [(p, _part_of(p)) for p in part_paths]
    first = part_paths[0]
    identity, (_, n), sweep_seeds, _, _ = parts[0][1]
    for p, (ident, (k, n_p), all_seeds, _, _) in parts:
        if ident != identity or n_p != n or all_seeds != sweep_seeds:
            why = describe_difference(dict(identity, seeds=list(sweep_seeds)),
                                      dict(ident, seeds=list(all_seeds)))
            raise ValueError(f"{p!r} is a part of another sweep than {first!r} ({why}; parts "
                             f"{n_p} and {n})")
    by_k: dict[int, str] = {}
    seeds_of: dict[int, list] = {}
    for p, (_, (k, _), _, part_seeds, complete) in parts:
        if k in by_k:
            raise ValueError(f"part {k}/{n} is given twice: {by_k[k]!r} and {p!r}")
        if not complete:
            raise ValueError(f"part {k}/{n} in {p!r} is not finished: run its command again "
                             f"to resume it, then merge")
        by_k[k], seeds_of[k] = p, part_seeds
    missing = [k for k in range(1, n + 1) if k not in by_k]
    if missing:
        raise ValueError(f"parts {', '.join(f'{k}/{n}' for k in missing)} are missing (given: "
                         f"{', '.join(f'{k}/{n}' for k in sorted(by_k))})")
    seeds = [s for k in range(1, n + 1) for s in seeds_of[k]]
    if tuple(seeds) != sweep_seeds:
        raise ValueError(f"the parts hold seeds {seeds}, not the sweep's {list(sweep_seeds)}")
    return [by_k[k] for k in range(1, n + 1)], dict(identity, seeds=list(sweep_seeds))


def _write_merged(files, g, identity: dict, extra_timing: dict, start: float):
    f0 = files[0]
    for key, value in f0.attrs.items():
        if key not in ("part", "sweep_seeds"):
            g.attrs[key] = value
    g.attrs["identity"] = json.dumps(identity, sort_keys=True)
    g.attrs["seeds"] = np.asarray(identity["seeds"])
    g.attrs["complete"] = True
    for name in (str(f0.attrs["param_name"]), "time"):
        g[name] = f0[name][()]
    g["seeds"] = np.asarray(identity["seeds"])
    for group in ("series", "blocks", "frames"):
        if group not in f0:
            continue
        out = g.create_group(group)
        for key, value in f0[group].attrs.items():
            out.attrs[key] = value
        for name in f0[group]:
            if name in ("count", "start_time", "time"):  # the same in every part
                out[name] = f0[f"{group}/{name}"][()]
            else:
                out[name] = np.concatenate([f[f"{group}/{name}"][()] for f in files],
                                           axis=_SEED_AXIS)
    if "packings" in f0:
        _write_merged_packings(files, g, identity)
    timing = g.create_group("timing")
    totals: dict[str, float | int] = {}
    for f in files:  # seconds and work add up; a time span is the longest part's
        for key, value in f["timing"].attrs.items():
            value = py(value)
            totals[key] = (max(totals.get(key, value), value) if key.endswith("_time_units")
                           else totals.get(key, 0) + value)
    timing.attrs.update({**totals, **extra_timing, "merge_s": time.perf_counter() - start})


def _packing_leaves(f: h5py.File) -> dict[str, np.ndarray]:
    """A part's saved packings as {leaf name: [S, ...]} (format 1: names "0", "1", ...)."""
    if "packings" not in f:
        raise ValueError(f"{f.filename!r} holds no prepared packings, where the other parts "
                         f"of its sweep do: the file is damaged; run the part again")
    saved = read_leaves(f["packings"])
    return saved if isinstance(saved, dict) else {str(i): x for i, x in enumerate(saved)}


def _write_merged_packings(files: list[h5py.File], g: h5py.File, identity: dict) -> None:
    """The parts' packings side by side along the seed axis. Parts of one sweep hold
    packings of the same shapes, except where a part's neighbour rows grew during its
    preparation (the DEM's `partner` rows and the history sized by them): those leaves
    are widened to the widest part's by the model's `pad_packings(leaves, shapes)` (a
    part's leaves `{name: [S, ...]}`, the trailing shapes wanted), which adds only empty
    rows, so that every seed's packing stays what its part prepared.

    Raises:
      ValueError: the shapes differ and the model can't widen them (naming the files
        and the shapes), or the parts' packings hold different leaves.
    """
    f0 = files[0]
    leaves = [_packing_leaves(f) for f in files]
    names = list(leaves[0])
    layout = "leaves" if "leaves" in f0["packings"].attrs else "n_leaves"
    for f, lv in zip(files[1:], leaves[1:]):
        if list(lv) != names:
            raise ValueError(f"the packings of {f.filename!r} hold the leaves {list(lv)}, those "
                             f"of {f0.filename!r} {names}: not parts of one sweep")

    def differing() -> dict[str, list[tuple[int, ...]]]:
        return {k: [tuple(lv[k].shape[1:]) for lv in leaves] for k in names
                if len({lv[k].shape[1:] for lv in leaves}) > 1}
    shapes = differing()
    if shapes:
        model = str(f0.attrs["model"])
        pad = models.lookup(model, "pad_packings")
        ranks_agree = all(len(set(map(len, s))) == 1 for s in shapes.values())
        if pad is None or not callable(pad) or layout != "leaves" or not ranks_agree:
            detail = "; ".join(
                f"{k}: " + ", ".join(f"{list(s)} in {f.filename!r}" for s, f in zip(shp, files))
                for k, shp in shapes.items())
            why = (f"the {model!r} model can't widen them (it has no pad_packings)"
                   if pad is None or not callable(pad) else
                   "they are of format version 1, which can't be widened"
                   if layout != "leaves" else "their ranks differ")
            raise ValueError(f"merge: the parts' packings differ in shape (per seed: {detail}) "
                             f"and {why}; merging would lose them. Rerun the parts with "
                             f"rows wide enough for every seed (e.g. a larger max_neighbors)")
        target = {k: tuple(max(dims) for dims in zip(*shp)) for k, shp in shapes.items()}
        for i, lv in enumerate(leaves):
            want = {k: t for k, t in target.items() if lv[k].shape[1:] != t}
            if want:
                widened = pad(lv, want)
                leaves[i] = {k: np.asarray(widened[k]) for k in names}
        left = differing()
        if left:
            raise ValueError(f"merge: the {model!r} model's pad_packings left the packings' "
                             f"shapes unequal: {left}")
    pk = g.create_group("packings")
    for k in names:
        pk.create_dataset(k, data=np.concatenate([lv[k] for lv in leaves]))
    if layout == "leaves":
        pk.attrs["leaves"] = np.asarray(names, dtype=h5py.string_dtype())
    else:
        pk.attrs["n_leaves"] = len(names)
    pk.attrs["seeds"] = np.asarray(identity["seeds"])
    pk.attrs["meta"] = f0["packings"].attrs["meta"]
