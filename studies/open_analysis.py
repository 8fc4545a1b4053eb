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
import peaks
import verdicts as V

# lx = 20 at four heights (`verdicts.HEIGHT_PARTS`), and the parts run for them.
HEIGHTS = ("dem20",) + tuple(layout.SIZES) + tuple(layout.LONGER)
# The model at L = 20-640, doubling: the open questions' (layout.MESO_L) and meso40.
MESO_L = tuple(sorted((40,) + layout.MESO_L))
# Fig. 6's long runs and the short runs of the paper study at the same sizes.
LONG = {"long20": "dem20", "long40": "dem40"}


def done(summary: dict, name: str) -> bool:
    """Whether a part has steady means (a part run one v_w at a time: any finished)."""
    e = summary.get(name)
    return bool(e) and "means" in e


height = V.height


def _log_ticks(ax, values) -> None:
    """A log axis labelled at `values` alone, in plain numbers."""
    from matplotlib.ticker import NullLocator
    ax.set_xscale("log")
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xticks(values, [f"{v:g}" for v in values])


# -- system size at fixed width --------------------------------------------------------

def size_rows(summary: dict) -> list:
    """Per height (lx = 20), lowest first: `verdicts.size_rows`."""
    return V.size_rows(summary)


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
        use = [r for r in rows if V.resolved(r, key)]
        H = [r["H"] for r in use]
        at = np.array([r[key]["at"] for r in use])
        # The statistical 16-84 % range and the interpolants' spread, added.
        err = np.array([[math.hypot(r[key]["at"] - r[key]["lo"], r[key]["sys"]),
                         math.hypot(r[key]["hi"] - r[key]["at"], r[key]["sys"])] for r in use]).T
        ax.errorbar(H, at, err.reshape(2, -1), marker="o", capsize=3,
                    label=f"{label} (located at {len(use)} of {len(rows)} H)")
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
            row[f"{obs}_{kind}"] = peaks.extremum(delta, m, s, int(e["seeds"]) - 1, kind)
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
    ax.set_ylabel(r"$E_{kin} / v^2$, $v = v_w$ or $v_{eff}$ (as labelled)")
    share.set_ylabel("share of $E_{kin}$")
    ax.legend(fontsize="xx-small")
    share.legend(fontsize="xx-small")


# -- the verdicts ----------------------------------------------------------------------

def verdicts(summary: dict) -> list:
    """(question, what the runs say) rows, every number with its error."""
    rows = []
    for part, short in LONG.items():
        r = fig6_rows(summary, part)
        if not r:
            rows.append((f"Fig. 6 at {part}", "not run yet"))
            continue
        drift = "; ".join(f"v_w = {x['vw']:g}: {A.fmt(*x['drift'])} (of {A.fmt(*x['total'])})"
                          for x in r)
        rows.append((f"{part}: E_kin / v_w² (kept t.u., seeds, run)",
                     ", ".join(f"{x['vw']:g}: {A.fmt(*x['total'])} ({x['kept']:.0f}, "
                               f"{x['seeds']}, {x['source']})" for x in r)))
        rows.append((f"{part}: drift, last half less first half of the kept window", drift))
        rows.append((f"{part}: wall slip (1 - v_end / v_w, mean of both walls)",
                     ", ".join(f"{x['vw']:g}: {A.fmt(*x['slip'])}" for x in r)))
        rows.append((f"{part}: mean flow's share of E_kin",
                     ", ".join(f"{x['vw']:g}: {x['flow'][0] / x['total'][0]:.3f}" for x in r
                               if "flow" in x)))
        rows.append((f"{part}: v_eff / v_w (half the mean profile's end-bin difference)",
                     ", ".join(f"{x['vw']:g}: {x['v_eff'][0]:.3f}" for x in r)))
    rows += V.table(summary)
    meso = meso_rows(summary)
    if meso:
        rows.append(("model: n_sb maximum in Delta, per L",
                     "; ".join(f"L = {r['L']}: {peaks.fmt_extremum(r['n_sb_max'])}" for r in meso)))
        rows.append(("model: stress minimum in Delta, per L",
                     "; ".join(f"L = {r['L']}: {peaks.fmt_extremum(r['stress_min'])}" for r in meso)))
        rows.append(("model: n_sb maximum's height, per L",
                     "; ".join(f"L = {r['L']}: {A.fmt(r['n_sb_max']['value'], r['n_sb_max']['value_sem'])}"
                               for r in meso)))
        L = np.array([r["L"] for r in meso], float)
        top = np.array([r["n_sb_max"]["value"] for r in meso])
        top_e = np.array([max(r["n_sb_max"]["value_sem"], 1e-6) for r in meso])
        rows.append(("model: how the n_sb maximum's height grows with L",
                     V.growth_verdict(dict(H=L.tolist(), fit=peaks.power_law(L, top, top_e)))))
    return rows


def plan_table(summary: dict) -> list:
    """(H, v_w, duration run, then per target of summarise.PLAN_TARGETS: the error
    reached, the target and the duration it needs at the part's seeds) rows of the size
    series, each v_w with the transient the figures use (its MSER discard): `jshear.plan`'s
    rule, error ~ 1 / sqrt(recorded time after the transient), on the figures' own
    error (`verdicts.plan_duration`)."""
    import summarise
    rows = []
    for name, e in V.height_entries(summary):
        for p, vw in enumerate(e["vw"]):
            cells = []
            for obs in ("n_sb", "stress"):
                target = summarise.PLAN_TARGETS[obs]
                sem, need = V.plan_duration(e, p, obs, target)
                cells.append((obs, sem, target, need))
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
