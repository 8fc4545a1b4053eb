"""The LAMMPS bridge (`jshear.lammps`): the same prepared packing sheared in jshear and in
LAMMPS, and frames as LAMMPS dumps and extended XYZ. The LAMMPS tests need the optional
extra `lammps` (skipped without it); the frame round trips don't."""

import math
import sys

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest

from jshear import _x64
import jshear
from jshear import lammps as jl
from jshear import plots

matplotlib.use("Agg")


def _have_lammps() -> bool:
    try:
        jl.open_lammps().close()
    except Exception:  # noqa: BLE001  (absent or broken optional extra: skip)
        return False
    return True


needs_lammps = pytest.mark.skipif(not _have_lammps(), reason="LAMMPS with GRANULAR is not "
                                  "installed (pip install -e '.[lammps]')")
# 100 grains between rough walls, about 9 d high.
SCENE = dict(n_grains=100, lx=10.0)


@pytest.fixture(scope="module")
def packing_file(tmp_path_factory):
    """A sweep file whose /packings hold two prepared 100-grain packings."""
    path = tmp_path_factory.mktemp("bridge") / "packings.h5"
    jshear.sweep("dem", vw=[1.0], seeds=2, duration=0.2, n_blocks=2, progress=False,
                 out=path, **SCENE)
    return path


def _position_error(a, b, lx):
    d = np.asarray(a) - np.asarray(b)
    d[..., 0] -= lx * np.round(d[..., 0] / lx)
    return np.abs(d).max(axis=tuple(range(1, d.ndim)))


@pytest.mark.heavy
@pytest.mark.lammps
@needs_lammps
def test_trajectories_agree_with_lammps(packing_file, tmp_path):
    """Every grain (and wall grain) of the same packing, sheared at v_w = 1 from the same
    start, is where LAMMPS puts it to 1e-8 d over the first 0.5 time units (measured:
    ~1e-12; chaos then separates them, ~10x per 0.2 time unit)."""
    pk = jl.read_packing(packing_file, seed=1)
    every = 50
    steps = every * int(math.ceil(0.5 / pk.params.dt / every))
    res = jl.run(pk, 1.0, steps * pk.params.dt + pk.params.sample_every,
                 folder=tmp_path / "run", dump_every=every, n_blocks=2)
    ours = jl.jshear_trajectory(pk, 1.0, steps, every)
    theirs = jl.read_dump(tmp_path / "run" / jl.FILES["dump"])
    # jshear ran in float64 within its calls; the caller's jax keeps its defaults.
    assert pk.state.pos.dtype == np.float64 and ours["pos"].dtype == np.float64
    assert jnp.ones(2).dtype == jnp.float32
    F = len(ours["step"])
    assert np.array_equal(theirs["step"][:F], ours["step"])
    err = _position_error(theirs["pos"][:F], ours["pos"], pk.params.lx)
    assert err[0] == 0.0  # the data file carries the packing exactly
    assert err.max() < 1e-8, err
    # The walls moved, and the grains with them (the comparison is not of a still packing).
    assert _position_error(ours["pos"][-1:], ours["pos"][:1], pk.params.lx)[0] > 0.1
    np.testing.assert_allclose(theirs["vel"][F - 1], ours["vel"][-1], rtol=0, atol=1e-7)

    # LAMMPS's records read back as a Result with jshear's names and statistics.
    for name in ("stress", "ekin", "ekin_rot", "gap", "velocity_profile"):
        assert np.all(np.isfinite(res.mean(name))), name
    assert res.data["velocity_profile"].shape[-1] == pk.params.profile_bins()[0]
    assert res.mean("gap")[0] == pytest.approx(float(ours["top_z"].mean())
                                               - pk.params.system().z_bottom, abs=0.05)
    plots.transients(res)
    plots.velocity_profiles(res)


@pytest.mark.heavy
@pytest.mark.lammps
@needs_lammps
@pytest.mark.parametrize("variant", [dict(walls="fixed"), dict(mu=0.0)],
                         ids=["fixed-top-wall", "frictionless"])
def test_scene_variants_agree_with_lammps(packing_file, tmp_path, variant):
    """Volume-controlled shear (the top wall held in z) and a frictionless packing (no
    history, no spins in jshear's state) agree too (0.25 time units)."""
    pk = jl.read_packing(packing_file, seed=0, **variant)
    every = 25
    steps = every * int(math.ceil(0.25 / pk.params.dt / every))
    jl.run(pk, 0.5, steps * pk.params.dt + pk.params.sample_every, folder=tmp_path,
           dump_every=every, n_blocks=1)
    ours = jl.jshear_trajectory(pk, 0.5, steps, every)
    theirs = jl.read_dump(tmp_path / jl.FILES["dump"])
    F = len(ours["step"])
    assert _position_error(theirs["pos"][:F], ours["pos"], pk.params.lx).max() < 1e-9
    moved_top = abs(ours["top_z"][-1] - ours["top_z"][0])
    assert (moved_top == 0.0) == (variant.get("walls") == "fixed")


@pytest.mark.lammps
@needs_lammps
def test_a_dump_lammps_wrote_reads_back(packing_file, tmp_path):
    """read_dump of LAMMPS's own dump: the first frame is the packing, bit for bit."""
    pk = jl.read_packing(packing_file, seed=0)
    jl.run(pk, 0.3, 5 * pk.params.sample_every, folder=tmp_path, dump_every=100, n_blocks=1)
    fr = jl.read_dump(tmp_path / jl.FILES["dump"])
    n, nw = pk.params.n_grains, pk.params.n_wall
    cfg = pk.params.system()
    with _x64.scope():  # a low-level function, in float64
        pos0 = np.asarray(jshear.dem.geometry.positions(cfg, pk.state))
    np.testing.assert_array_equal(fr["pos"][0], pos0)
    np.testing.assert_array_equal(fr["radius"][0, :n], pk.state.radius)
    np.testing.assert_array_equal(fr["vel"][0], pk.state.vel)
    assert list(np.bincount(fr["type"])[1:]) == [n, nw, nw]
    assert fr["lx"] == pk.params.lx and fr["time"][1] == pytest.approx(100 * pk.params.dt)


@pytest.mark.lammps
@needs_lammps
def test_input_script_writes_jshear_gamma_n(packing_file, tmp_path):
    pk = jl.read_packing(packing_file)
    script = open(jl.write_inputs(tmp_path, pk, 1.0, 1.0)).read()
    gamma_n, _ = pk.params.collision()
    assert f"gran/hooke/history {pk.params.kn!r} " in script
    assert repr(gamma_n) in script and "limit_damping" in script
    # The textbook value (no limit_damping) is not what jshear writes.
    textbook, _ = jshear.dem.contact.collision(pk.params.kn, math.pi / 8, 0.5, limit_damping=False)
    assert textbook < gamma_n and repr(textbook) not in script


@pytest.mark.slow
@pytest.mark.lammps
@needs_lammps
def test_long_run_means_agree_with_lammps(tmp_path_factory):
    """Four 150-grain packings sheared at v_w = 1 for 40 time units (the first 10
    discarded) in both codes: mean stress, E_kin, rotational E_kin and gap agree within
    3 combined standard errors (numbers in benchmarks/RESULTS.md, "LAMMPS bridge")."""
    path = tmp_path_factory.mktemp("long") / "packings.h5"
    duration, discard = 40.0, 10.0
    ours = jshear.sweep("dem", vw=[1.0], seeds=4, n_grains=150, lx=10.0, duration=duration,
                        n_blocks=8, progress=False, out=path)
    theirs = jl.sweep(path, [1.0], duration, n_blocks=8)
    assert list(theirs.seeds) == list(ours.seeds)
    for name in ("stress", "ekin", "ekin_rot", "gap"):
        a, b = ours.mean(name, discard)[0], theirs.mean(name, discard)[0]
        err = math.hypot(ours.sem(name, discard)[0], theirs.sem(name, discard)[0])
        assert abs(a - b) < 3 * err, (name, a, b, err)


# -- frames out and in (no LAMMPS needed) ---------------------------------------------

def test_frames_round_trip_through_a_dump(dem_small, tmp_path):
    frames = jl.frames_of(dem_small, 1, 0)
    path = tmp_path / "frames.dump"
    jl.write_dump(path, frames, dt=dem_small.params["dt"])
    back = jl.read_dump(path)
    for name in ("time", "pos", "radius", "vel", "omega", "type"):
        np.testing.assert_array_equal(back[name], frames[name], err_msg=name)
    assert back["lx"] == frames["lx"] and back["box_z"] == frames["box_z"]
    assert np.array_equal(back["step"], np.round(frames["time"] / dem_small.params["dt"]))


def test_frames_as_extended_xyz(dem_small, tmp_path):
    frames = jl.frames_of(dem_small, 0, 1)
    path = tmp_path / "frames.xyz"
    jl.write_xyz(path, frames)
    lines = path.read_text().splitlines()
    N = frames["pos"].shape[1]
    F = frames["pos"].shape[0]
    assert len(lines) == F * (N + 2)
    last = lines[(F - 1) * (N + 2):]
    assert int(last[0]) == N and 'pbc="T F F"' in last[1] and "radius:R:1" in last[1]
    assert f"Time={float(frames['time'][-1])!r}" in last[1]
    table = [ln.split() for ln in last[2:]]
    species = [row[0] for row in table]
    values = np.array([row[1:] for row in table], float)
    n = frames["vel"].shape[1]
    assert species[:n] == ["bulk"] * n and set(species[n:]) == {"bottom", "top"}
    np.testing.assert_array_equal(values[:, :2], frames["pos"][-1])
    np.testing.assert_array_equal(values[:, 3], frames["radius"][-1])
    np.testing.assert_array_equal(values[:n, 4:6], frames["vel"][-1])
    np.testing.assert_array_equal(values[:n, 7], frames["omega"][-1])
    assert np.all(values[n:, 4] == np.where(np.array(species[n:]) == "bottom", 1.0, -1.0)
                  * frames["vw"])


def test_without_lammps_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "lammps", None)  # import lammps -> ImportError
    with pytest.raises(ImportError, match=r"jshear\[lammps\]"):
        jl.open_lammps()


def test_read_dump_refuses_other_files(tmp_path):
    path = tmp_path / "not.dump"
    path.write_text("hello\n")
    with pytest.raises(ValueError, match="not a LAMMPS text dump"):
        jl.read_dump(path)
