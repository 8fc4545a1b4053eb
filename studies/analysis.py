"""The study's figures, claims and costs from its summary (`summary.json`), so that the
notebook reads like the paper and runs without the large sweep files.

Every function takes the summary (a dict, `load()`) or one part's entry of it.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
# The notebook reads this one (another with JSHEAR_STUDY_SUMMARY, as the tests do).
SUMMARY = os.environ.get("JSHEAR_STUDY_SUMMARY", os.path.join(HERE, "summary.json"))
SIZES = {"dem40": "lx = 40 (3200 grains)", "dem20": "lx = 20 (800 grains)"}
MESO_OF = {"dem40": "meso78", "dem20": "meso40"}
CORES = 2
# The paper's full study: 15 seeds x 1e5 time units at each v_w.
PAPER_SEEDS, PAPER_TIME = 15, 1e5


def load(path: str = SUMMARY) -> dict:
    with open(path) as f:
        return json.load(f)


def arr(x) -> np.ndarray:
    return np.array(x, dtype=float)  # None (NaN in JSON) -> nan


def mean_sem(entry: dict, name: str):
    m = entry["means"][name]
    return arr(m["mean"]), arr(m["sem"])


def status_line(name: str, entry: dict) -> str:
    """What a part holds: recorded time, kept time, complete or not."""
    t = entry.get("t_recorded")
    if entry["model"] == "meso":
        return f"{name}: {'complete' if entry['complete'] else 'partial'}"
    total = entry["params"]["duration"]
    line = (f"{name}: {t:.0f} of {total:.0f} time units recorded, "
            f"{'complete' if entry['complete'] else 'in progress'}")
    if "discards" not in entry:
        return line + f"; nothing yet after the {entry['discard']:.0f}-unit transient"
    vw, d = arr(entry["vw"]), arr(entry["discards"])
    line += "; transient discarded per v_w: " + ", ".join(
        f"{v:g}: {x:.0f}" for v, x in zip(vw, d))
    unsettled = [f"{v:g}" for v, ok in zip(vw, entry["settled"]) if not ok]
    if unsettled:
        line += f"; still settling at the end at v_w = {', '.join(unsettled)}"
    if entry.get("units_done", 0) < entry.get("units", 0):
        line += (f"; run one v_w at a time: {entry['units_done']} of {entry['units']} v_w "
                 "finished, the others not yet run")
    return line


def rows_of(entry: dict, values, key: str = "vw") -> list:
    """The rows of an entry at the given parameter values, those it holds (a part run
    one v_w at a time holds only its finished ones)."""
    have = arr(entry[key])
    return [int(np.flatnonzero(np.isclose(have, v))[0]) for v in values
            if np.isclose(have, v).any()]


# -- transients (Fig. 1) ---------------------------------------------------------------

def coarse_transient(entry: dict, name: str, per_decade: int = 10):
    """The per-seed windows merged into ~`per_decade` log windows per decade of time
    (exact record-weighted means): (time [K], values [P, S, K])."""
    tr = entry["transients"]
    edges = np.array(tr["edges"])
    counts = np.diff(edges)
    vals = arr(tr[name])                                       # [P, S, W]
    t = arr(tr["time"])
    group = np.floor(per_decade * np.log10(np.maximum(t, 1e-12))).astype(int)
    keys = np.unique(group)
    out_t, out_v = [], []
    for k in keys:
        sel = group == k
        w = counts[sel]
        out_t.append(np.sum(t[sel] * w) / w.sum())
        out_v.append(np.sum(vals[..., sel] * w, axis=-1) / w.sum())
    return np.array(out_t), np.stack(out_v, axis=-1)


def strain_of(entry: dict, time: np.ndarray) -> np.ndarray:
    """Shear strain 2 v_w t / gap `[P, K]` (gap: the steady mean, else the estimate)."""
    from jshear.dem.config import PACKED_FRACTION, grain_area
    vw = arr(entry["vw"])
    if "means" in entry:
        gap = mean_sem(entry, "gap")[0]
    else:  # the model's own estimate of the packing's height, plus the walls' grains
        p = entry["params"]
        height = grain_area(p["n_grains"], p["polydispersity"]) / (p["lx"] * PACKED_FRACTION)
        gap = np.full(vw.shape, height + p["wall_grain_diameter"])
    return 2 * vw[:, None] * time[None, :] / gap[:, None]


def overshoot(entry: dict, name: str, strain_range=(0.01, 0.5), start_up: float = 1.0,
              kind: str = "max"):
    """The transient's extreme against the steady level, per v_w: the largest
    (kind="max") or smallest ("min") seed-mean value over log windows (10 per decade) in
    `strain_range` (and after `start_up` time units, past the walls' start-up impulse),
    divided by the steady mean. Its error is the seeds' scatter of the same ratio (each
    seed at the seed-mean extreme's window). E_kin starts from rest, below its steady
    level: a peak above 1 by several errors is an overshoot. The stress starts above
    (the start-up): a low below 1 by several errors is an undershoot. Either way the
    transient is non-monotonic.

    Returns:
      (ratio [P], sem [P]).
    """
    t, v = coarse_transient(entry, name)
    strain = strain_of(entry, t)
    steady = mean_sem(entry, name)[0]
    ratio, sem = [], []
    for p in range(v.shape[0]):
        ok = (strain[p] >= strain_range[0]) & (strain[p] <= strain_range[1]) & (t > start_up)
        if not ok.any():
            ratio.append(np.nan), sem.append(np.nan)
            continue
        seed_mean = v[p].mean(axis=0)
        pick = np.argmax if kind == "max" else np.argmin
        k = np.flatnonzero(ok)[pick(seed_mean[ok])]
        per_seed = v[p, :, k] / steady[p]
        ratio.append(seed_mean[k] / steady[p])
        sem.append(per_seed.std(ddof=1) / np.sqrt(per_seed.size))
    return np.array(ratio), np.array(sem)


def plot_transients(entry: dict, axes, title: str = ""):
    """Fig. 1: seed-mean E_kin and stress against the strain, one line per v_w (log
    windows); the stress axis leaves out the walls' start-up impulse."""
    from jshear.plots import clip_start_up
    vw = arr(entry["vw"])
    for ax, name in zip(axes, ("ekin", "stress")):
        t, v = coarse_transient(entry, name, per_decade=20)
        strain = strain_of(entry, t)
        lines = []
        for p in range(len(vw)):
            y = v[p].mean(axis=0)
            ax.plot(strain[p], y, lw=1, label=f"$v_w$ = {vw[p]:g}")
            lines.append(y)
        ax.set_xscale("log")
        ax.set_xlabel(r"shear strain $\gamma$")
        if name == "ekin":
            ax.set_yscale("log")
            ax.set_ylabel(r"$E_{kin}$")
        else:
            ax.set_ylabel(r"$\sigma_{xz}/\sigma_{zz}$")
            clip_start_up(ax, t, lines, 1.0)
        ax.set_title(f"{title}: {'E_kin' if name == 'ekin' else 'stress'}", fontsize="medium")
    axes[0].legend(fontsize="x-small", ncol=2)


# -- avalanches (Figs. 2 and 5) --------------------------------------------------------

def plot_avalanches(entry: dict, ax, key: str = "vw", select=None, label: str = "$v_w$"):
    from jshear.plots import readable_log_ticks
    values = arr(entry[key])
    select = range(len(values)) if select is None else select
    for p in select:
        h = entry["avalanches"][p]
        s, dens = arr(h["s"]), arr(h["p"])
        ok = dens > 0
        ax.loglog(s[ok], dens[ok], marker="o", ms=3, lw=1, label=f"{label} = {values[p]:g}")
    ax.set_xlabel("s (time units)")
    ax.set_ylabel("P(s)")
    ax.legend(fontsize="x-small")
    readable_log_ticks(ax.xaxis)


def size_quantile(hist: dict, q: float) -> float:
    """The q-quantile of the avalanche sizes, from the log-binned counts (geometric
    interpolation in the bin)."""
    counts = np.array(hist["counts"], dtype=float)
    s = arr(hist["s"])
    if counts.sum() == 0:
        return np.nan
    cum = np.cumsum(counts) / counts.sum()
    k = int(np.searchsorted(cum, q))
    return float(s[min(k, len(s) - 1)])


def power_law_slope(hist: dict, upto_quantile: float = 0.9) -> float:
    """Least-squares slope of log P(s) against log s over the bins up to the
    `upto_quantile` size (the power-law part, below the cutoff)."""
    s, dens = arr(hist["s"]), arr(hist["p"])
    s_hi = size_quantile(hist, upto_quantile)
    ok = (dens > 0) & (s <= s_hi)
    if ok.sum() < 3:
        return np.nan
    return float(np.polyfit(np.log(s[ok]), np.log(dens[ok]), 1)[0])


# -- profiles (Fig. 3) -----------------------------------------------------------------

def plot_profiles(entry: dict, ax, select=None):
    """Time-mean v_x(z)/v_w per v_w with its error band."""
    vw = arr(entry["vw"])
    prof = entry["profile"]
    z, v, e = arr(prof["z"]), arr(prof["v"]), arr(prof["sem"])
    select = range(len(vw)) if select is None else select
    for p in select:
        ax.plot(v[p], z[p], lw=1.2, label=f"$v_w$ = {vw[p]:g}")
        ax.fill_betweenx(z[p], v[p] - e[p], v[p] + e[p], alpha=0.2, lw=0)
    ax.set_xlabel(r"$v_x / v_w$")
    ax.set_ylabel("z (d)")
    ax.legend(fontsize="x-small")


def plot_profile_samples(entry: dict, ax, vw: float):
    """Instantaneous (0.1 time unit) profiles of one seed at one v_w (Fig. 3 a-d)."""
    values = arr(entry["vw"])
    p = int(np.argmin(np.abs(values - vw)))
    smp = entry["profile"]["samples"]
    z = arr(entry["profile"]["z"])[p]
    for k, t in enumerate(smp["time"][p]):
        ax.plot(arr(smp["v"])[p, k], z, lw=1, label=f"t = {t:.0f}")
    ax.set_title(f"$v_w$ = {values[p]:g}", fontsize="medium")
    ax.set_xlabel(r"$v_x / v_w$")
    ax.legend(fontsize="x-small")


# -- the paper's claims ----------------------------------------------------------------

def extremum(values, sems, kind: str, draws: int = 4000, seed: int = 0):
    """Where a curve has its maximum (kind="max") or minimum: the index of the sampled
    extremum over `draws` normal draws of each point (mean, sem), the share of draws at
    the most frequent index, and whether the extremum lies inside (not at an end) by
    more than 2 combined errors from both ends."""
    rng = np.random.default_rng(seed)
    x = rng.normal(values, np.nan_to_num(sems), size=(draws, len(values)))
    idx = np.argmax(x, 1) if kind == "max" else np.argmin(x, 1)
    best = int(np.bincount(idx, minlength=len(values)).argmax())
    share = float(np.mean(idx == best))
    sign = 1 if kind == "max" else -1
    inner = 0 < best < len(values) - 1 and all(
        sign * (values[best] - values[end]) > 2 * math.hypot(sems[best], sems[end])
        for end in (0, len(values) - 1))
    return best, share, inner


def fmt(m, e, digits=3) -> str:
    """A value and its error, both to the error's second significant digit (the value
    alone to `digits` significant digits where there is no error)."""
    if not np.isfinite(m):
        return "n/a"
    if not np.isfinite(e) or e <= 0:
        return f"{m:.{digits}g}"
    decimals = max(0, 1 - int(math.floor(math.log10(e))))
    return f"{m:.{decimals}f} ± {e:.{decimals}f}"


def log_slope(x, y, y_err):
    """Weighted least-squares slope of ln y against ln x, and its error (from the
    points' errors, relative error y_err / y in ln y)."""
    lx, ly = np.log(x), np.log(y)
    w = (y / np.maximum(y_err, 1e-300)) ** 2
    xm = np.sum(w * lx) / w.sum()
    sxx = np.sum(w * (lx - xm) ** 2)
    slope = np.sum(w * (lx - xm) * (ly - np.sum(w * ly) / w.sum())) / sxx
    return float(slope), float(1 / math.sqrt(sxx))


def claims(summary: dict, part: str) -> list:
    """(claim, what jshear finds) rows for one DEM part and its matching model runs."""
    e = summary.get(part)
    if e is None or "means" not in e:
        return [("(no steady data yet)", status_line(part, e) if e else "not run")]
    vw = arr(e["vw"])
    rows = []
    if e.get("units_done", 0) < e.get("units", 0):
        rows.append(("v_w finished (a part run one v_w at a time)",
                     f"{', '.join(f'{v:g}' for v in vw)}: {e['units_done']} of {e['units']}; "
                     "the extrema and slopes below are over these alone"))
    # 1. The transients are non-monotonic below v_w ~ 0.3, simple relaxation above.
    for name, kind, what, rng in (("ekin", "max", "peak", (0.01, 0.5)),
                                  ("stress", "min", "low", (0.001, 1.0))):
        r, s = overshoot(e, name, rng, kind=kind)
        sign = 1 if kind == "max" else -1
        non_mono = [f"{v:g}" for v, a, b in zip(vw, r, s) if sign * (a - 1) > 3 * b]
        rows.append((f"{name} transient: {what} / steady level (strain {rng[0]:g}-{rng[1]:g}"
                     f"; non-monotonic where {'above' if kind == 'max' else 'below'} 1)",
                     ", ".join(f"{v:g}: {fmt(a, b)}" for v, a, b in zip(vw, r, s))
                     + f"; by > 3 errors at v_w = {', '.join(non_mono) or 'none'}"))
    # 2. Multiple simultaneous bands at intermediate v_w.
    n_sb, n_sb_e = mean_sem(e, "n_sb")
    k = int(np.nanargmax(n_sb))
    rows.append(("n_sb > 1 at intermediate v_w",
                 f"largest n_sb {fmt(n_sb[k], n_sb_e[k])} at v_w = {vw[k]:g}; "
                 f"n_sb > 1 + 2 errors at v_w = "
                 f"{[float(v) for v, a, b in zip(vw, n_sb, n_sb_e) if a > 1 + 2 * b] or 'none'}"))
    # 3. An n_sb maximum and a stress minimum at different v_w.
    stress, stress_e = mean_sem(e, "stress")
    bm, sm, im = extremum(n_sb, n_sb_e, "max")
    bs, ss, is_ = extremum(stress, stress_e, "min")
    rows.append(("n_sb maximum (paper: v_w = 0.3)",
                 f"at v_w = {vw[bm]:g} ({sm:.0%} of draws); inside the range by > 2 errors: "
                 f"{'yes' if im else 'no'}"))
    rows.append(("stress minimum, below the n_sb maximum's v_w",
                 f"at v_w = {vw[bs]:g} ({ss:.0%} of draws); inside the range by > 2 errors: "
                 f"{'yes' if is_ else 'no'}; stress {fmt(stress[bs], stress_e[bs])} against "
                 f"{fmt(stress[0], stress_e[0])} at v_w = {vw[0]:g}"))
    # 4. E_kin / v_w^2 flat at large v_w.
    ek, ek_e = mean_sem(e, "ekin")
    ratio, ratio_e = ek / vw**2, ek_e / vw**2
    top = vw >= 1
    if top.sum() >= 2:
        slope, slope_e = log_slope(vw[top], ratio[top], ratio_e[top])
        rows.append(("E_kin / v_w^2 flat at large v_w (log slope over v_w >= 1)",
                     f"slope {fmt(slope, slope_e)}; values "
                     + ", ".join(f"{v:g}: {fmt(a, b)}" for v, a, b in
                                 zip(vw[top], ratio[top], ratio_e[top]))))
    # 5. A P(s) power law whose cutoff moves in as v_w grows.
    q90 = [h["q90"] if h.get("q90") is not None else size_quantile(h, 0.9)
           for h in e["avalanches"]]
    slopes = [power_law_slope(h) for h in e["avalanches"]]
    rows.append(("P(s): 90 % size (time units) per v_w (cutoff moving in); avalanches",
                 ", ".join(f"{v:g}: {q:.3g}" for v, q in zip(vw, q90)) + "; "
                 + ", ".join(f"{h['n']}" for h in e["avalanches"])))
    rows.append(("P(s): 90 % size in strain units, 2 v_w s / gap",
                 ", ".join(f"{v:g}: {q * 2 * v / g:.3g}" for v, q, g in
                           zip(vw, q90, mean_sem(e, "gap")[0]))))
    rows.append(("P(s): log slope below the 90 % size",
                 ", ".join(f"{v:g}: {s:.2f}" for v, s in zip(vw, slopes))))
    # 6. Profiles from localised to linear.
    loc = e["localisation"]
    rows.append(("instantaneous profiles: rms distance from straight (0: linear)",
                 ", ".join(f"{v:g}: {fmt(a, b, 2)}" for v, a, b in
                           zip(vw, arr(loc["mean"]), arr(loc["sem"])))))
    # The model at the matching height.
    for gap in (2, 0):
        m = summary.get(f"{MESO_OF[part]}_gap{gap}")
        if m and "means" in m:
            d = arr(m["delta"])
            mn, me = mean_sem(m, "n_sb")
            ms, mse = mean_sem(m, "stress")
            b1, s1, _ = extremum(mn, me, "max")
            b2, s2, _ = extremum(ms, mse, "min")
            rows.append((f"model (L = {m['params']['L']}, merge_gap {gap}): n_sb max, "
                         "stress min (paper: Delta = 0.4 and lower)",
                         f"n_sb max {fmt(mn[b1], me[b1])} at Delta = {d[b1]:g} ({s1:.0%}); "
                         f"stress min {fmt(ms[b2], mse[b2])} at Delta = {d[b2]:g} ({s2:.0%})"))
    return rows


# -- wall roughness --------------------------------------------------------------------

def roughness_table(summary: dict) -> list:
    """(spacing, v_w, stress, E_kin/v_w^2, n_sb, slip bottom, slip top) per wall
    spacing."""
    rows = []
    for name in sorted(k for k in summary if k.startswith("walls")):
        e = summary[name]
        if "means" not in e:
            continue
        vw = arr(e["vw"])
        st, st_e = mean_sem(e, "stress")
        ek, ek_e = mean_sem(e, "ekin")
        nsb, nsb_e = mean_sem(e, "n_sb")
        slip = e["wall_slip"]
        for p, v in enumerate(vw):
            rows.append((e["params"]["wall_spacing"], v, fmt(st[p], st_e[p]),
                         fmt(ek[p] / v**2, ek_e[p] / v**2), fmt(nsb[p], nsb_e[p]),
                         f"{arr(slip['bottom'])[p]:.3f}", f"{arr(slip['top'])[p]:.3f}"))
    return rows


# -- cost ------------------------------------------------------------------------------

def cost_rows(summary: dict) -> list:
    """(part, wall hours, work, its unit, work per core-second overall, and in the shear
    (DEM) or run (model) phase alone) measured: the sweep's own timing, cumulative over
    its resumed calls."""
    rows = []
    for name, e in summary.items():
        c = e.get("cost", {})
        t = c.get("timing", {})
        if e["model"] == "dem":
            steps = t.get("prepare_particle_steps", 0) + t.get("shear_particle_steps", 0)
            phase = t.get("shear_particle_steps", 0), t.get("shear_s", np.nan)
            unit = "particle-steps"
        else:
            steps = t.get("burn_in_site_updates", 0) + t.get("run_site_updates", 0)
            phase = t.get("run_site_updates", 0), t.get("run_s", np.nan)
            unit = "site-updates"
        wall = t.get("total_s", c.get("wall_s", 0.0))
        rows.append((name, wall / 3600, steps, unit, steps / max(wall * CORES, 1e-9),
                     phase[0] / (phase[1] * CORES)))
    return rows


def paper_cost(summary: dict, part: str = "dem40") -> dict | None:
    """The paper's 15 seeds x 1e5 time units at this part's v_w and size, from its
    measured shear rate (particle-steps per core-second)."""
    e = summary.get(part)
    if not e:
        return None
    t = e["cost"]["timing"]
    if not t.get("shear_s"):
        return None
    rate = t["shear_particle_steps"] / (t["shear_s"] * CORES)
    # A part run one v_w at a time: the rate of its finished v_w, for all of them.
    n_vw = e.get("units", len(e["vw"]))
    steps = PAPER_SEEDS * n_vw * PAPER_TIME / e["params"]["dt"] * e["params"]["n_grains"]
    core_s = steps / rate
    return dict(rate=rate, particle_steps=steps, core_hours=core_s / 3600,
                hours_on_2_cores=core_s / CORES / 3600, n_vw=n_vw,
                rate_from_vw=[float(v) for v in e["vw"]])


def settling(entry: dict, name: str, rel_tol: float = 0.05, n_sem: float = 3.0):
    """When the transient is over, per v_w: the end of the last log window (10 per
    decade) whose seed mean is off the steady mean by more than `n_sem` of its seeds'
    standard errors plus `rel_tol` of the steady value (the walls' start-up impulse
    included). Returns (time [P], strain [P])."""
    t, v = coarse_transient(entry, name)
    edges_t = np.sqrt(t[:-1] * t[1:])
    ends = np.append(edges_t, t[-1])
    steady = mean_sem(entry, name)[0]
    strain = strain_of(entry, ends)
    out_t, out_g = [], []
    for p in range(v.shape[0]):
        m = v[p].mean(axis=0)
        e = v[p].std(axis=0, ddof=1) / np.sqrt(v.shape[1])
        off = np.abs(m - steady[p]) > n_sem * e + rel_tol * abs(steady[p])
        k = np.flatnonzero(off)
        last = k[-1] if k.size else -1
        out_t.append(ends[last] if last >= 0 else 0.0)
        out_g.append(strain[p, last] if last >= 0 else 0.0)
    return np.array(out_t), np.array(out_g)


def agreement(summary: dict, part: str, reference: str,
              names=("stress", "ekin", "n_sb", "gap")) -> list:
    """Per v_w both parts ran and record: (v_w, name, part's mean, its sem, the
    reference's mean, its sem, the difference in combined errors), each part with its
    own transient (its summary's discards): does a shorter run agree with a longer one?"""
    a, b = summary.get(part), summary.get(reference)
    if not (a and b and "means" in a and "means" in b):
        return []
    rows = []
    for p, vw in enumerate(a["vw"]):
        q = next((k for k, v in enumerate(b["vw"]) if abs(v - vw) < 1e-9), None)
        if q is None:
            continue
        for name in names:
            m1, s1 = (x[p] for x in mean_sem(a, name))
            m2, s2 = (x[q] for x in mean_sem(b, name))
            z = (m1 - m2) / np.hypot(s1, s2) if np.hypot(s1, s2) > 0 else np.nan
            rows.append((vw, name, m1, s1, m2, s2, z))
    return rows
