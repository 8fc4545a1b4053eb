"""The open questions' numbers with their errors, statistical and of the method, from
the study's summary: the n_sb maximum and the stress minimum per height (`peaks`), how
their position and height go with H, n_sb against its noise floor, and E_kin / v_eff^2
for two definitions of v_eff.

Every function takes the summary (`analysis.load()`) or rows made from it.
"""

from __future__ import annotations

import math

import numpy as np

import analysis as A
import layout
import peaks
import summarise

# lx = 20 at four heights, lowest first: h40 is dem20's scene run with the size
# series' settings (dem20 stands in where h40 is not there).
HEIGHT_PARTS = ("h20", ("h40", "dem20"), "h80", "h160")
# A part's longer part (layout.EXTENDS read the other way): its v_w rows replace the
# part's own.
LONGER_OF = {base: longer for longer, base in layout.EXTENDS.items()}
VW_RANGE = (0.1, 3.0)
NULLS = ("white", "surrogate", "difference")  # summarise.band_noise's band-free profiles


def _pick_row(value, p: int):
    if isinstance(value, dict):
        return {k: _pick_row(v, p) for k, v in value.items()}
    return value[p]


def _put_row(value, p: int, row):
    if isinstance(value, dict):
        for k in value:
            if k in row:
                _put_row(value[k], p, row[k])
        return
    value[p] = row


def with_longer(summary: dict, name: str) -> dict | None:
    """A part's entry, each v_w row that its longer part (`LONGER_OF`) has finished
    taken from that one (a deep copy; "replaced" lists the v_w)."""
    import copy
    e = summary.get(name)
    if not e or "means" not in e:
        return None
    e = copy.deepcopy(e)
    e["replaced"] = []
    longer = summary.get(LONGER_OF.get(name, ""))
    if longer and "means" in longer:
        for q, vw in enumerate(longer["vw"]):
            p = next((k for k, v in enumerate(e["vw"]) if math.isclose(v, vw)), None)
            if p is None:
                continue
            for key in (k for k in summarise.ROW_KEYS if k != "vw"):
                if key in e and key in longer:
                    _put_row(e[key], p, _pick_row(longer[key], q))
            e["replaced"].append(vw)
    return e


def height_entries(summary: dict) -> list:
    """(part, entry) per height of the size series, lowest first."""
    out = []
    for choice in HEIGHT_PARTS:
        for name in (choice if isinstance(choice, tuple) else (choice,)):
            e = with_longer(summary, name)
            if e is not None:
                out.append((name, e))
                break
    return out


def height(entry: dict) -> float:
    """The mean gap between the walls' centre lines over the part's v_w (d)."""
    return float(np.nanmean(A.arr(entry["means"]["gap"]["mean"])))


def noise_floor(entry: dict, sel, null: str = "surrogate") -> tuple:
    """n_sb's noise floor per selected v_w (`summarise.band_noise`'s `null`), and its
    error; a v_w whose unit was summarised without it gets the floor interpolated in
    ln v_w between its nearest neighbours that have one (nan outside them)."""
    vw = A.arr(entry["vw"])[sel]
    noise = entry.get("noise")
    if not noise or null not in noise:
        nan = np.full(len(vw), np.nan)
        return nan, nan, np.zeros(len(vw), bool)
    f, fe = (A.arr(noise[k])[sel] for k in (null, f"{null}_sem"))
    have = np.isfinite(f)
    if have.sum() >= 2:
        lv = np.log(vw)
        f = np.where(have, f, np.interp(lv, lv[have], f[have], left=np.nan, right=np.nan))
        fe = np.where(have, fe, np.nan)
    return f, fe, have


def size_rows(summary: dict, draws: int = 4000) -> list:
    """Per height: H, the v_w and I of its rows within VW_RANGE, n_sb and the stress
    (mean, sem), their extrema in v_w and in I (`peaks.extremum` over Student-t draws
    with seeds - 1 degrees of freedom), n_sb's noise floors, and whether every v_w of
    the part is there."""
    rows = []
    for name, e in height_entries(summary):
        vw_all = A.arr(e["vw"])
        sel = np.flatnonzero((vw_all >= VW_RANGE[0] - 1e-9) & (vw_all <= VW_RANGE[1] + 1e-9))
        vw = vw_all[sel]
        inertial = A.arr(e["means"]["inertial_number"]["mean"])[sel]
        dof = int(e["seeds"]) - 1
        row = dict(part=name, H=height(e), vw=vw, I=inertial, dof=dof, n_vw=len(vw),
                   complete=bool(e.get("complete", True)), replaced=e.get("replaced", []))
        for obs, kind in (("n_sb", "max"), ("stress", "min")):
            m, s = (a[sel] for a in A.mean_sem(e, obs))
            row[obs] = (m, s)
            row[f"{obs}_{kind}_vw"] = peaks.extremum(vw, m, s, dof, kind, draws)
            row[f"{obs}_{kind}_I"] = peaks.extremum(inertial, m, s, dof, kind, draws)
        row["floor"] = {null: noise_floor(e, sel, null) for null in NULLS}
        rows.append(row)
    return sorted(rows, key=lambda r: r["H"])


def resolved(row: dict, key: str) -> bool:
    """Whether a height's extremum is located by data: inside the range in at least
    95 % of the draws, and not at the grid's end."""
    p = row[key]
    return row["complete"] and p["edge"] <= 0.05 and p["lo"] < p["hi"]


def position_scaling(rows: list, key: str) -> dict:
    """The exponent a of position ~ H^a over the heights whose extremum is resolved:
    fitted with each interpolant's positions (the spread of a over them: its systematic
    error) and, for the first, with the statistical errors (the 16-84 % spread in ln)
    and the systematic ones added in quadrature (its error). The heights used and left
    out are named."""
    use = [r for r in rows if resolved(r, key)]
    out = dict(used=[round(r["H"]) for r in use],
               left_out=[round(r["H"]) for r in rows if r not in use])
    if len(use) < 2:
        return dict(out, a=float("nan"), err=float("nan"), sys=float("nan"))
    H = np.array([r["H"] for r in use])
    stat = np.array([0.5 * math.log(r[key]["hi"] / r[key]["lo"]) for r in use])
    by = {}
    for how in peaks.INTERPOLANTS:
        at = np.array([r[key]["by"][how] for r in use])
        by[how] = peaks.power_law(H, at, at * stat)["b"]
    at = np.array([r[key]["at"] for r in use])
    rel = np.hypot(stat, np.array([r[key]["sys"] for r in use]) / at)
    fit = peaks.power_law(H, at, at * rel)
    a = by[peaks.INTERPOLANTS[0]]
    return dict(out, a=fit["b"], err=fit["b_err"], sys=float(max(abs(v - a) for v in by.values())),
                by=by, chi2=fit["chi2"], dof=fit["dof"], p=fit["p"])


def growth(rows: list, floor: str | None = None) -> dict:
    """How the n_sb maximum's height grows with H: `peaks.power_law` on the heights'
    vertex values (errors: the draws' spread and the interpolants' in quadrature), or,
    with `floor` ("surrogate", "white"), on the value less that null's floor at the
    maximum's grid point."""
    use = [r for r in rows if r["complete"]]
    if len(use) < 2:
        return {}
    H = np.array([r["H"] for r in use])
    top = np.array([r["n_sb_max_vw"]["value"] for r in use])
    err = np.array([math.hypot(r["n_sb_max_vw"]["value_sem"], r["n_sb_max_vw"]["value_sys"])
                    for r in use])
    if floor is not None:
        f = []
        for r in use:
            k = int(np.argmin(np.abs(r["vw"] - r["n_sb_max_vw"]["raw_at"])))
            f.append(r["floor"][floor][0][k])
        top = top - np.array(f)
        if not np.all(np.isfinite(top)) or np.any(top <= 0):
            return dict(H=H.tolist(), values=top.tolist(), fit=None)
    return dict(H=H.tolist(), values=top.tolist(), errors=err.tolist(),
                fit=peaks.power_law(H, top, err))


def plan_duration(entry: dict, p: int, name: str, target: float) -> tuple:
    """(the error of row p's mean, the duration its target needs): `jshear.plan`'s
    rule (error ~ 1 / sqrt(seeds x recorded time after the transient)) at the part's
    seeds, with the transient the figures use (the row's MSER discard), so the tables,
    the figures and the plan read one error."""
    sem = float(A.mean_sem(entry, name)[1][p])
    discard, kept = float(entry["discards"][p]), float(entry["kept"][p])
    return sem, discard + kept * (sem / target) ** 2


# -- Fig. 6: two definitions of v_eff ---------------------------------------------------

def v_eff(entry: dict, p: int) -> dict:
    """v_eff / v_w of row p by two definitions, each with its error (from the profile's
    per-bin errors):

    - "ends": half the difference of the mean profile's end bins (the walls' slip
      taken out where it shows: the bins next to the walls);
    - "bulk": the slope of a weighted straight line through the central half of the
      bins, times half the distance between the end bins' centres (the bulk's shear
      rate carried to the walls: a band at a wall, or a curved profile, moves it).
    """
    z = A.arr(entry["profile"]["z"][p])
    v = A.arr(entry["profile"]["v"][p])
    s = np.maximum(A.arr(entry["profile"]["sem"][p]), 1e-12)
    ends = 0.5 * (v[0] - v[-1])
    ends_err = 0.5 * math.hypot(s[0], s[-1])
    B = len(v)
    mid = slice(B // 4, B - B // 4)
    w = 1 / s[mid] ** 2
    zc = z[mid] - np.sum(w * z[mid]) / w.sum()
    slope = np.sum(w * zc * v[mid]) / np.sum(w * zc ** 2)
    slope_err = 1 / math.sqrt(np.sum(w * zc ** 2))
    half = 0.5 * (z[-1] - z[0])
    return dict(ends=(float(ends), float(ends_err)),
                bulk=(float(-slope * half), float(slope_err * half)))


def ekin_over(entry: dict, p: int) -> dict:
    """E_kin / v_w^2 and E_kin / v_eff^2 for each definition of `v_eff`, with errors."""
    vw = entry["vw"][p]
    m, s = (a[p] for a in A.mean_sem(entry, "ekin"))
    out = dict(v_w=(m / vw ** 2, s / vw ** 2))
    for key, (ve, ve_err) in v_eff(entry, p).items():
        scale = (ve * vw) ** 2
        out[key] = (m / scale, math.hypot(s / scale, 2 * m / scale * ve_err / ve))
    return out


def log_slopes(entry: dict, key: str) -> list:
    """The log slope of E_kin / (key)^2 between successive v_w of a part (1 -> 3,
    3 -> 10), with errors: 0 is flat."""
    rows = [ekin_over(entry, p)[key] for p in range(len(entry["vw"]))]
    vw = A.arr(entry["vw"])
    out = []
    for i in range(len(vw) - 1):
        (a, ae), (b, be) = rows[i], rows[i + 1]
        d = math.log(vw[i + 1] / vw[i])
        out.append((float(vw[i]), float(vw[i + 1]), math.log(b / a) / d,
                    math.hypot(ae / a, be / b) / d))
    return out


# -- the verdict table -----------------------------------------------------------------

def _within(x: float, target: float, err: float, n: float = 2.0) -> bool:
    return bool(np.isfinite(x) and np.isfinite(err) and abs(x - target) <= n * err)


def position_verdict(fit: dict) -> str:
    """Fixed v_w (a = 0), fixed I (a = 1: I ~ v_w / H at a fixed pressure), both
    (can't decide) or neither, from a over the resolved heights with its statistical
    and systematic errors added."""
    a, err, sys = fit["a"], fit["err"], fit["sys"]
    if not np.isfinite(a):
        return (f"can't decide: fewer than two heights locate it (resolved: "
                f"{fit['used'] or 'none'}; left out: {fit['left_out']})")
    total = math.hypot(err, sys)
    said = (f"a = {a:.2f} ± {err:.2f} stat ± {sys:.2f} sys over H = "
            f"{', '.join(map(str, fit['used']))} (left out, not located: "
            f"{', '.join(map(str, fit['left_out'])) or 'none'})")
    fixed_vw, fixed_i = _within(a, 0.0, total), _within(a, 1.0, total)
    if fixed_vw and fixed_i:
        return f"can't decide between a fixed v_w and a fixed I: {said}"
    if fixed_vw:
        return f"a fixed v_w, within 2 errors; not a fixed I: {said}"
    if fixed_i:
        return f"a fixed I, within 2 errors; not a fixed v_w: {said}"
    return f"neither a fixed v_w nor a fixed I (more than 2 errors from both): {said}"


def growth_verdict(g: dict) -> str:
    """A power law where its chi^2 is acceptable (p >= 0.05), else the local slopes."""
    if not g or g.get("fit") is None:
        return "can't decide: " + ("fewer than two heights" if not g else
                                   "the floor reaches the maximum at some height")
    fit = g["fit"]
    local = ", ".join(f"{s:.2f} ± {e:.2f}" for s, e in fit["local"])
    heights = ", ".join(f"{h:.0f}" for h in g["H"])
    if fit["dof"] > 0 and fit["p"] >= 0.05:
        return (f"H^({fit['b']:.2f} ± {fit['b_err']:.2f}), chi² = {fit['chi2']:.1f} on "
                f"{fit['dof']} dof (p = {fit['p']:.2f}); local slopes {local} (H = {heights})")
    why = (f"no power law (chi² = {fit['chi2']:.1f} on {fit['dof']} dof, p = {fit['p']:.1g})"
           if fit["dof"] > 0 else "two heights: no test of a power law")
    return f"{why}; local slopes {local} between H = {heights}"


def table(summary: dict, draws: int = 4000) -> list:
    """(claim, what the data say) rows: each with its statistical and systematic error,
    and "can't decide" where the data can't."""
    rows = []
    sizes = size_rows(summary, draws)
    for key, what in (("n_sb_max_vw", "n_sb maximum, in v_w"), ("n_sb_max_I", "n_sb maximum, in I"),
                      ("stress_min_vw", "stress minimum, in v_w"), ("stress_min_I", "stress minimum, in I")):
        rows.append((f"{what}, per H (lx = 20; stat from Student-t draws, sys over "
                     f"{len(peaks.INTERPOLANTS)} interpolants)",
                     "; ".join(f"H = {r['H']:.0f}: {peaks.fmt_extremum(r[key])}"
                               + ("" if resolved(r, key) else " (not located)") for r in sizes)))
        rows.append((f"{what}: a fixed v_w or a fixed I?", position_verdict(position_scaling(sizes, key))))
    rows.append(("n_sb maximum's height, per H (vertex through the means; the largest mean, "
                 "with its 68 % Student-t interval over the seeds)",
                 "; ".join(f"H = {r['H']:.0f}: {r['n_sb_max_vw']['value']:.2f} ± "
                           f"{r['n_sb_max_vw']['value_sem']:.2f} stat ± "
                           f"{r['n_sb_max_vw']['value_sys']:.2f} sys; "
                           f"{A.fmt(r['n_sb_max_vw']['top_mean'], r['n_sb_max_vw']['top_sem'] * peaks.t_factor(r['dof']))}"
                           for r in sizes)))
    for null in NULLS:
        cells = []
        for r in sizes:
            f, fe, have = r["floor"][null]
            k = int(np.argmin(np.abs(r["vw"] - r["n_sb_max_vw"]["raw_at"])))
            cells.append(f"H = {r['H']:.0f}: {A.fmt(f[k], fe[k]) if have[k] else f'{f[k]:.2f} (interpolated)' if np.isfinite(f[k]) else 'n/a'}")
        rows.append((f"n_sb's rule on band-free profiles at the maximum's v_w ({null} null)",
                     "; ".join(cells)))
    rows.append(("How the n_sb maximum's height grows with H", growth_verdict(growth(sizes))))
    ratio = []
    for r in sizes:
        f, _, _ = r["floor"]["white"]
        k = int(np.argmin(np.abs(r["vw"] - r["n_sb_max_vw"]["raw_at"])))
        if np.isfinite(f[k]):
            ratio.append(f"H = {r['H']:.0f}: {r['n_sb_max_vw']['top_mean'] / f[k]:.2f}")
    rows.append(("n_sb at the maximum over the white null's count (below 1: fewer bands "
                 "than noise alone would cross the rule's threshold)",
                 "; ".join(ratio) or "can't decide: no height has its noise measured yet"))
    for part in ("long20", "long40"):
        e = summary.get(part)
        if not e or "means" not in e or len(e["vw"]) < 2:
            rows.append((f"Fig. 6 at {part}: E_kin / v² flat?", "can't decide: fewer than two v_w run"))
            continue
        cells = []
        for key, what in (("v_w", "v_w"), ("ends", "v_eff (end bins)"), ("bulk", "v_eff (bulk gradient)")):
            slopes = ", ".join(f"{a:g}-{b:g}: {A.fmt(s, err)}" + (" flat" if _within(s, 0, err) else "")
                               for a, b, s, err in log_slopes(e, key))
            cells.append(f"E_kin / {what}²: {slopes}")
        rows.append((f"Fig. 6 at {part} (log slopes; flat within 2 errors)", "; ".join(cells)))
    return rows
