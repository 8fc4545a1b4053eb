"""The study's small summary (`studies/summary.json`, kept in git): from each sweep file
of `studies/data/` the means and errors, the velocity profiles, the transients, the
avalanche-size histograms and the wall slip that the notebook's figures and claims table
need, so that the notebook runs without the large files.

    python studies/summarise.py            # every part found in studies/data/
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
MTIME = os.path.getmtime(__file__)   # run.py reads this module again when it changes
sys.path.insert(0, HERE)
import layout as study  # noqa: E402

DEM_MEANS = ("stress", "ekin", "ekin_rot", "gap", "n_sb", "inertial_number")
MESO_MEANS = ("stress", "n_sb")
TRANSIENT_POINTS = 300   # log-spaced windows of the seed-mean series from the start
BINS_PER_DECADE = 5


def _list(a, digits=6):
    """Floats rounded to `digits` significant digits (NaN -> None), as nested lists."""
    a = np.asarray(a, dtype=float)
    out = np.vectorize(lambda v: float(f"{v:.{digits}g}") if np.isfinite(v) else np.nan,
                       otypes=[float])(a) if a.size else a
    return json.loads(json.dumps(out.tolist()).replace("NaN", "null"))


def _opt(v):
    return None if v is None else float(f"{float(v):.6g}")


def _means(res, names, discard):
    out = {}
    for name in names:
        st = res.stats(name, discard)
        out[name] = dict(mean=_list(st["mean"]), sem=_list(st["sem"]),
                         sem_ensemble=_list(st["sem_ensemble"]))
    return out


def _histograms(res, discard):
    """Log-binned P(s) of the avalanche sizes (time units) per parameter value."""
    from jshear import observables
    hists = []
    for sizes in res.avalanche_sizes(discard=discard):
        centers, density, counts = observables.log_binned_pdf(
            sizes, bins_per_decade=BINS_PER_DECADE)
        q = np.quantile(sizes, [0.5, 0.9, 0.99]) if sizes.size else [None] * 3
        hists.append(dict(s=_list(centers), p=_list(density), counts=counts.tolist(),
                          n=int(sizes.size), mean=float(sizes.mean()) if sizes.size else None,
                          q50=_opt(q[0]), q90=_opt(q[1]), q99=_opt(q[2]),
                          max=_opt(sizes.max()) if sizes.size else None))
    return hists


def log_windows(n: int, points: int = TRANSIENT_POINTS):
    """Edges of at most `points` windows over records [0, n), log-spaced (one record wide
    at the start, so the start-up stays resolved)."""
    edges = np.unique(np.round(np.geomspace(1, n, points + 1)).astype(int))
    return np.concatenate([[0], edges]) if edges[0] > 0 else edges


def transients(res):
    """E_kin and stress of each seed from the start of shear, averaged over log-spaced
    windows of records (`edges`, record indices): {time [W], edges [W + 1],
    ekin [P, S, W], stress [P, S, W]}; the notebook coarsens them exactly."""
    n = res.n_recorded
    edges = log_windows(n)
    t = res.data["time"][:n]
    out = dict(time=_list([t[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]),
               edges=edges.tolist())
    for name in ("ekin", "stress"):
        x = np.asarray(res.data[name][:, :, :n], dtype=float)
        w = np.stack([x[..., a:b].mean(axis=-1) for a, b in zip(edges[:-1], edges[1:])], -1)
        out[name] = _list(w, 5)
    return out


def profile_samples(res, discard, samples=3):
    """`samples` instantaneous (one record window) profiles of the first seed per v_w,
    evenly spaced in time after the transient: {time [P, K], v [P, K, bins] / v_w}."""
    t = res.data["time"][:res.n_recorded]
    keep = np.flatnonzero(t > discard)
    pick = keep[np.linspace(0, keep.size - 1, samples + 2).astype(int)[1:-1]]
    v = np.asarray(res.data["velocity_profile"][:, 0][:, pick], dtype=float)
    return dict(time=_list(np.broadcast_to(t[pick], (v.shape[0], samples))),
                v=_list(v / res.param_values[:, None, None], 4))


def block_drift(res, name, discard):
    """Means over the first and the last half of the kept records, per parameter value,
    with errors over seeds: does the kept part still drift (the transient too short)?"""
    n = res.n_recorded
    t = res.data["time"][:n]
    keep = np.flatnonzero(t > discard)
    if keep.size < 4:
        nan = [None] * len(res.param_values)
        return dict(first=nan, last=nan, diff=nan, diff_sem=nan)
    x = np.asarray(res.data[name][:, :, keep], dtype=float)
    half = keep.size // 2
    first, last = x[..., :half].mean(-1), x[..., half:].mean(-1)
    s = x.shape[1]
    diff = last - first
    return dict(first=_list(first.mean(1)), last=_list(last.mean(1)),
                diff=_list(diff.mean(1)), diff_sem=_list(diff.std(1, ddof=1) / np.sqrt(s)
                                                         if s > 1 else np.full(len(diff), np.nan)))


def localisation(res, discard):
    """How far the instantaneous profiles are from straight: the rms deviation of each
    record window's v_x(z) / v_w from the straight line through its own end bins (so
    that wall slip doesn't count), mean over records after the transient, error over
    seeds: `[P]` mean and sem. ~0 for a linear profile, ~0.3 for one sharp band."""
    t = res.data["time"][:res.n_recorded]
    keep = np.flatnonzero(t > discard)
    prof = res.data["velocity_profile"]
    n_bins = prof.shape[-1]
    frac = (np.arange(n_bins) + 0.5) / n_bins
    means, sems = [], []
    for p, vw in enumerate(res.param_values):
        v = np.asarray(prof[p][:, keep], dtype=float) / vw       # [S, K, B]
        line = v[..., :1] + (v[..., -1:] - v[..., :1]) * (frac - frac[0]) / (frac[-1] - frac[0])
        dev = np.sqrt(np.mean((v - line) ** 2, axis=-1)).mean(axis=-1)  # [S]
        means.append(dev.mean())
        sems.append(dev.std(ddof=1) / np.sqrt(dev.size) if dev.size > 1 else np.nan)
    return dict(mean=_list(means), sem=_list(sems))


def grain_mass(res, path: str | None = None) -> np.ndarray:
    """The mean bulk grain mass of each seed `[S]`, from the packings of the sweep file
    (or, for a unit that sheared kept packings, of those)."""
    from jshear.io.read import read_packings
    for source in (path, res.params.get("packings")):
        if source and os.path.exists(source):
            try:
                saved, seeds, _ = read_packings(source)
            except ValueError:
                continue
            rows = [seeds.index(int(s)) for s in res.seeds]
            return np.asarray(saved["mass"], dtype=float)[rows].mean(axis=1)
    raise ValueError("the E_kin split needs the grains' masses: no packings found")


SPLIT_BLOCKS = 10   # time blocks of the kept window for the split's within-seed errors


def ekin_split(res, discard, mass) -> dict:
    """E_kin / v_w^2 split into where it lives, per v_w `[P]` (mean over seeds; error the
    larger of the seeds' and the SPLIT_BLOCKS time blocks' within seeds), from the
    profile series (velocity_profile, profile_count) after `discard`:

    - `flow`: the mean flow's, 1/2 m sum_b N_b v_b^2 of each seed's mean profile over the
      kept window (v_b the mean v_x of the grains in bin b, N_b their mean number);
    - `profile`: the record windows' profiles' fluctuations about it (moving bands);
    - `grains`: the rest, E_kin less the windows' profile energy (the grains' own
      velocities about their window's profile, v_z included);
    - `total`: E_kin / v_w^2, and `total_eff`: E_kin / v_eff^2, with v_eff half the mean
      profile's speed difference between the end bins, the shear the bulk gets once the
      walls' slip is taken out;
    - `linear`: a linear profile's 1/2 m sum_b N_b v_b^2 / v_w^2 without slip.
    `half` repeats flow, grains and total over the kept window's first and last halves
    (their difference: does the split still drift?), where it keeps 4 records or more.
    """
    from jshear.observables import ensemble_mean_sem
    t = res.data["time"][:res.n_recorded]
    keep = np.flatnonzero(t > discard)
    n_bins = res.data["velocity_profile"].shape[-1]
    line = 1.0 - 2.0 * (np.arange(n_bins) + 0.5) / n_bins  # bottom +v_w, top -v_w

    def parts(p, rows):
        vw = float(res.param_values[p])
        v = np.asarray(res.data["velocity_profile"][p][:, rows], dtype=float)   # [S, K, B]
        n = np.asarray(res.data["profile_count"][p][:, rows], dtype=float)
        ekin = np.asarray(res.data["ekin"][p][:, rows], dtype=float).mean(axis=1)  # [S]
        n_mean = n.mean(axis=1)
        v_mean = (n * v).sum(axis=1) / np.maximum(n.sum(axis=1), 1e-300)        # [S, B]
        m = mass[:, None]
        flow = 0.5 * (m * n_mean * v_mean**2).sum(axis=1)
        window = 0.5 * mass * (n * v**2).sum(axis=2).mean(axis=1)
        v_eff = 0.5 * (v_mean[:, 0] - v_mean[:, -1])
        return dict(total=ekin / vw**2, flow=flow / vw**2, profile=(window - flow) / vw**2,
                    grains=(ekin - window) / vw**2, total_eff=ekin / v_eff**2,
                    v_eff=v_eff / vw,
                    linear=0.5 * mass * (n_mean * line**2).sum(axis=1))

    def mean_sem(rows, blocks=0):
        """Means over seeds; the error the larger of the seeds' and, with `blocks`, the
        time-block error of observables.ensemble_mean_sem over each seed's values in that
        many contiguous blocks of `rows` (equal weights)."""
        P = len(res.param_values)
        per_p = [parts(p, rows) for p in range(P)]
        chunks = np.array_split(rows, blocks) if blocks and rows.size >= 2 * blocks else []
        per_block = [[parts(p, c) for c in chunks] for p in range(P)]
        out = {}
        for key in per_p[0]:
            x = np.array([d[key] for d in per_p])                                  # [P, S]
            S = x.shape[1]
            sem = x.std(axis=1, ddof=1) / np.sqrt(S) if S > 1 else np.full(P, np.nan)
            if chunks:
                b = np.array([[d[key] for d in row] for row in per_block])         # [P, B, S]
                by_time = ensemble_mean_sem(b.swapaxes(1, 2), np.ones(len(chunks)))
                sem = np.fmax(sem, by_time["sem_time"])
            out[key] = dict(mean=_list(x.mean(axis=1)), sem=_list(sem))
        return out

    half = keep.size // 2
    out = mean_sem(keep, SPLIT_BLOCKS)
    if half >= 2:
        first, last = mean_sem(keep[:half]), mean_sem(keep[half:])
        out["half"] = {key: dict(first=first[key]["mean"], last=last[key]["mean"],
                                 first_sem=first[key]["sem"], last_sem=last[key]["sem"])
                       for key in ("total", "flow", "grains")}
    return out


SETTLE_BLOCK = 5.0      # time units per batch of the truncation rule
MIN_KEPT = 50.0         # time units after the least transient before steady values


def mser(x) -> int:
    """The MSER truncation point of a series (White 1997, "An effective truncation
    heuristic for bias reduction in simulation output"): the d that minimises the
    standard error of the mean of x[d:], sum((x[d:] - mean)^2) / (n - d)^2, over the
    first half of x. Trends and a start-up both raise it; steady noise does not."""
    x = np.asarray(x, dtype=float)
    n = x.size
    best, best_d = np.inf, 0
    for d in range(n // 2 + 1):
        tail = x[d:]
        value = np.sum((tail - tail.mean()) ** 2) / (n - d) ** 2
        if value < best:
            best, best_d = value, d
    return best_d


def settling(res, minimum: float, names=("ekin", "stress")):
    """Each v_w's transient, from the data: the MSER truncation point (`mser`) of the
    seed-mean series in batches of SETTLE_BLOCK time units, the later of E_kin's and the
    stress's.

    Returns:
      (discard [P]: max(minimum, the truncation point), settled [P]: whether the point
      lies inside the first half, short of MSER's limit; at the limit the series is
      still changing at the end and the kept part is not steady).
    """
    n = res.n_recorded
    t = res.data["time"][:n]
    starts = np.arange(0.0, t[-1] - SETTLE_BLOCK / 2, SETTLE_BLOCK)
    discards, settled = [], []
    for p in range(len(res.param_values)):
        end, ok = 0.0, True
        for name in names:
            x = np.asarray(res.data[name][p, :, :n], dtype=float).mean(axis=0)  # [T]
            batches = [x[(t > a) & (t <= a + SETTLE_BLOCK)].mean() for a in starts]
            d = mser(batches)
            ok = ok and d < len(batches) // 2 - 1
            end = max(end, d * SETTLE_BLOCK)
        discards.append(max(minimum, end))
        settled.append(bool(ok))
    return np.array(discards), np.array(settled)


def _pick(by_discard: dict, discards) -> object:
    """Row p of the result computed with discards[p], for nested dicts / lists whose
    leaves are lists with the parameter axis first."""
    first = by_discard[discards[0]]
    if isinstance(first, dict):
        return {k: _pick({d: v[k] for d, v in by_discard.items()}, discards) for k in first}
    if first is None:
        return None
    return [by_discard[d][p] for p, d in enumerate(discards)]


def dem_summary(res, discard, adaptive: bool = True, path: str | None = None):
    """The summary of a DEM part. `discard` is the transient left out; with `adaptive`,
    the least one: each v_w's own is longer where its E_kin or stress is still settling
    (`settling`). `path`: its sweep file (the packings' masses, for `ekin_split`)."""
    n = res.n_recorded
    t_rec = n * res.time_per_record
    out = dict(model="dem", vw=_list(res.param_values), seeds=len(res.seeds),
               params={k: res.params.get(k) for k in ("n_grains", "lx", "wall_spacing",
                                                       "polydispersity", "wall_grain_diameter",
                                                       "duration", "sample_every", "mu",
                                                       "n_wall", "dt", "contact_kernel")},
               t_recorded=t_rec, complete=bool(res.complete), discard=discard,
               transients=transients(res))
    if t_rec - discard < MIN_KEPT:
        return out  # too little after the transient yet for steady values
    discards, settled = settling(res, discard)
    if not adaptive:
        discards = np.full(len(discards), discard)
    # MSER's limit (half the run) caps its point, never the least transient.
    discards = np.maximum(np.minimum(discards, 0.5 * t_rec), discard).tolist()
    kept = t_rec - np.array(discards)
    values = sorted(set(discards))

    def per_value(fn):
        return _pick({d: fn(d) for d in values}, discards)

    gap = np.array(per_value(lambda d: _list(res.mean("gap", d))), dtype=float)
    out.update(t_kept=float(kept.min()), discards=_list(discards), settled=settled.tolist(),
               kept=_list(kept), strain_kept=_list(2 * res.param_values * kept / gap),
               means=per_value(lambda d: _means(res, DEM_MEANS + ("avalanche_sizes",), d)),
               drift={name: per_value(lambda d: block_drift(res, name, d))
                      for name in ("stress", "ekin")},
               avalanches=per_value(lambda d: _histograms(res, d)))
    prof = per_value(lambda d: {k: _list(v) for k, v in
                                res.stats("velocity_profile", d).items() if k != "wall_s"})
    mean, sem = np.array(prof["mean"], float), np.array(prof["sem"], float)
    n_bins = int(res.params["n_profile_bins"])
    rw = 0.5 * float(res.params["wall_grain_diameter"])
    # Bin centres per v_w from that v_w's own gap (the bins follow the top wall).
    z = rw + (np.arange(n_bins) + 0.5)[None, :] / n_bins * (gap[:, None] - 2 * rw)
    vw = res.param_values[:, None]
    out["profile"] = dict(z=_list(z), v=_list(mean / vw), sem=_list(sem / vw),
                          samples=per_value(lambda d: profile_samples(res, d)))
    out["localisation"] = per_value(lambda d: localisation(res, d))
    # Wall slip: the mean v_x in the bin next to each wall, against the wall's own speed
    # (bottom +v_w, top -v_w): 1 - v/v_w at the bottom, 1 + v/v_w at the top.
    v = mean / vw
    out["wall_slip"] = dict(bottom=_list(1 - v[:, 0]), top=_list(1 + v[:, -1]),
                            sem=_list(sem[:, [0, -1]].max(axis=1) / vw[:, 0]))
    if "profile_count" in res.data and "velocity_profile" in res.data:
        mass = grain_mass(res, path)
        out["ekin_split"] = per_value(lambda d: ekin_split(res, d, mass))
    out.update(noise_entries(res, per_value))
    return out


# -- n_sb's noise floor, its settling and the records' correlation times --------------

NULL_DRAWS = 4000   # band-free profiles per v_w for n_sb's noise floor


def band_noise(res, discard, draws: int = NULL_DRAWS, seed: int = 0) -> dict:
    """n_sb's noise floor per v_w: what the paper's rule (`observables.shear_band_count`,
    the part's bins, span and cap) counts on profiles that have no band, a straight
    profile through the ends of the kept mean profile plus noise of the measured size.
    The noise is each record window's deviation from its member's kept mean profile,
    whose rms over the bins is sigma; two nulls:

    - "white": independent normal noise of rms sigma in each bin. Neighbouring bins'
      noise is correlated in the runs (a grain spans bins), so this counts more noise
      crossings than the runs' noise would make: an upper bound.
    - "surrogate": measured deviations (windows drawn at random from every member) with
      their Fourier phases randomised: the same spatial spectrum, so the same
      correlation between bins, and no band left in place. Bands that move add to the
      deviations' power, so this floor is an upper bound too, and n_sb above it a lower
      one.
    - "difference": the same, of successive windows' differences over sqrt 2 (the
      spectrum of what changes from one window to the next).

    On a straight profile the rule's count hardly depends on the noise's size, since
    its threshold is set by the noise itself: white noise of rms 1e-4 to 0.3 v_w gives
    2.4-2.5 bands at 20 bins, 4.0-4.5 at 39, 7.5-7.8 at 78 and 13-15 at 157 (2000
    draws each, span 5 bins). The floors differ by the noise's spatial spectrum and grow with the number
    of bins; where the runs count fewer bands than a floor, their bands, which set a
    higher threshold, are what the rule counts.

    Windows with and without a plastic event are both drawn (the rule's count only
    counts the first).

    Returns:
      {sigma, sigma_difference [P] (rms, in v_w), white, surrogate, difference and
      their *_sem [P] (bands per null profile), raw [P] (n_sb as the record's mean:
      over the windows with an event)}.
    """
    import jax
    import jax.numpy as jnp

    import jshear
    from jshear import observables
    t = res.data["time"][:res.n_recorded]
    keep = np.flatnonzero(t > discard)
    span = int(res.params["span_bins"])
    cap = float(res.params.get("band_cap", 3.0))
    B = int(res.params["n_profile_bins"])
    count = jax.jit(jax.vmap(lambda v: observables.shear_band_count(v, span, cap)))

    def floor(null):
        with jshear.x64():
            bands = np.asarray(count(jnp.asarray(null)), dtype=float)
        return bands.mean(), bands.std(ddof=1) / np.sqrt(bands.size)
    def randomised(deviations, rng):
        spectrum = np.fft.rfft(deviations[rng.integers(0, deviations.shape[0], draws)], axis=1)
        phase = np.exp(2j * np.pi * rng.random(spectrum.shape))
        phase[:, 0] = 1.0
        if B % 2 == 0:
            phase[:, -1] = np.sign(np.cos(2 * np.pi * rng.random(draws)))
        return np.fft.irfft(spectrum * phase, n=B, axis=1)
    out = {k: [] for k in ("sigma", "sigma_difference", "white", "white_sem", "surrogate",
                           "surrogate_sem", "difference", "difference_sem")}
    for p, vw in enumerate(res.param_values):
        # Draws seeded by v_w: a v_w's floor is the same in a unit and in the whole part.
        rng = np.random.default_rng([seed, int(round(float(vw) * 1e6))])
        v = np.asarray(res.data["velocity_profile"][p][:, keep], dtype=float) / vw  # [S, K, B]
        dev = (v - v.mean(axis=1, keepdims=True)).reshape(-1, v.shape[-1])
        diff = (np.diff(v, axis=1) / np.sqrt(2)).reshape(-1, v.shape[-1])
        ends = v.mean(axis=(0, 1))[[0, -1]]
        line = np.linspace(ends[0], ends[1], B)
        sig = float(np.sqrt(np.mean(dev ** 2)))
        white = floor(line + rng.normal(0.0, sig, size=(draws, B)))
        surrogate = floor(line + randomised(dev, rng))
        difference = floor(line + randomised(diff, rng))
        for key, value in (("sigma", sig), ("sigma_difference", float(np.sqrt(np.mean(diff ** 2)))),
                           ("white", white[0]), ("white_sem", white[1]),
                           ("surrogate", surrogate[0]), ("surrogate_sem", surrogate[1]),
                           ("difference", difference[0]), ("difference_sem", difference[1])):
            out[key].append(value)
    out = {k: _list(v) for k, v in out.items()}
    out["raw"] = _list(res.stats("n_sb", discard)["mean"])
    return out


def n_sb_settling(res, discard) -> dict:
    """MSER (`mser`) on n_sb: the seed-mean count over the windows with a plastic event,
    in batches of SETTLE_BLOCK time units, per v_w: its truncation point (time units),
    whether it lies inside the first half (settled), and whether the discard used holds
    it (within)."""
    n = res.n_recorded
    t = res.data["time"][:n]
    starts = np.arange(0.0, t[-1] - SETTLE_BLOCK / 2, SETTLE_BLOCK)
    point, settled = [], []
    for p in range(len(res.param_values)):
        bands = np.asarray(res.data["n_sb"][p, :, :n], dtype=float).sum(axis=0)
        events = np.asarray(res.data["plastic_events"][p, :, :n], dtype=float).sum(axis=0)
        batches = []
        for a in starts:
            sel = (t > a) & (t <= a + SETTLE_BLOCK)
            batches.append(bands[sel].sum() / max(events[sel].sum(), 1.0))
        d = mser(batches)
        point.append(d * SETTLE_BLOCK)
        settled.append(bool(d < len(batches) // 2 - 1))
    return dict(point=_list(point), settled=settled,
                within=[bool(x <= discard + 1e-9) for x in point])


def integrated_time(x, c: float = 5.0) -> float:
    """The integrated autocorrelation time of a series in samples, 1 + 2 sum of its
    normalised autocorrelation, summed up to Sokal's automatic window (the first M with
    M >= c tau(M))."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = x.size
    if n < 4 or not np.any(x):
        return float("nan")
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0]
    tau = 2 * np.cumsum(acf) - 1
    window = np.arange(n) >= c * tau
    m = int(np.argmax(window)) if window.any() else n - 1
    return float(tau[m])


def correlation_times(res, discard, names=("stress", "ekin", "n_sb")) -> dict:
    """Per record and v_w: the integrated autocorrelation time (time units) of each
    member's kept series, mean over the members; the error of the mean it gives
    (std sqrt(2 tau / T) per member, over seeds as 1 / sqrt(S)); and the records'
    block length (time units) in the kept window: blocks shorter than a few tau give
    errors too small."""
    t = res.data["time"][:res.n_recorded]
    keep = np.flatnonzero(t > discard)
    T = keep.size * res.time_per_record
    out = {}
    for name in names:
        taus, sems = [], []
        for p in range(len(res.param_values)):
            x = np.asarray(res.data[name][p][:, keep], dtype=float)    # [S, K]
            tau = np.array([integrated_time(m) for m in x]) * res.time_per_record
            taus.append(float(np.nanmean(tau)))
            var = x.var(axis=1, ddof=1)
            sems.append(float(np.sqrt(np.mean(var * 2 * tau / T) / x.shape[0])))
        out[name] = dict(tau=_list(taus), sem_tau=_list(sems))
    starts = np.asarray(res.block_start)
    length = float(np.median(np.diff(starts))) if starts.size > 1 else res.n_recorded * res.time_per_record
    out["block_length"] = _list(np.full(len(res.param_values), length))
    return out


def noise_entries(res, per_value) -> dict:
    """The noise floor, n_sb's settling and the correlation times of a finished DEM
    run whose series hold the profile and n_sb (none otherwise)."""
    if not res.complete or not all(k in res.data for k in ("velocity_profile", "n_sb",
                                                             "plastic_events")):
        return {}
    return dict(noise=per_value(lambda d: band_noise(res, d)),
                n_sb_settling=per_value(lambda d: n_sb_settling(res, d)),
                correlation=per_value(lambda d: correlation_times(res, d)))


# The errors the size series aims at (studies/open_questions.ipynb): the n_sb maximum's
# and the stress minimum's neighbouring v_w differ by ~0.1-0.3 and ~0.005-0.01.
PLAN_TARGETS = {"n_sb": 0.05, "stress": 0.002}


def plan_rows(res, discard) -> dict:
    """`jshear.plan` of a finished unit (one v_w) as its own pilot, at its seeds: for
    each target error of PLAN_TARGETS, the duration it needs, its estimated wall seconds
    and the unit's own error: {name: [row]} (a row per v_w, as the part's rows join)."""
    import jshear
    out = {}
    for name, target in PLAN_TARGETS.items():
        plan = jshear.plan(res, name, target_sem=target, discard=discard)
        out[name] = [dict(target=target, duration=plan["duration"],
                          wall_s=round(plan["estimated_wall_s"]),
                          sem=_opt(plan["pilot_sem"][0]))]
    return out


def meso_summary(res):
    out = dict(model="meso", delta=_list(res.param_values), seeds=len(res.seeds),
               params={k: res.params.get(k) for k in ("L", "steps", "burn_in", "merge_gap")},
               complete=bool(res.complete), n_recorded=int(res.n_recorded))
    if res.n_recorded:
        out.update(means=_means(res, MESO_MEANS + ("avalanche_sizes",), 0.0),
                   avalanches=_histograms(res, 0.0))
    return out


def summarise_part(name: str, res=None) -> dict:
    """Summarise one part (its Result, or its file) into summary.json. A unit of a split
    part goes into units.json, and the part's entry in summary.json is rejoined from its
    finished units (`join`)."""
    import jshear
    if res is None:
        res = jshear.load(study.path_of(name))
    model, _, discard = study.parts()[name]
    part = study.part_of(name)
    if model == "dem":
        entry = dem_summary(res, discard, adaptive=(part or name) in study.ADAPTIVE_DISCARD,
                            path=study.path_of(name))
    else:
        entry = meso_summary(res)
    entry["cost"] = cost(name)
    if model == "dem" and res.complete and part in study.SIZES and "discards" in entry:
        # At the unit's own transient (MSER's), the one its figures use.
        entry["plan"] = plan_rows(res, max(entry["discards"]))
    if part is not None:
        units = load(study.UNITS)
        units[name] = entry
        save(study.UNITS, units)
        joined = join(part, units)
        if joined is None:
            return entry
        name, entry = part, joined
    summary = load()
    summary[name] = entry
    save(study.SUMMARY, summary)
    return entry


# Entries' keys whose leaves all have the v_w axis first; transients' ekin and stress too.
ROW_KEYS = ("vw", "discards", "settled", "kept", "strain_kept", "means", "drift",
            "avalanches", "profile", "localisation", "wall_slip", "ekin_split", "plan",
            "noise", "n_sb_settling", "correlation")


def _concat(rows: list):
    """Nested dicts of lists joined along their first axis; a key some rows lack (a
    unit summarised before it existed) is None in theirs."""
    if isinstance(rows[0], dict):
        keys = list(dict.fromkeys(k for r in rows for k in r))
        return {k: _concat([r[k] if k in r else _blank(next(x[k] for x in rows if k in x))
                            for r in rows]) for k in keys}
    return [x for r in rows for x in r]


def _blank(row):
    """A unit's row (nested dicts of one-element lists) with None for every value."""
    if isinstance(row, dict):
        return {k: _blank(v) for k, v in row.items()}
    return [None] * len(row)


def join(part: str, units: dict) -> dict | None:
    """A split part's entry from its finished units (v_w in order), as the whole sweep's
    would be: every v_w row is computed from that v_w's members alone. None while no
    unit is finished. `units_done` counts the v_w rows it holds, `units` those of the
    part; `complete` is whether they are all there."""
    done = [units[u] for u in study.units(part) if u in units and units[u]["complete"]]
    if not done:
        return None
    entry = {k: v for k, v in done[0].items() if k not in ROW_KEYS}
    for key in ROW_KEYS:
        have = [u[key] for u in done if key in u]
        if have:  # units summarised before a key existed: None in their rows
            entry[key] = _concat([u.get(key, _blank(have[0])) for u in done])
    tr = done[0]["transients"]
    entry["transients"] = dict(tr, **{k: _concat([u["transients"][k] for u in done])
                                      for k in ("ekin", "stress")})
    if "t_kept" in entry:
        entry["t_kept"] = min(u["t_kept"] for u in done)
    entry["complete"] = len(done) == len(study.units(part))
    entry["units_done"] = len(done)
    entry["units"] = len(study.units(part))
    entry["cost"] = cost(part)
    return entry


def cost(name: str) -> dict:
    """The measured cost so far, from studies/costs.jsonl: wall seconds summed over the
    chunks, and the sweep's own timing (cumulative over its resumed calls: its last row).
    A split part's timing is its packings' and its finished units' summed: the one
    sweep's; its wall_s counts every chunk run, units restarted in a later sitting
    included."""
    rows = study.read_costs()
    if name in study.SPLIT:
        own = [r for r in rows if study.part_of(r["part"]) == name]
        last = {}
        for r in own:
            last[r["part"]] = r
        sweeps = [last[u] for u in [f"{name}/packings"] + study.units(name)
                  if u in last and (u.endswith("/packings") or last[u]["complete"])]
        timing = {}
        for r in sweeps:
            for k, v in r["timing"].items():
                timing[k] = round(timing.get(k, 0.0) + v, 3)
    else:
        own = [r for r in rows if r["part"] == name]
        timing = own[-1]["timing"] if own else {}
    return dict(wall_s=round(sum(r["wall_s"] for r in own), 1), calls=len(own),
                devices=sorted({r["devices"] for r in own}), timing=timing)


def load(path=None) -> dict:
    """summary.json (or another of the study's JSON files) as a dict; {} if absent."""
    path = study.SUMMARY if path is None else path
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    return {}


def save(path, data: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=None, separators=(",", ":"), sort_keys=True)
    os.replace(tmp, path)


def rejoin(parts=None) -> list:
    """Rebuild summary.json's entries of split parts (all, or `parts`) from their
    finished units in units.json, without their files (which don't outlive a sitting).
    Returns the parts rejoined."""
    units = load(study.UNITS)
    summary = load()
    done = []
    for part in parts or study.SPLIT:
        entry = join(part, units)
        if entry is not None:
            summary[part] = entry
            done.append(part)
    save(study.SUMMARY, summary)
    return done


def main(argv=None):
    """Summarise every part found in the data folder; a file held open by a running
    study (HDF5 locks it) is read from the copy taken after its last chunk. With
    `--rejoin [part ...]`, rebuild the split parts' entries from units.json alone."""
    import sys
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--rejoin"]:
        print("rejoined:", ", ".join(rejoin(argv[1:] or None)))
        return
    import jshear
    for name in study.parts():
        if name.endswith("/packings"):
            continue
        path = study.path_of(name)
        for source in (path, path + ".bak"):
            if not os.path.exists(source):
                continue
            try:
                res = jshear.load(source)
            except (OSError, ValueError) as err:
                print(f"{source}: {err}")
                continue
            summarise_part(name, res)
            print("summarised", name, "from", os.path.basename(source))
            break


if __name__ == "__main__":
    main()
