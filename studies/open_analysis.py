"""The open questions' figures and verdicts (`open_questions.ipynb`) from the
study's summary: whether E_kin / v_w^2 flattens at large v_w (Fig. 6), and what the
height H does to the n_sb maximum and the stress minimum at a fixed width.

Every function takes the summary (`analysis.load()`) or one part's entry of it.
"""

from __future__ import annotations

import math

import numpy as np

import analysis as A
import layout

# lx = 20 at four heights: the paper study's dem20 (H ~ 40) and the size series
# (layout.SIZES); `size_rows` puts them in order of height.
HEIGHTS = ("dem20",) + tuple(layout.SIZES)
# The model at L = 20-640, doubling: the open questions' (layout.MESO_L) and meso40.
MESO_L = tuple(sorted((40,) + layout.MESO_L))
# Fig. 6's long runs and the short runs of the paper study at the same sizes.
LONG = {"long20": "dem20", "long40": "dem40"}


def done(summary: dict, name: str) -> bool:
    """Whether a part has steady means (a part run one v_w at a time: any finished)."""
    e = summary.get(name)
    return bool(e) and "means" in e


def height(entry: dict) -> float:
    """The mean gap between the walls' centre lines over the part's v_w (d)."""
    return float(np.nanmean(A.arr(entry["means"]["gap"]["mean"])))


# -- extrema with errors ---------------------------------------------------------------

def vertex(x, y, k: int) -> float:
    """The vertex, in ln x, of the parabola through points k-1, k, k+1 (ln x, y); at an
    end, the end point."""
    if k == 0 or k == len(x) - 1:
        return float(x[k])
    lx = np.log(x[k - 1:k + 2])
    a, b, _ = np.polyfit(lx, y[k - 1:k + 2], 2)
    v = -b / (2 * a) if a != 0 else lx[1]
    return float(math.exp(min(max(v, lx[0]), lx[2])))


def peak(x, y, sem, kind: str, draws: int = 2000, seed: int = 0) -> dict:
    """Where a curve y(x) has its maximum (kind="max") or minimum, with an error: in each
    of `draws` normal draws of the points (mean, sem), the vertex of the parabola through
    the sampled extremum and its neighbours in ln x (`vertex`).

    Returns:
      dict: "at" (median position), "lo", "hi" (16th and 84th percentiles), "edge" (the
      share of draws whose extremum is an end point: the true one may lie outside the
      range), "value" and "value_sem" (the extremum's height: the sampled extremum's mean
      and std over the draws).
    """
    x, y, sem = A.arr(x), A.arr(y), np.nan_to_num(A.arr(sem))
    rng = np.random.default_rng(seed)
    sample = rng.normal(y, sem, size=(draws, len(y)))
    sign = 1 if kind == "max" else -1
    idx = np.argmax(sign * sample, axis=1)
    pos = np.array([vertex(x, s, k) for s, k in zip(sample, idx)])
    height_ = sample[np.arange(draws), idx]
    lo, at, hi = np.exp(np.percentile(np.log(pos), [16, 50, 84]))
    return dict(at=float(at), lo=float(lo), hi=float(hi),
                edge=float(np.mean((idx == 0) | (idx == len(x) - 1))),
                value=float(height_.mean()), value_sem=float(height_.std()))


def fmt_peak(p: dict) -> str:
    where = f"{p['at']:.3g} (+{p['hi'] - p['at']:.2g} / -{p['at'] - p['lo']:.2g})"
    return where + (f", at the range's end in {p['edge']:.0%} of draws" if p["edge"] > 0.05 else "")


def exponent(x, y, y_err) -> tuple:
    """The exponent b of y ~ x^b, by weighted least squares in ln-ln, and its error:
    from the points' errors, scaled up by sqrt(chi^2 / dof) where the points scatter
    about the line more than their errors say (a power law that doesn't hold over the
    range). (nan, nan) with fewer than two points."""
    x, y, y_err = A.arr(x), A.arr(y), A.arr(y_err)
    if len(x) < 2:
        return float("nan"), float("nan")
    b, err = A.log_slope(x, y, y_err)
    if len(x) > 2:
        lx, ly, w = np.log(x), np.log(y), (y / np.maximum(y_err, 1e-300)) ** 2
        a = np.sum(w * (ly - b * lx)) / w.sum()
        chi2 = float(np.sum(w * (ly - a - b * lx) ** 2))
        err *= max(1.0, math.sqrt(chi2 / (len(x) - 2)))
    return b, err


def _log_ticks(ax, values) -> None:
    """A log axis labelled at `values` alone, in plain numbers."""
    from matplotlib.ticker import NullLocator
    ax.set_xscale("log")
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xticks(values, [f"{v:g}" for v in values])


# -- system size at fixed width --------------------------------------------------------

def size_rows(summary: dict) -> list:
    """Per height (lx = 20): H, and the n_sb maximum and stress minimum located in v_w
    and in the inertial number I, each with its error (`peak`), in order of H."""
    rows = []
    for name in HEIGHTS:
        if not done(summary, name):
            continue
        e = summary[name]
        sel = A.rows_of(e, [v for v in e["vw"] if 0.1 - 1e-9 <= v <= 3.0 + 1e-9])
        vw = A.arr(e["vw"])[sel]
        inertial = A.arr(e["means"]["inertial_number"]["mean"])[sel]
        row = dict(part=name, H=height(e), vw=vw, I=inertial, n_vw=len(vw),
                   complete=bool(e.get("complete")))
        for obs, kind in (("n_sb", "max"), ("stress", "min")):
            m, s = (a[sel] for a in A.mean_sem(e, obs))
            row[obs] = (m, s)
            row[f"{obs}_{kind}_vw"] = peak(vw, m, s, kind)
            row[f"{obs}_{kind}_I"] = peak(inertial, m, s, kind)
        rows.append(row)
    return sorted(rows, key=lambda r: r["H"])


def scaling(rows: list, key: str) -> tuple:
    """The exponent a of position ~ H^a over the heights, by weighted least squares in
    ln-ln (each position's error from its 16-84 % spread), and its error, over the
    heights whose extremum lies inside the v_w range in most draws; (nan, nan) with
    fewer than two. a = 0: a fixed value; for v_w, a = 1 is a fixed I (I ~
    v_w / H at fixed pressure)."""
    use = [r for r in rows if r[key]["hi"] > r[key]["lo"] and r[key]["edge"] < 0.5
           and r["complete"]]
    if len(use) < 2:
        return float("nan"), float("nan")
    H = np.array([r["H"] for r in use])
    at = np.array([r[key]["at"] for r in use])
    rel = np.array([0.5 * math.log(r[key]["hi"] / r[key]["lo"]) for r in use])
    return exponent(H, at, at * rel)


def plot_sizes(summary: dict, axes) -> None:
    """n_sb and the stress against v_w (top) and against I (bottom), one line per H."""
    for r in size_rows(summary):
        label = f"H = {r['H']:.0f}" + ("" if r["complete"] else f" ({r['n_vw']} v_w)")
        for col, obs in enumerate(("n_sb", "stress")):
            m, s = r[obs]
            for row, x in enumerate((r["vw"], r["I"])):
                axes[row][col].errorbar(x, m, s, marker="o", ms=3, capsize=2, label=label)
    for col, obs in enumerate(("$n_{sb}$", r"stress $\tau / P$")):
        axes[0][col].set_xlabel("$v_w$")
        axes[1][col].set_xlabel("inertial number $I$")
        for row in range(2):
            axes[row][col].set_xscale("log")
            axes[row][col].set_ylabel(obs)
    axes[0][0].legend(fontsize="x-small")


def plot_positions(summary: dict, ax) -> None:
    """The n_sb maximum's and the stress minimum's positions in v_w against H (the
    heights with all their v_w)."""
    rows = [r for r in size_rows(summary) if r["complete"]]
    for key, label in (("n_sb_max_vw", "$n_{sb}$ maximum"), ("stress_min_vw", "stress minimum")):
        H = [r["H"] for r in rows]
        at = np.array([r[key]["at"] for r in rows])
        err = np.array([[r[key]["at"] - r[key]["lo"], r[key]["hi"] - r[key]["at"]] for r in rows]).T
        ax.errorbar(H, at, err, marker="o", capsize=3, label=label)
    if rows:
        H = np.array([r["H"] for r in rows])
        ref = rows[0]["n_sb_max_vw"]["at"]
        ax.plot(H, ref * H / H[0], "k:", lw=1, label="fixed $I$ ($v_w \\propto H$)")
    _log_ticks(ax, [round(r["H"]) for r in rows])
    ax.set_yscale("log")
    ax.set_xlabel("height $H$ (d), $l_x = 20$")
    ax.set_ylabel("position in $v_w$")
    ax.legend(fontsize="x-small")


# -- the model at L = 20-640 -----------------------------------------------------------

def meso_rows(summary: dict, gap: int = 2) -> list:
    """Per L: the model's n_sb maximum and stress minimum over Delta (`peak`)."""
    rows = []
    for L in MESO_L:
        e = summary.get(f"meso{L}_gap{gap}")
        if not e or "means" not in e:
            continue
        delta = A.arr(e["delta"])
        row = dict(L=L, delta=delta)
        for obs, kind in (("n_sb", "max"), ("stress", "min")):
            m, s = A.mean_sem(e, obs)
            row[obs] = (m, s)
            row[f"{obs}_{kind}"] = peak(delta, m, s, kind)
        rows.append(row)
    return rows


def plot_meso(summary: dict, axes, gap: int = 2) -> None:
    """The model's n_sb and stress against Delta, one line per L (first two axes), and
    the positions of the n_sb maximum and the stress minimum against L (third)."""
    rows = meso_rows(summary, gap)
    for r in rows:
        for ax, obs in zip(axes, ("n_sb", "stress")):
            m, s = r[obs]
            ax.errorbar(r["delta"], m, s, marker="o", ms=2, capsize=1, lw=1, label=f"L = {r['L']}")
    for ax, obs in zip(axes, ("$n_{sb}$", "stress")):
        ax.set_xscale("log")
        ax.set_xlabel(r"$\Delta$")
        ax.set_ylabel(obs)
    axes[0].legend(fontsize="x-small", ncol=2)
    L = [r["L"] for r in rows]
    for key, label in (("n_sb_max", "$n_{sb}$ maximum"), ("stress_min", "stress minimum")):
        at = np.array([r[key]["at"] for r in rows])
        err = np.array([[r[key]["at"] - r[key]["lo"], r[key]["hi"] - r[key]["at"]] for r in rows]).T
        axes[2].errorbar(L, at, err, marker="o", capsize=3, label=label)
    _log_ticks(axes[2], L)
    axes[2].set_xlabel("L")
    axes[2].set_ylabel(r"position in $\Delta$")
    axes[2].legend(fontsize="x-small")


# -- Fig. 6: E_kin / v_w^2 -------------------------------------------------------------

def fig6_rows(summary: dict, part: str) -> list:
    """Per v_w of a long part: E_kin / v_w^2 (the record's mean and error over seeds and
    time blocks) and its split (summarise.ekin_split), the wall slip, the drift between
    the kept window's halves and the kept time, each with its error; and, for a v_w
    the long part lacks, the paper study's row at the same size (`LONG`; `source`),
    where it is steady (no split there: it has no profile_count)."""
    e = summary.get(part)
    if not e or "ekin_split" not in e:
        return []
    split = e["ekin_split"]
    rows = []
    for p, vw in enumerate(e["vw"]):
        def ms(key):
            return split[key]["mean"][p], split[key]["sem"][p]
        half = split["half"]["total"]
        rows.append(dict(
            _common(e, p), flow=ms("flow"), profile=ms("profile"), grains=ms("grains"),
            total_eff=ms("total_eff"), v_eff=ms("v_eff"), linear=ms("linear"),
            drift=(half["last"][p] - half["first"][p],
                   math.hypot(half["last_sem"][p], half["first_sem"][p])), source=part))
    short = summary.get(LONG[part])
    if short and "means" in short:
        for p, vw in enumerate(short["vw"]):
            if vw < 1 or any(math.isclose(vw, r["vw"]) for r in rows) or not short["settled"][p]:
                continue
            v = A.arr(short["profile"]["v"][p])
            v_eff = 0.5 * (v[0] - v[-1])
            d = short["drift"]["ekin"]
            row = dict(_common(short, p), v_eff=(v_eff, float("nan")),
                       drift=(d["diff"][p] / vw**2, d["diff_sem"][p] / vw**2),
                       source=LONG[part])
            row["total_eff"] = (row["total"][0] / v_eff**2, row["total"][1] / v_eff**2)
            rows.append(row)
    return sorted(rows, key=lambda r: r["vw"])


def _common(e: dict, p: int) -> dict:
    """A part's row p: E_kin / v_w^2 from its record's mean, the slip, kept time."""
    vw = e["vw"][p]
    m, s = (a[p] for a in A.mean_sem(e, "ekin"))
    slip = e["wall_slip"]
    return dict(vw=vw, total=(m / vw**2, s / vw**2),
                slip=(0.5 * (slip["bottom"][p] + slip["top"][p]), slip["sem"][p]),
                kept=e["kept"][p], settled=e["settled"][p], seeds=e["seeds"])


def flatness(rows: list, key: str = "total", between=(3.0, 10.0)) -> tuple:
    """The log slope of rows' `key` against v_w between two v_w, and its error."""
    pick = [r for r in rows if key in r and any(math.isclose(r["vw"], v) for v in between)]
    if len(pick) < 2:
        return float("nan"), float("nan")
    x = np.array([r["vw"] for r in pick])
    y = np.array([r[key][0] for r in pick])
    err = np.array([r[key][1] for r in pick])
    return A.log_slope(x, y, err)


def plot_fig6(summary: dict, axes) -> None:
    """E_kin / v_w^2 against v_w: the paper study's short runs, the long runs and their
    split (left); the long runs' parts as shares of E_kin (right)."""
    ax, share = axes
    for part, short in LONG.items():
        if done(summary, short):
            e = summary[short]
            m, s = A.mean_sem(e, "ekin")
            vw = A.arr(e["vw"])
            ax.errorbar(vw, m / vw**2, s / vw**2, marker="o", ms=3, lw=1, alpha=0.5,
                        label=f"{short} ({e['t_kept']:.0f} t.u. kept)")
        rows = fig6_rows(summary, part)
        if not rows:
            continue
        for key, marker in (("total", "s"), ("total_eff", "^"), ("flow", "v"), ("grains", "x")):
            have = [r for r in rows if key in r]
            vw = np.array([r["vw"] for r in have])
            y = np.array([r[key] for r in have])
            label = {"total": "E_kin / v_w²", "total_eff": "E_kin / v_eff²",
                     "flow": "mean flow", "grains": "grain fluctuations"}[key]
            ax.errorbar(vw, y[:, 0], y[:, 1], marker=marker, capsize=2, label=f"{part}: {label}")
            if key in ("flow", "grains"):
                share.errorbar(vw, y[:, 0] / np.array([r["total"][0] for r in have]),
                               marker=marker, label=f"{part}: {label}")
    for a in axes:
        a.set_xscale("log")
        a.set_xlabel("$v_w$")
    ax.set_yscale("log")
    ax.set_ylabel(r"$E_{kin} / v_w^2$")
    share.set_ylabel("share of $E_{kin}$")
    ax.legend(fontsize="xx-small")
    share.legend(fontsize="xx-small")


# -- the verdicts ----------------------------------------------------------------------

def fig6_verdict(rows: list) -> str:
    """Flat or not from v_w = 3 to 10 (within 2 errors of a zero log slope), with the
    walls' slip in and out, and whether the kept window is steady (no drift between its
    halves beyond 2 errors, and MSER's point inside the run)."""
    def flat(key):
        slope, err = flatness(rows, key)
        if not np.isfinite(slope):
            return "n/a"
        return (f"{'flat' if abs(slope) < 2 * err else 'not flat'} "
                f"(log slope {A.fmt(slope, err)})")
    steady = [r["vw"] for r in rows if abs(r["drift"][0]) < 2 * r["drift"][1] and r["settled"]]
    return (f"E_kin / v_w²: {flat('total')}; slip out, E_kin / v_eff²: {flat('total_eff')}; "
            f"mean flow / v_w²: {flat('flow')}; grains / v_w²: {flat('grains')}. Steady (no "
            f"drift beyond 2 errors, MSER settled) at v_w = "
            f"{', '.join(f'{v:g}' for v in steady) or 'none'}")


def size_verdict(sizes: list, obs: str = "n_sb_max") -> str:
    """Fixed v_w, fixed I, or neither: whose position's exponent in H is within 2 errors
    of 0."""
    out = []
    for axis in ("vw", "I"):
        a, err = scaling(sizes, f"{obs}_{axis}")
        if not np.isfinite(a):
            return "fewer than two heights with an interior extremum"
        fixed = abs(a) < 2 * err
        out.append((axis, a, err, fixed))
    names = {"vw": "a fixed v_w", "I": "a fixed I"}
    held = [names[axis] for axis, _, _, fixed in out if fixed]
    said = "; ".join(f"in {'v_w' if axis == 'vw' else 'I'}: H^{A.fmt(a, err)}" for axis, a, err, _ in out)
    if len(held) == 2:
        return f"can't tell: both within 2 errors ({said})"
    if held:
        return f"at {held[0]} ({said})"
    nearer = min(out, key=lambda o: abs(o[1]) / o[2])[0]
    return f"at neither a fixed v_w nor a fixed I; nearer {names[nearer]} ({said})"


def verdicts(summary: dict) -> list:
    """(question, what the runs say) rows, every number with its error."""
    rows = []
    for part, short in LONG.items():
        r = fig6_rows(summary, part)
        if not r:
            rows.append((f"Fig. 6 at {part}", "not run yet"))
            continue
        rows.append((f"Fig. 6 at {part}, v_w = 3 to 10: flat?", fig6_verdict(r)))
        drift = "; ".join(f"v_w = {x['vw']:g}: {A.fmt(*x['drift'])} (of {A.fmt(*x['total'])})"
                          for x in r)
        rows.append((f"{part}: E_kin / v_w² (kept t.u., seeds, run)",
                     ", ".join(f"{x['vw']:g}: {A.fmt(*x['total'])} ({x['kept']:.0f}, "
                               f"{x['seeds']}, {x['source']})" for x in r)))
        rows.append((f"{part}: drift, last half less first half of the kept window", drift))
        for key, what in (("total", "E_kin / v_w²"), ("total_eff", "E_kin / v_eff² (slip out)"),
                          ("flow", "mean flow / v_w²"), ("grains", "grain fluctuations / v_w²")):
            slope, err = flatness(r, key)
            if np.isfinite(slope):
                rows.append((f"{part}: log slope of {what}, v_w = 3 to 10 (0: flat)",
                             f"{A.fmt(slope, err)} ({abs(slope) / err:.1f} errors from flat)"))
        rows.append((f"{part}: wall slip (1 - v_end / v_w, mean of both walls)",
                     ", ".join(f"{x['vw']:g}: {A.fmt(*x['slip'])}" for x in r)))
        rows.append((f"{part}: mean flow's share of E_kin",
                     ", ".join(f"{x['vw']:g}: {x['flow'][0] / x['total'][0]:.3f}" for x in r
                               if "flow" in x)))
        rows.append((f"{part}: v_eff / v_w (half the mean profile's end-bin difference)",
                     ", ".join(f"{x['vw']:g}: {x['v_eff'][0]:.3f}" for x in r)))
    sizes = size_rows(summary)
    if sizes:
        rows.append(("Does the n_sb maximum sit at a fixed v_w or a fixed I? (lx = 20)",
                     size_verdict(sizes, "n_sb_max")))
        rows.append(("And the stress minimum?", size_verdict(sizes, "stress_min")))
        for key, what in (("n_sb_max_vw", "n_sb maximum in v_w"), ("n_sb_max_I", "n_sb maximum in I"),
                          ("stress_min_vw", "stress minimum in v_w"),
                          ("stress_min_I", "stress minimum in I")):
            rows.append((f"{what}, per H (lx = 20)",
                         "; ".join(f"H = {r['H']:.0f}: {fmt_peak(r[key])}" for r in sizes)))
            a, err = scaling(sizes, key)
            if np.isfinite(a):
                rows.append((f"{what}: exponent a of position ~ H^a",
                             f"{A.fmt(a, err)} (fixed value: 0; for v_w, fixed I: ~1)"))
        rows.append(("n_sb maximum's height, per H",
                     "; ".join(f"H = {r['H']:.0f}: {A.fmt(r['n_sb_max_vw']['value'], r['n_sb_max_vw']['value_sem'])}"
                               for r in sizes)))
        whole = [r for r in sizes if r["complete"]]   # a height with some v_w: no maximum yet
        H = np.array([r["H"] for r in whole])
        top = np.array([r["n_sb_max_vw"]["value"] for r in whole])
        top_e = np.array([r["n_sb_max_vw"]["value_sem"] for r in whole])
        if len(whole) >= 2:
            rows.append(("n_sb maximum's height ~ H^b", A.fmt(*exponent(H, top, top_e))))
    meso = meso_rows(summary)
    if meso:
        rows.append(("model: n_sb maximum in Delta, per L",
                     "; ".join(f"L = {r['L']}: {fmt_peak(r['n_sb_max'])}" for r in meso)))
        rows.append(("model: stress minimum in Delta, per L",
                     "; ".join(f"L = {r['L']}: {fmt_peak(r['stress_min'])}" for r in meso)))
        rows.append(("model: n_sb maximum's height, per L",
                     "; ".join(f"L = {r['L']}: {A.fmt(r['n_sb_max']['value'], r['n_sb_max']['value_sem'])}"
                               for r in meso)))
        L = np.array([r["L"] for r in meso], float)
        top = np.array([r["n_sb_max"]["value"] for r in meso])
        top_e = np.array([max(r["n_sb_max"]["value_sem"], 1e-6) for r in meso])
        rows.append(("model: n_sb maximum's height ~ L^b, all L; the two largest",
                     f"{A.fmt(*exponent(L, top, top_e))}; "
                     f"{A.fmt(*exponent(L[-2:], top[-2:], top_e[-2:]))}"))
    return rows


def plan_table(summary: dict) -> list:
    """(H, v_w, duration run, then per target of summarise.PLAN_TARGETS: the error
    reached, the target and the duration `jshear.plan` says it needs at 4 seeds) rows of
    the size series' finished units."""
    rows = []
    for name in HEIGHTS:
        e = summary.get(name)
        if not e or "plan" not in e:
            continue
        for p, vw in enumerate(e["vw"]):
            cells = []
            for obs in ("n_sb", "stress"):
                r = e["plan"][obs][p]
                cells.append((obs, r["sem"], r["target"], r["duration"]))
            rows.append((height(e), vw, e["params"]["duration"], cells))
    return rows


def cost_rows(summary: dict) -> list:
    """(part, core-hours measured, what it is) for the open questions' parts."""
    names = list(LONG) + list(layout.SIZES) + [
        f"meso{L}_gap{g}" for L in layout.MESO_L for g in (2, 0)]
    out = []
    for name in names:
        e = summary.get(name)
        if not e:
            continue
        wall = e.get("cost", {}).get("wall_s", 0.0)
        units = f"{e.get('units_done', 1)} of {e.get('units', 1)}" if "units" in e else "1 of 1"
        out.append((name, wall * A.CORES / 3600, units))
    return out
