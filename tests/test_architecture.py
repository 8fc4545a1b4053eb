"""Structure: no import cycles, the model registry and protocol (a third model in tests/),
the shared Program plan of blocks and chunks, the file layout's versions, and the
refusals a new user meets before anything runs."""

import ast
import pathlib
import shutil
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from conftest import DEM_SMALL

from helpers import assert_same_result, find_cycle, import_graph

import jshear
import toy_model
from jshear import _moved, cli, models
from jshear.run import options
from jshear.run.program import Program, SweepOptions

PACKAGE = pathlib.Path(jshear.__file__).parent
DATA = pathlib.Path(__file__).parent / "data"


# --- import cycles -------------------------------------------------------------------

def test_no_import_cycles_among_jshear_modules():
    graph = import_graph(PACKAGE.parent, PACKAGE)
    assert "jshear.dem.step" in graph and "jshear.run.driver" in graph
    assert "jshear.run.program" in graph["jshear.run.driver"]  # the reader sees real edges
    assert find_cycle(graph) is None, find_cycle(graph)


def test_runner_files_and_analysis_name_no_model():
    """The runner (jshear/run/), the sweep file's package, the command line and the
    analysis know models only through their protocol: no model's name or module."""
    files = [PACKAGE / f"{module}.py" for module in ("cli", "plan", "plots", "result")]
    files += sorted((PACKAGE / "run").glob("*.py")) + sorted((PACKAGE / "io").glob("*.py"))
    for path in files:
        module = path.name
        text = path.read_text()
        tree = ast.parse(text)
        strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
                   and isinstance(n.value, str)}
        assert not strings & {"dem", "meso", "vw", "delta"}, (module, strings & {"dem", "meso"})
        imports = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        assert not [m for m in imports if m.startswith(("jshear.dem", "jshear.meso"))], module


# --- a third model -------------------------------------------------------------------

@pytest.fixture()
def toy():
    models.register("toy", toy_model.MODEL)
    yield toy_model.MODEL
    models.unregister("toy")


TOY = dict(a=[0.0, 0.8], seeds=3, steps=3000, burn_in=300, n_blocks=6, progress=False)


def test_third_model_sweeps_resumes_and_plans(toy, tmp_path):
    full = jshear.sweep("toy", **TOY)
    assert full.model == "toy" and full.complete and full.param_name == "a"
    np.testing.assert_array_equal(full.a, [0.0, 0.8])
    # The AR(1) process's stationary variance, within 5 standard errors.
    expected = 1.0 / (1.0 - np.array([0.0, 0.8]) ** 2)
    assert np.all(np.abs(full.mean("x2") - expected) < 5 * full.sem("x2")), full.mean("x2")
    assert full.data["x"].shape == (2, 3, 2700)
    # Its carry is a tuple with a burn-in and a grow hook: resumed in pieces, the same.
    path = tmp_path / "toy.h5"
    part = jshear.sweep("toy", out=path, max_chunks=2, **TOY)
    assert not part.complete
    again = jshear.sweep("toy", out=path, **TOY)
    np.testing.assert_array_equal(again.data["x"], full.data["x"])
    loaded = jshear.load(path)
    assert loaded.model == "toy" and loaded.phases == ("init", "burn_in", "run")
    assert "toy" in repr(loaded)
    planned = jshear.plan(loaded, "x2", target_sem=0.5 * float(np.max(loaded.sem("x2"))))
    assert planned["seeds"] == 3 and planned["steps"] > 3000
    with pytest.raises(ValueError, match=r"strain is not defined for results of the 'toy'"):
        loaded.strain()


def test_third_model_on_the_command_line(toy, tmp_path, capsys):
    out = tmp_path / "toy.h5"
    rc = cli.main(["sweep", "toy", "--a", "0.1", "0.5", "--seeds", "2", "--steps", "200",
                   "--burn-in", "20", "--n-blocks", "4", "--strict", "false", "--out",
                   str(out), "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    res = jshear.load(out)
    assert res.params["strict"] is False and res.params["steps"] == 200
    assert res.params["a"] == [0.1, 0.5] and len(res.seeds) == 2
    assert cli.main(["plot", str(out), "--outdir", str(tmp_path / "figs")]) == 0


def test_cli_bool_options_parse_and_refuse(capsys):
    parser = cli.build_parser()
    args = parser.parse_args(["sweep", "dem", "--friction", "true", "--limit-damping", "no",
                              "--out", "x.h5"])
    kwargs = cli._sweep_kwargs(args, models.get("dem"))
    assert kwargs["friction"] is True and kwargs["limit_damping"] is False
    assert cli._sweep_kwargs(parser.parse_args(["sweep", "dem", "--friction", "none",
                                                "--out", "x.h5"]), models.get("dem"))["friction"] is None
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", "dem", "--friction", "maybe", "--out", "x.h5"])
    assert "--friction must be true or false" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["sweep", "dem", "--frames", "ja", "--out", "x.h5"])
    assert "--frames must be true or false, got 'ja'" in capsys.readouterr().err


def test_a_broken_model_shows_its_import_error(monkeypatch):
    monkeypatch.delitem(models._loaded, "dem", raising=False)
    monkeypatch.setitem(sys.modules, "jshear.dem.model", None)
    with pytest.raises(ImportError, match=r"jshear model 'dem' could not be imported from "
                                          r"jshear.dem.model"):
        jshear.sweep("dem", vw=[1.0], seeds=1)
    monkeypatch.undo()
    models._loaded.pop("dem", None)
    with pytest.raises(ValueError, match="model must be one of 'meso', 'dem'"):
        jshear.sweep("lattice", delta=[0.1], seeds=1)


def test_program_refuses_records_without_specs():
    opts = SweepOptions(seeds=(0,), base_seed=0, n_blocks=2, chunk_blocks=1, member_group=None,
                        observables=("x",), records=("x", "x2"), series=())
    with pytest.raises(ValueError, match=r"record_specs has no entry for the records \['x2'\]"):
        Program(model="toy", param_name="a", param_values=np.zeros(1), options=opts,
                config={}, init_fn=None, record_fn=None, load_fn=None, save_fn=None,
                record_specs={"x": ((), np.float32)}, steps_per_record=1, n_warmup_records=0,
                n_records=10, time_per_record=1.0, work_per_step=1, work_unit="draws")


# --- blocks and chunks ---------------------------------------------------------------

def _program(n_records, n_blocks, chunk_blocks, warmup=0):
    opts = SweepOptions(seeds=(0,), base_seed=0, n_blocks=n_blocks, chunk_blocks=chunk_blocks,
                        member_group=None, observables=("x",), records=("x",), series=())
    return Program(model="toy", param_name="a", param_values=np.zeros(1), options=opts,
                   config={}, init_fn=None, record_fn=None, load_fn=None, save_fn=None,
                   record_specs={"x": ((), np.float32)}, steps_per_record=1,
                   n_warmup_records=warmup, n_records=n_records, time_per_record=1.0,
                   work_per_step=1, work_unit="draws")


@pytest.mark.parametrize("n_records", [1, 2, 5, 7, 11, 20, 23, 100, 101])
def test_blocks_and_chunks_cover_every_record_once(n_records):
    for n_blocks in sorted({1, 2, 3, 5, 7, 20, n_records} - set(range(n_records + 1, 200))):
        for chunk_blocks in sorted({1, 2, 3, n_blocks} - set(range(n_blocks + 1, 200))):
            prog = _program(n_records, n_blocks, chunk_blocks)
            count = prog.block_count()
            assert len(count) == n_blocks and count.sum() == n_records
            assert count.min() >= 1 and count.max() - count.min() <= 1
            covered = []
            for k in range(prog.n_chunks):
                r0, r1 = prog.chunk_records(k)
                assert 1 <= r1 - r0 <= prog.chunk_len
                covered += list(range(r0, r1))
            assert covered == list(range(n_records)), (n_records, n_blocks, chunk_blocks)


@pytest.mark.heavy
@pytest.mark.parametrize("steps,burn_in,n_blocks,chunk_blocks", [
    (111, 10, 5, 1), (111, 10, 5, 2), (57, 0, 7, 3), (30, 13, 4, 4), (23, 1, 22, 5)])
def test_meso_any_record_count(steps, burn_in, n_blocks, chunk_blocks, tmp_path):
    kw = dict(delta=[0.2], seeds=2, L=8, steps=steps, burn_in=burn_in, n_blocks=n_blocks,
              chunk_blocks=chunk_blocks, series=["stress", "n_failed"], progress=False)
    res = jshear.sweep("meso", out=tmp_path / "m.h5", **kw)
    n = steps - burn_in
    assert res.complete and res.n_recorded == n and res.block_count.sum() == n
    assert np.all(res.data["n_failed"] >= 1)  # every record written (the weakest site fails)
    np.testing.assert_allclose(res.blocks["n_failed"].sum(axis=2),
                               res.data["n_failed"].sum(axis=2))
    # Resumed chunk by chunk: the same.
    path = tmp_path / "r.h5"
    while not jshear.sweep("meso", out=path, max_chunks=1, **kw).complete:
        pass
    np.testing.assert_array_equal(jshear.load(path).data["stress"], res.data["stress"])


@pytest.mark.heavy
@pytest.mark.parametrize("duration,n_blocks,chunk_blocks", [(1.1, 5, 1), (0.7, 3, 2)])
def test_dem_any_record_count(duration, n_blocks, chunk_blocks, dem_small_file):
    res = jshear.sweep("dem", vw=[1.0], seeds=[0], packings=dem_small_file,
                       **dict(DEM_SMALL, duration=duration, n_blocks=n_blocks,
                              chunk_blocks=chunk_blocks, observables=["ekin", "stress"]))
    n = int(round(duration / 0.1))
    assert res.complete and res.data["ekin"].shape[-1] == n and res.block_count.sum() == n
    assert np.all(res.data["ekin"] > 0)  # every record written
    np.testing.assert_allclose(res.blocks["ekin"].sum(axis=2), res.data["ekin"].sum(axis=2),
                               rtol=1e-12)


# --- refusals before anything runs ----------------------------------------------------

def test_records_too_big_are_refused_with_their_size(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"would need .*TiB.*sample_every.*series"):
        jshear.sweep("dem", vw=[0.1, 1.0], seeds=2, duration=1e12, out=tmp_path / "y.h5",
                     progress=False)
    assert not (tmp_path / "y.h5").exists()
    rc = cli.main(["sweep", "dem", "--duration", "1e12", "--out", str(tmp_path / "y.h5")])
    assert rc == 2 and "would need" in capsys.readouterr().err
    # The file's size alone (series over a long run, in memory): refused too.
    with pytest.raises(ValueError, match=r"the sweep's records would need .* memory available"):
        jshear.sweep("meso", delta=[0.1], seeds=4, L=8, steps=10**12, burn_in=0,
                     n_blocks=10**6, progress=False)


def test_out_in_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"out=.*the folder .*nowhere.* does not exist"):
        jshear.sweep("meso", delta=[0.1], seeds=1, L=8, steps=20, burn_in=0, n_blocks=2,
                     out=tmp_path / "nowhere" / "m.h5", progress=False)


def test_files_that_are_not_sweep_files_are_refused(tmp_path, capsys):
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(ValueError, match="is not a jshear sweep file"):
        jshear.load(text)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(ValueError, match="is not a jshear sweep file"):
        jshear.load(other)
    assert cli.main(["plot", str(text), "--outdir", str(tmp_path / "figs")]) == 2
    err = capsys.readouterr().err
    assert "is not a jshear sweep file" in err and "Traceback" not in err


# --- file formats --------------------------------------------------------------------

MESO_V1 = dict(delta=[0.1, 0.5], seeds=2, L=16, steps=200, burn_in=20, n_blocks=4, progress=False)
# Written before the compiled contact kernel existed: it ran the pure-JAX step.
DEM_V1 = dict(vw=[0.5], seeds=1, n_grains=60, lx=8.0, duration=1.0, sample_every=0.1,
              n_blocks=2, progress=False, contact_kernel="jax")


def test_format_1_meso_file_loads_and_resumes(tmp_path):
    """tests/data/meso_v1_partial.h5 was written by the code before format 2 (leaves by
    index): its warm-up chunk and 1 of 4 recording chunks done, its checkpoint after them."""
    path = tmp_path / "meso.h5"
    shutil.copy(DATA / "meso_v1_partial.h5", path)
    old = jshear.load(path)
    assert not old.complete and old.chunks_done == 1 and old.n_recorded == 45
    resumed = jshear.sweep("meso", out=path, **MESO_V1)
    fresh = jshear.sweep("meso", **MESO_V1)
    assert resumed.complete
    for name in fresh.blocks:
        np.testing.assert_array_equal(resumed.blocks[name], fresh.blocks[name])
    np.testing.assert_array_equal(resumed.data["stress"], fresh.data["stress"])
    np.testing.assert_array_equal(resumed.data["stress"][:, :, :45], old.data["stress"][:, :, :45])


def test_format_2_file_in_place_is_adopted_and_resumes(tmp_path):
    """tests/data/meso_v2_partial.h5 was written in place by the code of format 2 (1 of
    1 warm-up and 2 of 4 chunks done): resuming it turns it into commits (its own
    attributes kept) and finishes the sweep as a fresh one."""
    kw = dict(MESO_V1, series=("stress", "n_sb"))
    path = tmp_path / "meso.h5"
    shutil.copy(DATA / "meso_v2_partial.h5", path)
    old = jshear.load(path)
    assert not old.complete and old.chunks_done == 2
    resumed = jshear.sweep("meso", out=path, **kw)
    assert_same_result(resumed, jshear.sweep("meso", **kw))
    with h5py.File(path, "r") as f:
        assert f.attrs["format_version"] == 3 and "commits" not in f.attrs


@pytest.mark.heavy
def test_format_1_dem_file_loads_resumes_and_its_packings_serve(tmp_path):
    """tests/data/dem_v1_partial.h5: a DEM sweep of format 1 stopped after 1 of 2 chunks,
    with its packings and checkpoint (leaves by index)."""
    path = tmp_path / "dem.h5"
    shutil.copy(DATA / "dem_v1_partial.h5", path)
    old = jshear.load(path)
    assert not old.complete and old.n_recorded == 5
    # It ran the JAX path: "auto" may choose the compiled one, so it is another sweep.
    with pytest.raises(ValueError, match=r"holds a sweep with other parameters.*contact_kernel"):
        jshear.sweep("dem", out=path, **dict(DEM_V1, contact_kernel="auto"))
    resumed = jshear.sweep("dem", out=path, **DEM_V1)
    assert resumed.complete and "contact_kernel" not in resumed.params  # the file's own
    np.testing.assert_array_equal(resumed.data["stress"][..., :5], old.data["stress"][..., :5])
    fresh = jshear.sweep("dem", packings=DATA / "dem_v1_partial.h5", **DEM_V1)
    np.testing.assert_allclose(resumed.data["stress"], fresh.data["stress"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(resumed.data["gap"], fresh.data["gap"], rtol=1e-12)


def test_newer_format_is_refused_with_its_version(tmp_path):
    path = tmp_path / "new.h5"
    shutil.copy(DATA / "meso_v1_partial.h5", path)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(ValueError, match=r"format version 99; this jshear .* reads format "
                                         r"versions 1, 2"):
        jshear.load(path)
    with pytest.raises(ValueError, match="format version 99"):
        jshear.sweep("meso", out=path, **MESO_V1)


def test_options_are_validated_by_name():
    with pytest.raises(ValueError, match=r"chunk_blocks must be in \[1, 4\]"):
        options.build("meso", delta=[0.1], seeds=1, n_blocks=4, chunk_blocks=5)
    with pytest.raises(ValueError, match=r"meso: unexpected keyword argument 'vw'"):
        options.build("meso", delta=[0.1], seeds=1, vw=[1.0])
    with pytest.raises(ValueError, match=r"seeds is required"):
        options.build("meso", delta=[0.1])


# --- moved modules -------------------------------------------------------------------

def test_moved_module_paths_still_import_with_a_warning():
    """Each old path of a moved module, in a fresh process (no module cached): `import`
    gives the new module itself, with a DeprecationWarning that names the new path, and so
    does `from jshear import` and the attribute."""
    code = textwrap.dedent("""
        import importlib, warnings
        import jshear
        from jshear._moved import MOVED
        for old, new in MOVED.items():
            with warnings.catch_warnings(record=True) as seen:
                warnings.simplefilter("always", DeprecationWarning)
                module = importlib.import_module(old)
            assert module is importlib.import_module(new), old
            assert any(new in str(w.message) for w in seen), (old, seen)
            name = old.rsplit(".", 1)[1]
            assert getattr(jshear, name) is module, old
            exec(f"from jshear import {name} as again")
            assert again is module, old
        print(len(MOVED))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == str(len(_moved.MOVED)), out.stderr[-2000:]
