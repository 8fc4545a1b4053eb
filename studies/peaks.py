"""Where a measured curve has its extremum, and how a quantity grows: with statistical
errors from few-seed means (Student-t draws) and systematic errors from the method
(several interpolants; a power law against its local slopes).

Used by `open_analysis.py` for the open questions' verdicts; plain numpy.
"""

from __future__ import annotations

import math

import numpy as np

LEVEL = 0.6827  # the two-sided level of a "one sigma" interval


def _t_cdf(x: float, dof: int) -> float:
    """Student's t distribution function, by Simpson's rule on its density (x >= 0)."""
    grid = np.linspace(0.0, x, 4001)
    c = math.exp(math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2)) / math.sqrt(dof * math.pi)
    pdf = c * (1 + grid ** 2 / dof) ** (-(dof + 1) / 2)
    h = grid[1] - grid[0]
    area = h / 3 * (pdf[0] + pdf[-1] + 4 * pdf[1:-1:2].sum() + 2 * pdf[2:-1:2].sum())
    return 0.5 + area


def t_factor(dof: int, level: float = LEVEL) -> float:
    """The factor that widens a standard error from dof + 1 seeds to the `level`
    interval of the mean (Student's t quantile over the normal one): 1.197 for 3
    degrees of freedom (4 seeds), 1.321 for 2, 1 in the normal limit."""
    if dof < 1:
        return float("nan")
    target, z = 0.5 + level / 2, 1.0  # the normal's quantile at LEVEL is 1.000
    lo, hi = 0.0, 50.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _t_cdf(mid, dof) < target else (lo, mid)
    return 0.5 * (lo + hi) / z


def draws_t(mean, sem, dof: int, draws: int, rng) -> np.ndarray:
    """`[draws, n]` draws of n means, each its sem times a Student-t variate with `dof`
    degrees of freedom, scaled so that its 68 % interval is the t interval (a mean of
    dof + 1 seeds, its sem estimated from them)."""
    mean, sem = np.asarray(mean, float), np.nan_to_num(np.asarray(sem, float))
    return mean + sem * rng.standard_t(dof, size=(draws, mean.size))


# -- interpolants through an extremum and its neighbours -------------------------------

COORDINATES = {"ln v": (np.log, np.exp), "sqrt v": (np.sqrt, np.square),
               "v": (lambda x: x, lambda u: u)}


INTERPOLANTS = ("parabola in ln v", "parabola in sqrt v", "parabola in v",
                "weighted 5-point parabola in ln v")
HALF = 2  # the weighted parabola's points on each side of the extremum


def _parabola(u, y, w=None):
    """The vertex (u*, value) of the least-squares parabola through the points (u,
    columns of y), kept within u's range, with `ok` false where it has no maximum."""
    a, b, c = np.polyfit(u, y, 2, w=w)
    v = np.clip(-b / (2 * np.where(a != 0, a, 1.0)), u[0], u[-1])
    v = np.where(a != 0, v, u[len(u) // 2])
    return v, a * v ** 2 + b * v + c, a < 0


def locate(x, sample, sem, idx, how: str) -> tuple:
    """The maximum (position, value) of each row of `sample` `[draws, n]` (a curve on
    the grid x), by the interpolant `how` (INTERPOLANTS) around its grid maximum
    idx `[draws]`: a parabola through that point and its neighbours in ln x, sqrt x or
    x, or a least-squares parabola in ln x weighted by the points' errors over the
    2 HALF + 1 points around it (where it has no maximum there, the largest of those
    points). Kept within the points used; at the grid's end, the end point. Rows that
    share an index are fitted together (np.polyfit takes them as columns)."""
    x = np.asarray(x, float)
    pos, val = np.empty(len(idx)), np.empty(len(idx))
    for k in np.unique(idx):
        rows = np.flatnonzero(idx == k)
        y = sample[rows].T                                   # [points, rows]
        lo, hi = max(0, k - HALF), min(len(x), k + HALF + 1)
        if how.startswith("weighted") and hi - lo >= 3:
            u = np.log(x[lo:hi])
            w = 1 / np.maximum(np.nan_to_num(np.asarray(sem, float)[lo:hi]), 1e-12)
            v, value, ok = _parabola(u, y[lo:hi], w)
            top = lo + np.argmax(y[lo:hi], axis=0)
            pos[rows] = np.where(ok, np.exp(v), x[top])
            val[rows] = np.where(ok, value, sample[rows, top])
        elif k == 0 or k == len(x) - 1:
            pos[rows], val[rows] = x[k], sample[rows, k]
        else:
            # (the weighted parabola with fewer than 3 points: the one through 3 in ln x)
            to, back = COORDINATES["ln v" if how.startswith("weighted")
                                   else how.removeprefix("parabola in ")]
            v, value, _ = _parabola(to(x[k - 1:k + 2]), y[k - 1:k + 2])
            pos[rows], val[rows] = back(v), value
    return pos, val


def extremum(x, mean, sem, dof: int, kind: str = "max", draws: int = 4000,
             seed: int = 0) -> dict:
    """Where a curve of few-seed means has its maximum (or minimum), by every
    interpolant of INTERPOLANTS, over Student-t draws of the points (`draws_t`).

    Returns:
      dict: "at" (the first interpolant's median position), "lo", "hi" (its 16th and
      84th percentiles: the statistical error), "sys" (the largest distance of another
      interpolant's median from "at": the systematic error of the method), "by" {name:
      median}, "edge" (the share of draws whose extremum is an end point),
      "raw_at" (the grid point of the largest mean), "value" (the extremum's height: the
      first interpolant's vertex through the means themselves, not the draws' maxima,
      which a noisy point biases upward), "value_sem" (its spread over the draws),
      "value_sys" (the other interpolants' distance), "top_mean" (the largest mean, a
      lower bound of the height) and its "top_sem".
    """
    x, mean, sem = (np.asarray(a, float) for a in (x, mean, sem))
    sign = 1.0 if kind == "max" else -1.0
    rng = np.random.default_rng(seed)
    sample = sign * draws_t(mean, sem, dof, draws, rng)
    idx = np.argmax(sample, axis=1)
    k0 = int(np.argmax(sign * mean))
    by, values = {}, {}
    for how in INTERPOLANTS:
        pos, val = locate(x, sample, sem, idx, how)
        by[how] = float(np.exp(np.median(np.log(pos))))
        if how == INTERPOLANTS[0]:
            lo, hi = np.exp(np.percentile(np.log(pos), [16, 84]))
            height = sign * val
        values[how] = sign * float(locate(x, sign * mean[None], sem, [k0], how)[1][0])
    at = by[INTERPOLANTS[0]]
    return dict(at=at, lo=float(lo), hi=float(hi),
                sys=float(max(abs(v - at) for v in by.values())), by=by,
                edge=float(np.mean((idx == 0) | (idx == len(x) - 1))),
                raw_at=float(x[k0]), value=float(values[INTERPOLANTS[0]]),
                value_sem=float(np.std(height)),
                value_sys=float(max(abs(v - values[INTERPOLANTS[0]]) for v in values.values())),
                top_mean=float(mean[k0]), top_sem=float(sem[k0]))


def fmt_extremum(p: dict, digits: int = 3) -> str:
    """"at (+hi / -lo stat, +-sys over the interpolants)"."""
    g = f"{{:.{digits}g}}"
    text = (f"{g.format(p['at'])} (+{p['hi'] - p['at']:.2g} / -{p['at'] - p['lo']:.2g} stat, "
            f"±{p['sys']:.2g} sys)")
    if p["edge"] > 0.05:
        text += f", at the range's end in {p['edge']:.0%} of draws"
    return text


# -- growth: a power law, or its local slopes ------------------------------------------

def chi2_sf(chi2: float, dof: int) -> float:
    """The probability of a chi-squared this large or larger with `dof` degrees of
    freedom (the regularised upper incomplete gamma function, by its series)."""
    if dof < 1:
        return float("nan")
    a, x = dof / 2, chi2 / 2
    if x <= 0:
        return 1.0
    term = total = 1.0 / a
    for n in range(1, 500):
        term *= x / (a + n)
        total += term
        if term < total * 1e-15:
            break
    lower = math.exp(-x + a * math.log(x) - math.lgamma(a)) * total
    return float(max(0.0, 1.0 - lower))


def power_law(x, y, y_err) -> dict:
    """y ~ x^b by weighted least squares in ln-ln: b, its error from the points' errors,
    chi^2, its degrees of freedom and p-value, and the local slopes between successive
    points with their errors. With p < 0.05 the power law does not describe the points
    and the local slopes are what there is."""
    x, y, e = (np.asarray(a, float) for a in (x, y, y_err))
    lx, ly, le = np.log(x), np.log(y), e / y
    w = 1 / le ** 2
    W, Wx, Wy = w.sum(), (w * lx).sum(), (w * ly).sum()
    Wxx, Wxy = (w * lx * lx).sum(), (w * lx * ly).sum()
    det = W * Wxx - Wx ** 2
    b = (W * Wxy - Wx * Wy) / det
    a = (Wy - b * Wx) / W
    chi2 = float(np.sum(w * (ly - a - b * lx) ** 2))
    dof = len(x) - 2
    local = [((ly[i + 1] - ly[i]) / (lx[i + 1] - lx[i]),
              math.hypot(le[i], le[i + 1]) / (lx[i + 1] - lx[i])) for i in range(len(x) - 1)]
    return dict(b=float(b), b_err=float(math.sqrt(W / det)), chi2=chi2, dof=dof,
                p=chi2_sf(chi2, dof) if dof > 0 else float("nan"), local=local)
