"""A finished sweep extended to a longer run (`jshear.sweep(..., extend=True)`) is the
sweep of the longer length run in one go, bit for bit (records, frames, the last state),
with the extension recorded; a sweep it can't go on from is refused, saying what
differs, and its file is left as it was, also where the extension is stopped at any
point of its writes."""

import shutil

import h5py
import numpy as np
import pytest
from conftest import DEM_SMALL
from helpers import assert_same_result

import jshear
from jshear import cli
from jshear.io import commits

MESO = dict(delta=[0.1, 0.5], seeds=2, L=20, burn_in=100, series=("stress", "n_sb"),
            progress=False)


def _checkpoint(path) -> dict:
    with h5py.File(path, "r") as f:
        return {name: f["checkpoint"][name][()] for name in f["checkpoint"]}


# The DEM's neighbour list (its rows, and the history held per listed pair) is made
# afresh from a stored state, so its layout may differ from the uninterrupted run's; its
# contents may not: the same histories, as each member's set of (xi_x, xi_z) pairs.
LISTED = ("partner", "xi")


def _histories(xi) -> list:
    """Per member, the nonzero pair histories `[2, P]` as sorted rows."""
    out = []
    for member in xi:
        rows = member.T[np.any(member.T != 0, axis=1)]
        out.append(rows[np.lexsort(rows.T[::-1])])
    return out


def _assert_same_file(a, b):
    """Two sweep files hold the same finished sweep, last state included."""
    assert_same_result(jshear.load(a), jshear.load(b))
    first, second = _checkpoint(a), _checkpoint(b)
    assert sorted(first) == sorted(second)
    for name in first:
        if name not in LISTED:
            np.testing.assert_array_equal(first[name], second[name], err_msg=f"checkpoint {name}")
    if "xi" in first:
        for x, y in zip(_histories(first["xi"]), _histories(second["xi"])):
            np.testing.assert_array_equal(x, y, err_msg="checkpoint xi, by pair")


@pytest.fixture(scope="module")
def meso_long(tmp_path_factory):
    """One meso sweep of 1100 steps (1000 records in 10 blocks), in one go."""
    path = tmp_path_factory.mktemp("extension") / "long.h5"
    jshear.sweep("meso", steps=1100, n_blocks=10, out=path, **MESO)
    return path


def _short(tmp_path, steps=600, n_blocks=5, name="short.h5", **kw):
    path = tmp_path / name
    jshear.sweep("meso", steps=steps, n_blocks=n_blocks, out=path, **dict(MESO, **kw))
    return path


def test_meso_extension_equals_one_long_sweep_and_is_recorded(tmp_path, meso_long):
    path = _short(tmp_path)
    res = jshear.sweep("meso", steps=1100, out=path, extend=True, **MESO)  # n_blocks kept: 10
    assert res.complete and res.params["n_blocks"] == 10
    _assert_same_file(path, meso_long)
    (entry,) = res.extensions
    assert (entry["length_param"], entry["extended_from"], entry["extended_to"]) == ("steps", 600, 1100)
    assert (entry["from_records"], entry["to_records"], entry["from_blocks"],
            entry["to_blocks"]) == (500, 1000, 5, 10)
    assert jshear.load(path).extensions == res.extensions
    assert jshear.load(meso_long).extensions == ()
    # Asked again, the finished longer sweep is loaded, not extended again.
    again = jshear.sweep("meso", steps=1100, out=path, extend=True, **MESO)
    assert again.extensions == res.extensions


@pytest.mark.heavy
def test_dem_extended_twice_equals_one_long_sweep(tmp_path, dem_small_file):
    """Twice (1 -> 2 -> 3 time units), with frames, pressure control and the near list:
    every member goes on from its stored state as one 3-unit sweep does."""
    kw = dict(DEM_SMALL, vw=[0.1, 1.0], seeds=2, frames=True, packings=dem_small_file)
    del kw["duration"], kw["n_blocks"]
    one = tmp_path / "one.h5"
    jshear.sweep("dem", duration=3.0, n_blocks=6, out=one, **kw)
    path = tmp_path / "extended.h5"
    jshear.sweep("dem", duration=1.0, n_blocks=2, out=path, **kw)
    jshear.sweep("dem", duration=2.0, out=path, extend=True, **kw)
    res = jshear.sweep("dem", duration=3.0, n_blocks=6, out=path, extend=True, **kw)
    _assert_same_file(path, one)
    assert [(e["extended_from"], e["extended_to"]) for e in res.extensions] == [(1.0, 2.0),
                                                                              (2.0, 3.0)]
    assert res.frames["time"].shape == (7,)


@pytest.mark.parametrize("change, match", [
    (dict(L=24), r"other parameters \(.*L: file 20, asked 24.*only steps"),
    (dict(steps=400), "must be longer"),
    (dict(steps=1100, n_blocks=7), "n_blocks = 7 splits the records into blocks other than "
                                   "the finished sweep's 5.*give 10 \\(blocks of 100"),
    (dict(steps=1150), "1050 records are not a whole number of the file's blocks of 100"),
])
def test_an_extension_other_than_the_file_is_refused_and_leaves_it(tmp_path, change, match):
    path = _short(tmp_path)
    before = jshear.load(path)
    kw = dict(MESO, **{k: v for k, v in change.items() if k in MESO})
    args = {k: v for k, v in change.items() if k not in MESO}
    with pytest.raises(ValueError, match=match):
        jshear.sweep("meso", out=path, extend=True, **dict(kw, **args))
    assert_same_result(before, jshear.load(path))
    assert not (tmp_path / "short.h5.commits").exists()


def test_extension_refusals_name_what_to_do(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        jshear.sweep("meso", steps=1100, out=tmp_path / "none.h5", extend=True, **MESO)
    with pytest.raises(ValueError, match="is not given"):
        jshear.sweep("meso", steps=1100, extend=True, **MESO)
    with pytest.raises(ValueError, match="extend"):
        jshear.sweep("meso", steps=1100, out=tmp_path / "x.h5", extend="yes", **MESO)
    with pytest.raises(ValueError, match="one process"):
        jshear.sweep("meso", steps=1100, out=tmp_path / "x.h5", extend=True, workers=2, **MESO)
    unfinished = tmp_path / "unfinished.h5"
    jshear.sweep("meso", steps=600, n_blocks=5, out=unfinished, max_chunks=2, **MESO)
    with pytest.raises(ValueError, match="unfinished sweep.*finish it first"):
        jshear.sweep("meso", steps=1100, out=unfinished, extend=True, **MESO)
    # Blocks of 100 records whose last chunk (chunk_blocks 2 of 5 blocks) is not whole.
    halves = _short(tmp_path, name="halves.h5", chunk_blocks=2)
    with pytest.raises(ValueError, match="whole chunks"):
        jshear.sweep("meso", steps=1100, out=halves, extend=True,
                     **dict(MESO, chunk_blocks=2))
    # A file without its last state (as merged from parts).
    merged = _short(tmp_path, name="merged.h5")
    with h5py.File(merged, "a") as f:
        del f["checkpoint"]
    with pytest.raises(ValueError, match="keeps no last state.*extend each part's file"):
        jshear.sweep("meso", steps=1100, out=merged, extend=True, **MESO)
    # Uneven blocks (333 or 334 records): no n_blocks keeps them.
    uneven = _short(tmp_path, steps=1101, n_blocks=3, name="uneven.h5")
    with pytest.raises(ValueError, match="blocks hold 333-334 records each.*uneven"):
        jshear.sweep("meso", steps=2101, out=uneven, extend=True, **MESO)


def test_an_extension_stopped_at_any_point_of_its_writes_goes_on(tmp_path, meso_long):
    """Stopped at each named point of the extension's first writes (the commits made of
    the finished file, its state, the header renamed over it), the file is the finished
    shorter sweep or the longer one in progress, and the same call again ends as one long
    sweep, bit for bit."""
    first = _short(tmp_path, name="first.h5")
    names = []
    probe = tmp_path / "probe.h5"
    shutil.copy(first, probe)
    with commits.fault_hook(names.append):
        jshear.sweep("meso", steps=1100, out=probe, extend=True, max_chunks=1, **MESO)
    opening = names[:next(i for i, n in enumerate(names) if "commit-000007" in n)]
    assert any("probe.h5:" in n for n in opening) and len(opening) > 10

    class Stop(BaseException):
        pass
    for i in range(len(opening)):
        path = tmp_path / f"stopped{i}.h5"
        shutil.copy(first, path)
        seen = []

        def stop(name):
            seen.append(name)
            if len(seen) > i:
                raise Stop(name)
        with commits.fault_hook(stop), pytest.raises(Stop):
            jshear.sweep("meso", steps=1100, out=path, extend=True, **MESO)
        left = jshear.load(path)
        assert (left.complete and left.n_recorded == 500) or (
            not left.complete and left.chunks_done == 5), (i, seen[-1])
        jshear.sweep("meso", steps=1100, out=path, extend=True, **MESO)
        _assert_same_file(path, meso_long)


def test_the_command_line_extends(tmp_path, meso_long, capsys):
    path = _short(tmp_path)
    argv = ["sweep", "meso", "--delta", "0.1", "0.5", "--seeds", "2", "--L", "20",
            "--burn-in", "100", "--series", "stress", "n_sb", "--no-progress",
            "--out", str(path), "--steps", "1100"]
    assert cli.main(argv) == 2
    assert "holds a sweep with other parameters" in capsys.readouterr().err
    assert cli.main(argv + ["--extend"]) == 0
    _assert_same_file(path, meso_long)
