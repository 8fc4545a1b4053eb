"""Job arrays without a Python scheduler: a sweep run as N parts (`part="K/N"`, one
process or machine each) and merged (`jshear merge`) is the single sweep, bit for bit."""


import h5py
import numpy as np
import pytest
from conftest import DEM_SMALL
from helpers import MESO, assert_same_result

import jshear
from jshear import cli
from jshear.dem import packings as jpackings
from jshear.dem.pairs import pair_capacity


def test_meso_parts_merge_to_the_single_sweep(tmp_path):
    whole = jshear.sweep("meso", out=tmp_path / "whole.h5", **MESO)
    paths = [tmp_path / f"part-{k}.h5" for k in (1, 2, 3)]
    for k, path in zip((3, 1, 2), [paths[2], paths[0], paths[1]]):  # any order
        part = jshear.sweep("meso", part=f"{k}/3", out=path, **MESO)
        assert len(part.seeds) in (1, 2)
    merged = jshear.merge([paths[1], paths[2], paths[0]], tmp_path / "merged.h5")
    assert_same_result(merged, whole)
    # The merged file is a finished sweep: the same call loads it, runs nothing.
    again = jshear.sweep("meso", out=tmp_path / "merged.h5", **MESO)
    assert_same_result(again, whole)


@pytest.mark.heavy
def test_dem_parts_merge_to_the_single_sweep(tmp_path, dem_small_file):
    kw = dict(DEM_SMALL, vw=[0.1, 1.0], seeds=2, packings=dem_small_file, duration=1.0,
              n_blocks=2, frames=True)
    whole = jshear.sweep("dem", **kw)
    for k in (1, 2):
        assert cli.main(["sweep", "dem", "--vw", "0.1", "1.0", "--seeds", "2", "--part",
                         f"{k}/2", "--packings", str(dem_small_file), "--n-grains", "60",
                         "--lx", "8", "--duration", "1.0", "--n-blocks", "2", "--frames",
                         "true", "--no-progress", "--out", str(tmp_path / f"p{k}.h5")]) == 0
    assert cli.main(["merge", str(tmp_path / "p1.h5"), str(tmp_path / "p2.h5"), "--out",
                     str(tmp_path / "dem.h5")]) == 0
    merged = jshear.load(tmp_path / "dem.h5")
    assert_same_result(merged, whole)
    for name in whole.frames:
        np.testing.assert_array_equal(merged.frames[name], whole.frames[name])
    # Its packings serve as any sweep file's.
    reused = jshear.sweep("dem", **dict(kw, packings=tmp_path / "dem.h5"))
    np.testing.assert_array_equal(reused.data["gap"], whole.data["gap"])

    # Part 2's rows grown by 4 slots, as a neighbour-list regrow in its preparation
    # leaves them: the merge widens part 1's to match and keeps both.
    with h5py.File(tmp_path / "p1.h5") as f:
        narrow = {k: f[f"packings/{k}"][()] for k in ("partner", "xi")}
        n_total = narrow["partner"].shape[-1] + f["packings/wall_x0"].shape[-1] * 2
    width = narrow["partner"].shape[1]
    with h5py.File(tmp_path / "p2.h5", "r+") as f:
        own = {k: f[f"packings/{k}"][()] for k in f["packings"].attrs["leaves"]}
        wide = jpackings.pad(own, {"partner": (width + 4, own["partner"].shape[-1]),
                                         "xi": own["xi"].shape[1:-1]
                                         + (pair_capacity(width + 4, own["partner"].shape[-1]),)})
        for k in ("partner", "xi"):
            del f[f"packings/{k}"]
            f[f"packings/{k}"] = wide[k]
    jshear.merge([tmp_path / "p1.h5", tmp_path / "p2.h5"], tmp_path / "grown.h5")
    with h5py.File(tmp_path / "grown.h5") as f:
        partner, xi = f["packings/partner"][()], f["packings/xi"][()]
    assert partner.shape[:2] == (2, width + 4)
    np.testing.assert_array_equal(partner[:1, :width], narrow["partner"])  # part 1's seed
    assert np.all(partner[:1, width:] == n_total)  # empty slots: the padding id
    np.testing.assert_array_equal(xi[:1, :, :narrow["xi"].shape[-1]], narrow["xi"])
    assert np.all(xi[:1, :, narrow["xi"].shape[-1]:] == 0)
    np.testing.assert_array_equal(partner[1:], wide["partner"])  # part 2's seed
    # Both seeds' packings are what their parts prepared: sheared, the single sweep.
    reused = jshear.sweep("dem", **dict(kw, packings=tmp_path / "grown.h5"))
    np.testing.assert_array_equal(reused.data["gap"], whole.data["gap"])


def test_merge_refuses_packings_it_cannot_widen(tmp_path):
    """Parts whose packings differ in shape, of a model that can't widen them: a clear
    error naming the files and the shapes, and no merged file (the packings are not
    dropped in silence)."""
    paths = [tmp_path / f"p{k}.h5" for k in (1, 2)]
    for k, path in enumerate(paths, 1):
        part = jshear.sweep("meso", part=f"{k}/2", out=path, **MESO)
        with h5py.File(path, "r+") as f:  # packings as a DEM part keeps them
            group = f.create_group("packings")
            group["rows"] = np.zeros((len(part.seeds), 6 + 2 * k, 3), np.int32)
            group["weights"] = np.ones((len(part.seeds), 2))
            group.attrs["leaves"] = np.asarray(["rows", "weights"], dtype=h5py.string_dtype())
            group.attrs["seeds"] = part.seeds
            group.attrs["meta"] = "{}"
    with pytest.raises(ValueError, match=r"packings differ in shape \(per seed: rows: \[8, 3\] "
                                         r"in '.*p1.h5', \[10, 3\] in '.*p2.h5'\) and the "
                                         r"'meso' model can't widen them"):
        jshear.merge(paths, tmp_path / "m.h5")
    assert not (tmp_path / "m.h5").exists() and not list(tmp_path.glob("m.h5*"))
    # The same shapes merge, side by side.
    with h5py.File(paths[1], "r+") as f:
        del f["packings/rows"]
        f["packings/rows"] = np.zeros((f["packings/weights"].shape[0], 8, 3), np.int32)
    jshear.merge(paths, tmp_path / "m.h5")
    with h5py.File(tmp_path / "m.h5") as f:
        assert f["packings/rows"].shape == (5, 8, 3)
        assert list(f["packings"].attrs["seeds"]) == [0, 1, 2, 3, 4]


def test_merge_refuses_what_does_not_make_one_sweep(tmp_path, capsys):
    paths = {}
    for k in (1, 2, 3):
        paths[k] = tmp_path / f"p{k}.h5"
        jshear.sweep("meso", part=f"{k}/3", out=paths[k], **MESO)
    other = tmp_path / "other.h5"
    jshear.sweep("meso", part="2/3", out=other, **dict(MESO, L=17))
    with pytest.raises(ValueError, match=r"parts 2/3 are missing"):
        jshear.merge([paths[1], paths[3]], tmp_path / "m.h5")
    with pytest.raises(ValueError, match=r"part 1/3 is given twice"):
        jshear.merge([paths[1], paths[1], paths[2], paths[3]], tmp_path / "m.h5")
    with pytest.raises(ValueError, match=r"is a part of another sweep .*L: file 16, asked 17"):
        jshear.merge([paths[1], other, paths[3]], tmp_path / "m.h5")
    whole = tmp_path / "whole.h5"
    jshear.sweep("meso", out=whole, **MESO)
    with pytest.raises(ValueError, match=r"is not a part of a sweep"):
        jshear.merge([whole], tmp_path / "m.h5")
    unfinished = tmp_path / "unfinished.h5"
    jshear.sweep("meso", part="2/3", out=unfinished, max_chunks=1, **MESO)
    with pytest.raises(ValueError, match=r"part 2/3 in .*unfinished.h5' is not finished"):
        jshear.merge([paths[1], unfinished, paths[3]], tmp_path / "m.h5")
    assert cli.main(["merge", str(paths[1]), "--out", str(tmp_path / "m.h5")]) == 2
    assert "parts 2/3, 3/3 are missing" in capsys.readouterr().err
    assert not (tmp_path / "m.h5").exists()


@pytest.mark.parametrize("part,match", [
    ("3/2", r"part must be 'K/N' with 1 <= K <= N, got '3/2'"),
    ("0/2", r"1 <= K <= N"),
    ("a/b", r"part must be 'K/N'"),
    ("1/9", r"the sweep has 5 seeds, so at most 5 parts"),
])
def test_bad_parts_are_refused(part, match):
    with pytest.raises(ValueError, match=match):
        jshear.sweep("meso", part=part, **MESO)


def test_a_part_file_says_which_part_it_is(tmp_path):
    path = tmp_path / "p.h5"
    res = jshear.sweep("meso", part="2/2", out=path, **MESO)
    np.testing.assert_array_equal(res.seeds, [3, 4])
    with h5py.File(path) as f:
        assert list(f.attrs["part"]) == [2, 2] and list(f.attrs["sweep_seeds"]) == [0, 1, 2, 3, 4]


def test_merge_refuses_a_timing_that_is_not_numbers(tmp_path):
    with pytest.raises(ValueError, match=r"timing must be a dict of names to numbers"):
        jshear.merge([tmp_path / "p1.h5"], tmp_path / "m.h5", timing={"workers": "two"})
