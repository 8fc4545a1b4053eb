"""Sweep driver: HDF5 output, resume after interruption, CLI, results."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from helpers import assert_same_result

import jshear
from jshear import io as jio

KW = dict(delta=[0.05, 0.3, 0.7], seeds=3, L=24, steps=1200, burn_in=150, n_blocks=8,
          series=("stress", "n_sb"), progress=False)


def test_hdf5_written_with_parameters_and_loads_back(tmp_path):
    path = tmp_path / "meso.h5"
    res = jshear.sweep("meso", out=path, **KW)
    with h5py.File(path, "r") as f:
        assert f.attrs["model"] == "meso" and bool(f.attrs["complete"])
        for key in ("L", "steps", "burn_in", "r", "boundary", "measure", "merge_gap", "dtype"):
            assert key in f.attrs
        assert f.attrs["L"] == 24 and f.attrs["boundary"] == "open"
        np.testing.assert_array_equal(f["delta"][()], KW["delta"])
        assert f["series/stress"].shape == (3, 3, 1050)
    loaded = jshear.load(path)
    assert_same_result(res, loaded)
    np.testing.assert_allclose(loaded.mean("stress"), res.mean("stress"))
    assert loaded.params["L"] == 24 and loaded.params["delta"] == KW["delta"]
    np.testing.assert_array_equal(loaded.delta, KW["delta"])
    for key in ("compile_s", "run_s", "io_s", "run_site_updates"):
        assert key in loaded.timing
    assert loaded.timing["run_site_updates"] == 9 * 1050 * 24
    # A finished file is loaded, not rerun.
    again = jshear.sweep("meso", out=path, **KW)
    assert again.timing == loaded.timing


def test_resume_equals_uninterrupted(tmp_path):
    full = jshear.sweep("meso", out=None, **KW)
    path = tmp_path / "part.h5"
    # 1050 records in 8 blocks of 132: the 150 burn-in steps take 2 chunks of 132.
    part = jshear.sweep("meso", out=path, max_chunks=5, **KW)  # 2 warm-up + 3 of 8 chunks
    assert not part.complete and part.chunks_done == 3
    assert np.all(np.isfinite(part.blocks["stress"][:, :, :3]))
    assert np.isfinite(part.mean("stress")).all()  # partial results are usable
    resumed = jshear.sweep("meso", out=path, **KW)
    assert resumed.complete
    assert_same_result(full, resumed)


def test_other_parameters_refuse_the_file(tmp_path):
    path = tmp_path / "a.h5"
    jshear.sweep("meso", out=path, **KW)
    with pytest.raises(ValueError, match=r"other parameters \(L: file 24, asked 32"):
        jshear.sweep("meso", out=path, **{**KW, "L": 32})
    res = jshear.sweep("meso", out=path, overwrite=True, **{**KW, "L": 32})
    assert res.params["L"] == 32
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(ValueError, match="is not a jshear sweep file"):
        jshear.sweep("meso", out=junk, **KW)
    with pytest.raises(FileNotFoundError):
        jshear.load(tmp_path / "missing.h5")


def test_result_statistics_and_avalanches():
    res = jshear.sweep("meso", **KW)
    stats = res.stats("stress")
    assert stats["mean"].shape == (3,)
    assert np.all(stats["sem"] >= stats["sem_time"]) and np.all(stats["sem"] > 0)
    series_mean = res.data["stress"].mean(axis=(1, 2))
    np.testing.assert_allclose(res.mean("stress"), series_mean, rtol=1e-6)
    late = res.mean("stress", discard=800)
    np.testing.assert_allclose(late, res.data["stress"][:, :, res.data["time"] > 800].mean(axis=(1, 2)),
                               rtol=1e-6)
    sizes = res.avalanche_sizes(kind="below")
    assert len(sizes) == 3 and all(len(s) > 10 for s in sizes)
    with pytest.raises(ValueError, match="no record 'gap'"):
        res.mean("gap")
    with pytest.raises(ValueError, match="need the full series of 'n_failed'"):
        res.avalanche_sizes(name="n_failed")
    with pytest.raises(ValueError, match="discard must be a finite time"):
        res.mean("stress", discard=-1)


@pytest.mark.heavy
def test_cli_sweep_and_plot(tmp_path):
    out = tmp_path / "cli.h5"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    run = subprocess.run([sys.executable, "-m", "jshear", "sweep", "meso", "--delta", "0.05", "0.5",
                          "--seeds", "2", "--L", "16", "--steps", "600", "--burn-in", "100",
                          "--out", str(out), "--no-progress"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "stress:" in run.stdout and out.exists()
    figs = tmp_path / "figs"
    run = subprocess.run([sys.executable, "-m", "jshear", "plot", str(out), "--outdir", str(figs)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert {p.name for p in figs.iterdir()} == {
        "meso_fig4b_nsb.png", "meso_fig4d_stress.png", "meso_fig5_avalanches.png"}
    bad = subprocess.run([sys.executable, "-m", "jshear", "sweep", "meso", "--delta", "-1",
                          "--out", str(tmp_path / "bad.h5"), "--no-progress"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "delta must be finite and >= 0" in bad.stderr
    assert "Traceback" not in bad.stderr
