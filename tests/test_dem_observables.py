"""DEM observables: shear-band counter, velocity-profile binning, plastic events,
observable selection, frames and figures."""

import jax
import matplotlib
import matplotlib.figure
import numpy as np
import pytest

from jshear import _x64
import jshear
from conftest import DEM_SCENE
from jshear import dem, observables, plots

matplotlib.use("Agg")


@pytest.fixture
def x64():
    """jax's 64-bit mode, for the tests that call the observables on float64 arrays
    directly (outside jshear's own scoped entry points)."""
    with _x64.scope():
        yield


def _bands_numpy(profile, span, cap=3.0):
    """The paper's rule (section 3.2), written plainly: local rate over `span` bins,
    gamma_t = (min(max, cap * mean) + mean) / 2, count the runs above gamma_t (plus the
    documented rounding margin)."""
    eps = np.finfo(np.asarray(profile).dtype).eps
    profile = [float(v) for v in profile]
    rate = [abs(profile[i + span] - profile[i]) / span for i in range(len(profile) - span)]
    mean = sum(rate) / len(rate)
    threshold = (min(max(rate), cap * mean) + mean) / 2
    threshold += 64 * eps * max(abs(v) for v in profile) / span
    runs, inside = 0, False
    for r in rate:
        if r > threshold and not inside:
            runs += 1
        inside = r > threshold
    return runs


def _kinks(n_bins, jumps):
    """A profile that is flat except for steps of the given heights at the given bins."""
    v = np.zeros(n_bins)
    for at, height in jumps:
        v[at:] += height
    return v


@pytest.mark.parametrize("profile,expected", [
    (np.linspace(-1.0, 1.0, 40), 0),                        # linear: rate = mean = threshold
    (_kinks(40, [(20, 1.0)]), 1),                           # one band
    (_kinks(40, [(10, 1.0), (30, -1.0)]), 2),               # two separated bands
    (_kinks(40, [(10, 1.0), (13, 1.0)]), 1),                # closer than the span: one band
    (np.linspace(-1, 1, 40) + _kinks(40, [(20, 2.0)]), 1),  # a band on a linear background
])
@pytest.mark.usefixtures("x64")
def test_shear_band_count_synthetic(profile, expected, dtype):
    got = int(observables.shear_band_count(np.asarray(profile, dtype), 5))
    assert got == expected
    assert _bands_numpy(np.asarray(profile, dtype), 5) == expected


@pytest.mark.usefixtures("x64")
def test_shear_band_cap_acts_as_specified():
    # Rates: 2.0 (big step of 10 over 5 bins) and 1.0 (step of 5) on 5 intervals each,
    # 0 elsewhere (35 intervals): gamma_a = 15/35. Uncapped gamma_t = (2 + 0.43)/2 = 1.21
    # sees one band; gamma_m capped at 3 gamma_a = 1.29 gives gamma_t = 0.86: two bands.
    profile = _kinks(40, [(10, 10.0), (30, 5.0)])
    assert int(observables.shear_band_count(profile, 5, cap=3.0)) == 2
    assert int(observables.shear_band_count(profile, 5, cap=1e9)) == 1
    assert _bands_numpy(profile, 5, cap=3.0) == 2


@pytest.mark.heavy
@pytest.mark.usefixtures("x64")
def test_shear_band_count_matches_numpy_on_random_profiles():
    rng = np.random.default_rng(0)
    for n, span in [(12, 1), (12, 5), (40, 3), (40, 5)]:
        profiles = np.cumsum(rng.standard_cauchy((100, n)), axis=1)
        got = jax.vmap(observables.shear_band_count, (0, None))(profiles, span)
        expected = [_bands_numpy(p, span) for p in profiles]
        np.testing.assert_array_equal(np.asarray(got), expected)
        assert len(set(expected)) > 2  # a variety of counts was compared


@pytest.mark.usefixtures("x64")
def test_profile_sums_equal_numpy_histogram(dtype):
    rng = np.random.default_rng(1)
    z = rng.uniform(-1.0, 21.0, 500)  # some outside [0, 20): they go to the end bins
    vx = rng.normal(size=500)
    vx_sum, count = observables.profile_sums(np.asarray(z, dtype), np.asarray(vx, dtype),
                                             0.0, 20.0, 13)
    edges = np.linspace(0.0, 20.0, 14)
    clipped = np.clip(z, 0.0, np.nextafter(20.0, 0))
    ref_sum, _ = np.histogram(clipped, bins=edges, weights=vx)
    ref_count, _ = np.histogram(clipped, bins=edges)
    tol = {np.dtype(np.float32): 1e-4, np.dtype(np.float64): 1e-12}[dtype]
    np.testing.assert_allclose(np.asarray(count), ref_count)
    np.testing.assert_allclose(np.asarray(vx_sum), ref_sum, rtol=tol, atol=tol)


@pytest.mark.usefixtures("x64")
def test_window_drop():
    rising = np.linspace(0.0, 1.0, 10)
    assert float(observables.window_drop(rising)) < 0
    # First half mean 7/9, second half 2/9 (steps of 1/9).
    assert float(observables.window_drop(rising[::-1])) == pytest.approx(5 / 9)
    with pytest.raises(ValueError, match="at least 2"):
        observables.window_drop(np.ones(1))


def test_weighted_block_stats():
    """n_sb's mean over the weighted samples only, per seed sum(values) / sum(weights),
    and its errors, against the numbers worked by hand."""
    values = np.array([[[2.0, 0.0, 6.0], [4.0, 4.0, 4.0]]])   # [P=1, S=2, B=3] sums
    weights = np.array([[[1.0, 0.0, 2.0], [2.0, 2.0, 2.0]]])
    st = observables.ensemble_mean_sem(values, weights)
    # Seed 0: blocks 1 and 3 weigh (block means 2 and 3), its mean 8/3; seed 1: 12/6 = 2.
    # The grand mean is the mean of the seed means.
    assert st["mean"][0] == pytest.approx(7 / 3, rel=1e-14)
    # Ensemble: std(8/3, 2; ddof=1) / sqrt(2) = |8/3 - 2| / 2 = 1/3.
    assert st["sem_ensemble"][0] == pytest.approx(1 / 3, rel=1e-14)
    # Blocks: seed 0's block means about its mean, (2 - 8/3)^2 + (3 - 8/3)^2 = 5/9, over
    # (B - 1) B = 2: 5/18; seed 1's are all 2: 0. sqrt(5/18 + 0) / S = sqrt(5/18) / 2.
    assert st["sem_time"][0] == pytest.approx(np.sqrt(5 / 18) / 2, rel=1e-14)
    assert st["sem"][0] == pytest.approx(1 / 3, rel=1e-14)  # the larger of the two
    # Seed 1's blocks spread (means 1 and 3 and 2): now the block estimate is the larger,
    # sqrt(5/18 + 1/3) / 2 = sqrt(11/18) / 2 against |8/3 - 2| / 2.
    spread = np.array([[[2.0, 0.0, 6.0], [2.0, 6.0, 4.0]]])
    st = observables.ensemble_mean_sem(spread, weights)
    assert st["mean"][0] == pytest.approx(7 / 3, rel=1e-14)
    assert st["sem_time"][0] == pytest.approx(np.sqrt(11 / 18) / 2, rel=1e-14)
    assert st["sem"][0] == pytest.approx(np.sqrt(11 / 18) / 2, rel=1e-14)
    # A seed with no weighted sample at all is left out of the mean and of both errors.
    none = np.concatenate([weights, np.zeros((1, 1, 3))], axis=1)
    st = observables.ensemble_mean_sem(np.concatenate([values, np.ones((1, 1, 3))], axis=1),
                                       none)
    assert st["mean"][0] == pytest.approx(7 / 3, rel=1e-14)
    assert st["sem_ensemble"][0] == pytest.approx(1 / 3, rel=1e-14)


# --- in a run --------------------------------------------------------------------

TINY = dict(DEM_SCENE, progress=False)


def test_profile_in_run_equals_numpy_binning_of_frames(dem_small_file):
    """One step per record, frames at chunk ends: the last record of each chunk is the
    profile of the frame's positions and velocities, binned here with numpy, and its
    grain count per bin (profile_count)."""
    probe = dem.program(vw=[0.5], seeds=1, **{k: v for k, v in TINY.items() if k != "progress"})
    dt = probe.config["dt"]
    res = jshear.sweep("dem", vw=[0.5], seeds=[0], sample_every=dt, duration=40 * dt,
                       n_blocks=4, observables=["velocity_profile", "profile_count", "gap"],
                       series=["velocity_profile", "profile_count", "gap"], frames=True,
                       packings=dem_small_file, **TINY)
    n_bins = res.params["n_profile_bins"]
    rw = res.params["wall_grain_diameter"] / 2
    z_bottom, n = res.params["z_bottom"], res.params["n_grains"]
    chunk_len = len(res.data["time"]) // 4
    assert res.frames["time"].shape == (5,)
    for k in range(1, 5):
        pos = res.frames["pos"][0, 0, k]
        vel = res.frames["vel"][0, 0, k]
        top_z = pos[-1, 1]  # the top wall's grains come last
        edges = np.linspace(z_bottom + rw, top_z - rw, n_bins + 1)
        z = np.clip(pos[:n, 1], edges[0], np.nextafter(edges[-1], 0))
        vsum, _ = np.histogram(z, bins=edges, weights=vel[:, 0])
        count, _ = np.histogram(z, bins=edges)
        expected = vsum / np.maximum(count, 1)
        got = res.data["velocity_profile"][0, 0, k * chunk_len - 1]
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(res.data["profile_count"][0, 0, k * chunk_len - 1], count)
    # The gap record is the frame's wall distance (same step).
    np.testing.assert_allclose(res.data["gap"][0, 0, chunk_len - 1],
                               res.frames["pos"][0, 0, 1][-1, 1] - z_bottom, rtol=1e-12)


def test_profile_count_only_when_asked(dem_small_file):
    """By default every observable but profile_count is computed (files and programs of
    sweeps that don't ask for it stay as they were)."""
    res = jshear.load(dem_small_file)
    assert "profile_count" not in res.blocks
    assert {"velocity_profile", "n_sb", "ekin"} <= set(res.blocks)
    assert "profile_count" in dem.OBSERVABLES


def test_selection_computes_and_stores_only_what_is_asked(tmp_path, dem_small_file):
    res = jshear.sweep("dem", vw=[0.3], seeds=1, duration=1.0, sample_every=0.1, n_blocks=2,
                       observables=["ekin", "avalanche_sizes"], out=tmp_path / "sel.h5",
                       packings=dem_small_file, **TINY)
    assert sorted(res.blocks) == ["ekin", "stress"]
    assert sorted(k for k in res.data if k != "time") == ["avalanche_sizes", "ekin", "stress"]
    assert not res.frames
    st = res.stats("ekin")
    assert st["wall_s"] > 0
    import h5py
    with h5py.File(tmp_path / "sel.h5") as f:
        assert sorted(f["blocks"]) == ["count", "ekin", "start_time", "stress"]
        assert "frames" not in f
    with pytest.raises(ValueError, match="no record 'n_sb'"):
        res.mean("n_sb")


@pytest.mark.parametrize("kwargs,match", [
    (dict(observables=["n_sb"], profile_bin=4.0, band_span=8.0), r"profile_bin = 4.0 and band_span"),
    (dict(observables=["n_sb"], band_span=0.5), r"band_span must be finite and in \[1"),
    (dict(observables=["velocity_profile"], series=["stress"]), r"series 'stress' must be among"),
    (dict(observables=["n_sb"], sample_every=1e-5), r"sample_every must be >= 2 dt"),
    (dict(frames="yes"), r"frames must be True or False"),
    (dict(friction="no"), r"friction must be True or False"),
    (dict(walls="moving"), r"walls must be one of 'pressure', 'fixed'"),
])
def test_bad_observable_parameters(kwargs, match):
    params = dict(TINY, vw=[0.1], seeds=1, duration=1.0, n_blocks=2)
    params.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jshear.sweep("dem", **params)


@pytest.fixture()
def frames_sweep(dem_small):
    return dem_small


def _errorbar_data(ax):
    """(x, y) of an Axes' one errorbar series."""
    (container,) = ax.containers
    line = container.lines[0]
    return np.asarray(line.get_xdata()), np.asarray(line.get_ydata())


@pytest.mark.heavy
def test_figures_from_a_dem_sweep(frames_sweep, tmp_path):
    """Each figure draws what the result holds: its panels, labels and every line's data
    against the result's own means, series and distributions; and is saved."""
    import matplotlib.pyplot as plt
    res = frames_sweep
    meso = jshear.sweep("meso", delta=[0.01, 0.5], seeds=2, L=20, steps=600, burn_in=100,
                        progress=False)
    figs = plots.figures(res, outdir=tmp_path, partner=meso)
    assert sorted(figs) == sorted([
        "dem_fig1_transients", "dem_fig2_avalanches", "dem_fig3_profiles", "dem_fig4a_nsb",
        "dem_fig4c_stress", "dem_fig6_ekin", "dem_snapshot", "compare_fig4_nsb",
        "compare_fig4_stress", "compare_avalanches"])
    for name, fig in figs.items():
        assert isinstance(fig, matplotlib.figure.Figure), name
        assert (tmp_path / f"{name}.png").stat().st_size > 1000, name
    vw = res.vw

    # Fig. 4: seed- and time-means against v_w, with their errors.
    for name, record, ylabel in (("dem_fig4a_nsb", "n_sb", r"$n_{sb}$"),
                                 ("dem_fig4c_stress", "stress", r"$\sigma_{xz}/\sigma_{zz}$")):
        (ax,) = figs[name].axes
        assert (ax.get_xlabel(), ax.get_ylabel()) == (r"$v_w$", ylabel)
        x, y = _errorbar_data(ax)
        np.testing.assert_array_equal(x, vw)
        np.testing.assert_allclose(y, res.mean(record), rtol=1e-12)
    # Fig. 6: E_kin / v_w^2.
    (ax,) = figs["dem_fig6_ekin"].axes
    assert (ax.get_xscale(), ax.get_yscale()) == ("log", "log")
    x, y = _errorbar_data(ax)
    np.testing.assert_array_equal(x, vw)
    np.testing.assert_allclose(y, res.mean("ekin") / vw ** 2, rtol=1e-12)
    # Fig. 2: one log-binned P(s) per v_w, of the sizes pooled over seeds.
    (ax,) = figs["dem_fig2_avalanches"].axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("s", "P(s)") and len(ax.lines) == len(vw)
    for p, line in enumerate(ax.lines):
        centers, density, _ = observables.log_binned_pdf(res.avalanche_sizes()[p],
                                                         bins_per_decade=5)
        nz = density > 0
        assert nz.sum() >= 2
        np.testing.assert_allclose(line.get_xdata(), centers[nz], rtol=1e-12)
        np.testing.assert_allclose(line.get_ydata(), density[nz], rtol=1e-12)
    # Fig. 1: the seed-mean series of E_kin and stress against the strain, one per v_w.
    axes = figs["dem_fig1_transients"].axes
    assert [a.get_ylabel() for a in axes] == [r"$E_{kin}$", r"$\sigma_{xz}/\sigma_{zz}$"]
    n, strain = res.n_recorded, res.strain()
    for ax, name in zip(axes, ("ekin", "stress")):
        assert ax.get_xlabel() == r"shear strain $\gamma$" and len(ax.lines) == len(vw)
        for p, line in enumerate(ax.lines):
            np.testing.assert_array_equal(line.get_xdata(), strain[p, :n])
            np.testing.assert_allclose(line.get_ydata(), res.data[name][p, :, :n].mean(axis=0),
                                       rtol=1e-12)
    # Fig. 3: the slowest v_w (three samples and the mean), the fastest (one and the mean).
    slow, fast = figs["dem_fig3_profiles"].axes
    z = res.profile_z()
    profile = res.mean("velocity_profile")
    for ax, p, samples in ((slow, 0, 3), (fast, 1, 1)):
        assert len(ax.lines) == samples + 1 and ax.get_ylabel() == "z (d)"
        mean_line = ax.lines[-1]
        np.testing.assert_allclose(mean_line.get_xdata(), profile[p] / vw[p], rtol=1e-12)
        np.testing.assert_allclose(mean_line.get_ydata(), z[p], rtol=1e-12)
        for line in ax.lines[:-1]:  # instantaneous profiles of seed 0 at recorded times
            t = float(line.get_label().removeprefix("t = "))
            k = int(np.argmin(np.abs(res.data["time"] - t)))
            np.testing.assert_allclose(line.get_xdata(),
                                       res.data["velocity_profile"][p, 0, k] / vw[p],
                                       rtol=1e-12)
    # The snapshot: the last frame's bulk grains (and their periodic images), coloured by v_x.
    ax, colorbar = figs["dem_snapshot"].axes
    last = {k: v[0, 0, -1] for k, v in res.frames.items() if k != "time"}
    n_bulk = last["vel"].shape[0]
    bulk, walls = ax.collections
    colours = np.asarray(bulk.get_array())
    assert len(bulk.get_paths()) == colours.size >= n_bulk
    vx = last["vel"][:, 0]
    assert np.all(np.isin(vx, colours)) and np.all(np.isin(colours, vx))
    assert len(walls.get_paths()) >= last["pos"].shape[0] - n_bulk
    assert ax.get_xlim() == (0.0, res.params["lx"]) and colorbar.get_ylabel() == r"$v_x$"
    # Side by side: the DEM (left) and the mesoscopic model (right).
    for name, record in (("compare_fig4_nsb", "n_sb"), ("compare_fig4_stress", "stress")):
        left, right = figs[name].axes
        assert left.get_title().startswith("DEM: ")
        assert right.get_title().startswith("mesoscopic model: ")
        np.testing.assert_allclose(_errorbar_data(left)[1], res.mean(record), rtol=1e-12)
        np.testing.assert_allclose(_errorbar_data(right)[1], meso.mean(record), rtol=1e-12)
        np.testing.assert_array_equal(_errorbar_data(right)[0], meso.delta)
    left, right = figs["compare_avalanches"].axes
    assert (len(left.lines), len(right.lines)) == (len(vw), len(meso.delta))
    plt.close("all")
    plots.animation(res, vw=1.0, path=tmp_path / "run.gif")
    assert (tmp_path / "run.gif").stat().st_size > 1000
    from PIL import Image
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == res.frames["time"].shape[0]  # one image per saved frame
    with pytest.raises(ValueError, match="color_by must be"):
        plots.snapshot(res, color_by="spin")
    plt.close("all")


def test_derived_quantities(frames_sweep):
    res = frames_sweep
    # I = 2 v_w / gap * d / sqrt(P / rho): from the measured gap, per record.
    expected = 2 * res.vw[:, None, None] / res.data["gap"]
    np.testing.assert_allclose(res.stats("inertial_number")["mean"],
                               expected.mean(axis=(1, 2)), rtol=1e-3)
    strain = res.strain()
    assert strain.shape == (2, len(res.data["time"]))
    assert strain[1, -1] == pytest.approx(2 * 1.0 * res.data["time"][-1] / res.mean("gap")[1])
    # n_sb of every window with a plastic event: the paper's rule (plain numpy) on that
    # window's stored profile.
    nsb = res.mean("n_sb")
    events = res.data["plastic_events"]
    span, cap = res.params["span_bins"], res.params["band_cap"]
    windows = np.argwhere(events == 1)
    assert len(windows) > 20
    counted = [res.data["n_sb"][tuple(w)] for w in windows]
    expected = [_bands_numpy(res.data["velocity_profile"][tuple(w)], span, cap) for w in windows]
    np.testing.assert_array_equal(counted, expected)
    assert set(np.unique(events)) <= {0.0, 1.0}
    assert np.all(res.data["n_sb"][events == 0] == 0)
    # Each seed's mean over its event windows, then the mean over seeds.
    per_seed = res.data["n_sb"].sum(axis=2) / events.sum(axis=2)
    np.testing.assert_allclose(nsb, per_seed.mean(axis=1), rtol=1e-12)


@pytest.mark.heavy
def test_inertial_number_with_other_pressure_and_density():
    """I = 2 v_w / gap * d / sqrt(P / rho): at P = 4, rho = 2 the scale is 1 / sqrt(2),
    which P = rho = 1 can't show."""
    res = jshear.sweep("dem", vw=[0.5], seeds=1, duration=0.4, sample_every=0.1, n_blocks=2,
                       pressure=4.0, density=2.0, observables=["inertial_number", "gap"],
                       **TINY)
    expected = 2 * 0.5 / res.data["gap"] / np.sqrt(4.0 / 2.0)
    np.testing.assert_allclose(res.data["inertial_number"], expected, rtol=1e-4)


def _steepest_share(profiles, span):
    """Per window: the share of the wall-to-wall velocity difference found across the
    steepest `span` bins (span / height for a linear profile, 1 for one band)."""
    rate = np.abs(profiles[..., span:] - profiles[..., :-span])
    return rate.max(axis=-1) / np.abs(profiles[..., -1] - profiles[..., 0])


@pytest.mark.slow
def test_fast_shear_linear_slow_shear_localised():
    """200 grains (about 19 d high), 10 time units, 2 seeds, the first 4 left out. At
    v_w = 1 the time-mean profile is nearly linear: its largest deviation from a
    straight-line fit is below 25 % of its range (measured 14 %). At v_w = 0.1 the window
    profiles are localised: the steepest 5 d carry more than 45 % of the velocity
    difference (measured 64 %; a linear profile: 5 / 19 = 26 %) and at least 1.2 times
    the share at v_w = 1 (measured 44 %). The bin centres span about 19 d."""
    res = jshear.sweep("dem", vw=[0.1, 1.0], seeds=2, n_grains=200, lx=10.0, duration=10.0,
                       sample_every=0.2, n_blocks=5, packing_start=0.45, relax_ekin=1e-6,
                       observables=["velocity_profile", "gap", "stress"], progress=False)
    z = res.profile_z(discard=4.0)[1]
    fast = res.mean("velocity_profile", discard=4.0)[1]
    fit = np.polyval(np.polyfit(z, fast, 1), z)
    assert np.max(np.abs(fast - fit)) < 0.25 * np.ptp(fast)
    keep = res.data["time"] > 4.0
    span = res.params["span_bins"]
    share = [_steepest_share(res.data["velocity_profile"][p][:, keep], span).mean()
             for p in (0, 1)]
    assert share[0] > 0.45 and share[0] > 1.2 * share[1], share


def test_profile_bins_follow_each_vw_own_gap(dem_small):
    """The bins of each v_w fill the space between the walls' inner surfaces at that
    v_w's own mean gap: the top edge of the last bin is one wall-grain radius below it,
    and v_w whose gaps differ get different bins (dilation)."""
    res = dem_small
    z = res.profile_z(discard=1.0)
    gap = res.mean("gap", discard=1.0)
    rw = 0.5 * res.params["wall_grain_diameter"]
    assert z.shape == (2, res.params["n_profile_bins"])
    width = z[:, 1] - z[:, 0]
    np.testing.assert_allclose(z[:, 0] - width / 2, rw, rtol=1e-12)
    np.testing.assert_allclose(z[:, -1] + width / 2, gap - rw, rtol=1e-12)
    assert abs(gap[1] - gap[0]) > 1e-6 and not np.allclose(z[0], z[1], rtol=1e-9)


def test_fig1_stress_panel_not_flattened_by_the_start_up(dem_small):
    import matplotlib.pyplot as plt
    axes = plots.transients(dem_small)
    stress_ax = axes[1]
    t, n = dem_small.data["time"], dem_small.n_recorded
    series = dem_small.data["stress"][:, :, :n].mean(axis=1)
    later = series[:, t[:n] > 1.0]
    lo, hi = stress_ax.get_ylim()
    # The limits follow the stress after the first time unit, not the start-up peak.
    span = later.max() - later.min()
    assert hi <= later.max() + 0.25 * span + 1e-12
    assert lo <= np.percentile(later, 1.0) and hi >= np.percentile(later, 95.0)
    notes = [txt.get_text() for txt in stress_ax.texts]
    assert any("off scale" in s for s in notes) == (series.max() > hi)
    plt.close("all")


def test_avalanche_panel_labels_no_minor_ticks(dem_small):
    import matplotlib.pyplot as plt
    ax = plots.avalanche_distribution(dem_small)
    ax.figure.canvas.draw()
    minor = [t.get_text() for t in ax.xaxis.get_minorticklabels() if t.get_visible()]
    assert not any(minor)
    major = [t.get_text() for t in ax.xaxis.get_majorticklabels() if t.get_text()]
    assert major  # some labels remain: 1, 2 and 5 per decade
    plt.close("all")
