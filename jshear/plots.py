"""Figures of the paper from a Result or a sweep file (matplotlib).

Each function takes a `Result` (or a path to a sweep file) and an optional matplotlib
Axes, draws one panel, and returns the Axes.
"""

from __future__ import annotations

import os

import numpy as np

from jshear import observables


def _result(source):
    from jshear.io import load
    from jshear.result import Result
    if isinstance(source, Result):
        return source
    if isinstance(source, (str, os.PathLike)):
        return load(source)
    raise TypeError(f"expected a jshear Result or a sweep file path, got {type(source).__name__}")


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(4.5, 3.5), constrained_layout=True)
    return ax


_LABELS = {"delta": r"$\Delta$", "vw": r"$v_w$"}


def mean_vs_param(source, name: str, *, ax=None, discard: float = 0.0, label=None,
                  ylabel=None, logx=None, **plot_kw):
    """A record's mean against the sweep parameter, with standard-error bars."""
    res = _result(source)
    ax = _axes(ax)
    stats = res.stats(name, discard)
    x = res.param_values
    ax.errorbar(x, stats["mean"], yerr=np.nan_to_num(stats["sem"]), marker="o", ms=4,
                capsize=2, label=label, **plot_kw)
    ax.set_xlabel(_LABELS.get(res.param_name, res.param_name))
    ax.set_ylabel(ylabel or name)
    if logx or (logx is None and np.all(x > 0) and x.max() / x.min() > 50):
        ax.set_xscale("log")
    return ax


def shear_bands(source, *, ax=None, discard: float = 0.0, label=None):
    """Mean number of shear bands n_sb against the sweep parameter (paper Fig. 4a/4b)."""
    ax = mean_vs_param(source, "n_sb", ax=ax, discard=discard, label=label,
                       ylabel=r"$n_{sb}$")
    ax.set_title("shear bands")
    return ax


def stress(source, *, ax=None, discard: float = 0.0, label=None):
    """Mean shear stress sigma_xz / sigma_zz with errors (paper Fig. 4c/4d)."""
    ax = mean_vs_param(source, "stress", ax=ax, discard=discard, label=label,
                       ylabel=r"$\sigma_{xz}/\sigma_{zz}$")
    ax.set_title("shear stress")
    return ax


def avalanche_distribution(source, *, ax=None, level=None, kind: str = "below",
                           discard: float = 0.0, bins_per_decade: int = 5, select=None):
    """Log-binned avalanche size distribution P(s) per parameter value (Fig. 2/5).

    Args:
      select: indices of the parameter values to draw (default all).
    """
    res = _result(source)
    ax = _axes(ax)
    sizes = res.avalanche_sizes(level=level, kind=kind, discard=discard)
    select = range(len(sizes)) if select is None else select
    for p in select:
        centers, density, _ = observables.log_binned_pdf(sizes[p], bins_per_decade=bins_per_decade)
        nz = density > 0
        label = f"{_LABELS.get(res.param_name, res.param_name)} = {res.param_values[p]:g}"
        ax.loglog(centers[nz], density[nz], marker="o", ms=3, label=label)
    ax.set_xlabel("s")
    ax.set_ylabel("P(s)")
    ax.set_title("avalanche sizes")
    ax.legend(fontsize="small")
    return ax


_FIGURE_NAMES = {
    "meso": {"n_sb": "meso_fig4b_nsb", "stress": "meso_fig4d_stress",
             "avalanches": "meso_fig5_avalanches"},
    "dem": {"n_sb": "dem_fig4a_nsb", "stress": "dem_fig4c_stress",
            "avalanches": "dem_fig2_avalanches"},
}


def figures(source, outdir=None, fmt: str = "png", discard: float = 0.0):
    """The paper's sweep figures that a result supports: n_sb and stress against the
    sweep parameter (Fig. 4), and P(s) (Fig. 2 for the DEM, Fig. 5 for the model).

    Args:
      source: a Result or a sweep file path.
      outdir: save each figure there as `<name>.<fmt>` when given.
      discard: transient (time units) left out of the averages.

    Returns:
      dict figure name -> matplotlib Figure.
    """
    import matplotlib.pyplot as plt
    res = _result(source)
    names = _FIGURE_NAMES.get(res.model, _FIGURE_NAMES["meso"])
    panels = []
    if "n_sb" in res.blocks:
        panels.append(("n_sb", shear_bands))
    if "stress" in res.blocks:
        panels.append(("stress", stress))
    if "stress" in res.data:
        panels.append(("avalanches", avalanche_distribution))
    figs = {}
    for key, fn in panels:
        fig, ax = plt.subplots(figsize=(4.5, 3.5), constrained_layout=True)
        fn(res, ax=ax, discard=discard)
        figs[names[key]] = fig
    if outdir is not None:
        os.makedirs(outdir, exist_ok=True)
        for name, fig in figs.items():
            fig.savefig(os.path.join(os.fspath(outdir), f"{name}.{fmt}"), dpi=120)
    return figs
