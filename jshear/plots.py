"""Figures of the source study from a Result or a sweep file (matplotlib).

Each panel function takes a `Result` (or a path to a sweep file) and an optional
matplotlib Axes, draws one panel, and returns the Axes; the figure functions
(`figures`, `compare`, `profiles_figure`) return their Figures.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Iterable, Sequence, Union, cast

import numpy as np

from jshear import models, observables
from jshear.io import FilePath, as_result
from jshear.result import Result

if TYPE_CHECKING:
    from matplotlib.animation import FuncAnimation
    from matplotlib.axes import Axes
    from matplotlib.axis import Axis
    from matplotlib.figure import Figure

# What every function draws from: a Result, or a sweep file's path.
Source = Union[Result, FilePath]


def _result(source: Source) -> Result:
    return as_result(source)


def _figure(ax: Axes) -> Figure:
    """The Figure of an Axes that a function here made (a top-level one)."""
    return cast("Figure", ax.figure)


def _axes(ax: Axes | None) -> Axes:
    if ax is None:
        import matplotlib.pyplot as plt
        _, ax = plt.subplots(figsize=(4.5, 3.5), constrained_layout=True)
    return ax


def _axis_label(res: Result) -> str:
    return models.axis_label(res.model, res.param_name)


def mean_vs_param(source: Source, name: str, *, ax: Axes | None = None, discard: float = 0.0,
                  label: str | None = None, ylabel: str | None = None,
                  logx: bool | None = None, **plot_kw: Any) -> Axes:
    """A record's mean against the sweep parameter, with standard-error bars."""
    res = _result(source)
    ax = _axes(ax)
    stats = res.stats(name, discard)
    x = res.param_values
    ax.errorbar(x, stats["mean"], yerr=np.nan_to_num(stats["sem"]), marker="o", ms=4,
                capsize=2, label=label, **plot_kw)
    ax.set_xlabel(_axis_label(res))
    ax.set_ylabel(ylabel or name)
    if logx or (logx is None and np.all(x > 0) and x.max() / x.min() > 50):
        ax.set_xscale("log")
    return ax


def shear_bands(source: Source, *, ax: Axes | None = None, discard: float = 0.0,
                label: str | None = None) -> Axes:
    """Mean number of shear bands n_sb against the sweep parameter (paper Fig. 4a/4b)."""
    ax = mean_vs_param(source, "n_sb", ax=ax, discard=discard, label=label,
                       ylabel=r"$n_{sb}$")
    ax.set_title("shear bands")
    return ax


def stress(source: Source, *, ax: Axes | None = None, discard: float = 0.0,
           label: str | None = None) -> Axes:
    """Mean shear stress sigma_xz / sigma_zz with errors (paper Fig. 4c/4d)."""
    ax = mean_vs_param(source, "stress", ax=ax, discard=discard, label=label,
                       ylabel=r"$\sigma_{xz}/\sigma_{zz}$")
    ax.set_title("shear stress")
    return ax


def avalanche_distribution(source: Source, *, ax: Axes | None = None,
                           level: float | None = None, kind: str = "below",
                           discard: float = 0.0, bins_per_decade: int = 5,
                           select: Iterable[int] | None = None) -> Axes:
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
        label = f"{_axis_label(res)} = {res.param_values[p]:g}"
        ax.loglog(centers[nz], density[nz], marker="o", ms=3, label=label)
    ax.set_xlabel("s")
    ax.set_ylabel("P(s)")
    ax.set_title("avalanche sizes")
    ax.legend(fontsize="small")
    readable_log_ticks(ax.xaxis)
    return ax


def readable_log_ticks(axis: Axis) -> None:
    """Labels at 1, 2 and 5 per decade on a log axis, none on the minor ticks (which
    matplotlib labels, overlapping, when the axis spans less than about a decade)."""
    from matplotlib import ticker
    axis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(ticker.NullFormatter())


def clip_start_up(ax: Axes, time: np.ndarray, lines: Sequence[np.ndarray], skip: float,
                  label: str = "start-up peak") -> None:
    """Y limits from the lines' values after `time > skip` (1st to 95th percentile,
    padded by 20 %), so a start-up impulse does not flatten the transient; the clipped
    peak is named in a note on the panel.

    Args:
      time: `[T]` times of the lines' points. lines: list of `[T]` y values.
    """
    after = [y[time > skip] for y in lines]
    after = [a[np.isfinite(a)] for a in after if a.size]
    if not after:
        return
    values = np.concatenate(after)
    lo, hi = np.percentile(values, [1.0, 95.0])
    pad = 0.2 * (hi - lo) if hi > lo else 0.1 * max(abs(hi), 1e-12)
    peak = max(float(np.nanmax(y)) for y in lines)
    ax.set_ylim(lo - pad, hi + pad)
    if peak > hi + pad:
        ax.text(0.98, 0.96, f"{label} up to {peak:.3g} (off scale)", transform=ax.transAxes,
                ha="right", va="top", fontsize="small")


def _param_index(res: Result, value: float) -> int:
    """Index of the sweep value nearest `value` (None: all)."""
    return int(np.argmin(np.abs(res.param_values - float(value))))


def _param_label(res: Result, p: int) -> str:
    return f"{_axis_label(res)} = {res.param_values[p]:g}"


def transients(source: Source, *, axes: Sequence[Axes] | None = None,
               names: Sequence[str] = ("ekin", "stress"), against: str = "strain",
               select: Iterable[int] | None = None, start_up: float = 1.0) -> list[Axes]:
    """Seed-mean series from the start of shear for each v_w (paper Fig. 1: E_kin and
    sigma_xz against the shear strain 2 v_w t / gap).

    Args:
      axes: one Axes per name (default: a new figure with a row of panels).
      names: series to draw. against: "strain" or "time".
      select: indices of the sweep values to draw (default all).
      start_up: the stress panel's y range leaves out the first `start_up` time units
        (the impulse of the walls starting, up to ~20 P), and names its peak.

    Returns:
      The Axes, one per name.
    """
    res = _result(source)
    if against not in ("strain", "time"):
        raise ValueError(f"against must be 'strain' or 'time', got {against!r}")
    for name in names:
        if name not in res.data:
            raise ValueError(f"transients need the series of {name!r} (series=[{name!r}, ...])")
    if axes is None:
        import matplotlib.pyplot as plt
        _, grid = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.5),
                               constrained_layout=True, squeeze=False)
        axes = list(grid[0])
    axes = list(axes)
    n = res.n_recorded
    x_all = res.strain() if against == "strain" else np.broadcast_to(
        res.data["time"], (len(res.param_values), len(res.data["time"])))
    select = range(len(res.param_values)) if select is None else select
    ylabels = {"ekin": r"$E_{kin}$", "stress": r"$\sigma_{xz}/\sigma_{zz}$"}
    t = res.data["time"][:n]
    for ax, name in zip(axes, names):
        lines = []
        for p in select:
            y = np.mean(res.data[name][p, :, :n], axis=0)
            ax.plot(x_all[p, :n], y, lw=1, label=_param_label(res, p))
            lines.append(y)
        if name == "stress" and start_up > 0:
            clip_start_up(ax, t, lines, start_up)
        ax.set_xlabel(r"shear strain $\gamma$" if against == "strain" else "t")
        ax.set_ylabel(ylabels.get(name, name))
        if name == "ekin":
            ax.set_yscale("log")
        ax.set_xscale("log")
        ax.legend(fontsize="small")
    axes[0].set_title("transients from the start of shear")
    return axes


def velocity_profiles(source: Source, *, vw: float | None = None, ax: Axes | None = None,
                      samples: int = 3, seed: int = 0, discard: float = 0.0,
                      mean: bool = True) -> Axes:
    """Velocity profiles v_x(z) of one v_w (paper Fig. 3): `samples` instantaneous
    (record-window) profiles of one seed, evenly spaced in time, and the time mean.

    Args:
      vw: the sweep value (nearest; default the smallest).
      samples: how many instantaneous profiles (0: none; needs the velocity_profile
        series). seed: index of the seed whose samples are drawn.
      mean: also draw the seed- and time-mean profile with its error band.
    """
    res = _result(source)
    ax = _axes(ax)
    p = 0 if vw is None else _param_index(res, vw)
    z = res.profile_z(discard)[p]
    vwp = res.param_values[p]
    scale = vwp if vwp > 0 else 1.0
    if samples:
        if "velocity_profile" not in res.data:
            raise ValueError("instantaneous profiles need the velocity_profile series")
        keep = np.flatnonzero((res.data["time"] > discard)
                              & (np.arange(len(res.data["time"])) < res.n_recorded))
        for k in keep[np.linspace(0, keep.size - 1, samples + 2).astype(int)[1:-1]]:
            ax.plot(res.data["velocity_profile"][p, seed, k] / scale, z, lw=1,
                    label=f"t = {res.data['time'][k]:.4g}")
    if mean:
        st = res.stats("velocity_profile", discard)
        m, e = st["mean"][p] / scale, np.nan_to_num(st["sem"][p]) / scale
        ax.plot(m, z, "k--", lw=1.5, label="time mean")
        ax.fill_betweenx(z, m - e, m + e, color="k", alpha=0.2, lw=0)
    ax.set_xlabel(r"$v_x / v_w$")
    ax.set_ylabel("z (d)")
    ax.set_title(_param_label(res, p))
    ax.legend(fontsize="small")
    return ax


def ekin_scaling(source: Source, *, ax: Axes | None = None, discard: float = 0.0,
                 label: str | None = None) -> Axes:
    """Steady-state E_kin / v_w^2 against v_w with errors (paper Fig. 6)."""
    res = _result(source)
    ax = _axes(ax)
    st = res.stats("ekin", discard)
    vw = res.param_values
    ok = vw > 0
    ax.errorbar(vw[ok], st["mean"][ok] / vw[ok] ** 2, yerr=np.nan_to_num(st["sem"][ok]) / vw[ok] ** 2,
                marker="o", ms=4, capsize=2, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"$v_w$")
    ax.set_ylabel(r"$E_{kin} / v_w^2$")
    ax.set_title("kinetic energy scaling")
    return ax


def _frame(res: Result, vw: float | None, seed: int,
           frame: int) -> tuple[int, dict[str, np.ndarray]]:
    if not res.frames:
        raise ValueError("this result has no frames; run the sweep with frames=True")
    p = 0 if vw is None else _param_index(res, vw)
    n_frames = res.frames["time"].shape[0]
    if not -n_frames <= frame < n_frames:
        raise ValueError(f"frame must be in [-{n_frames}, {n_frames}), got {frame}")
    return p, {k: v[p, seed, frame] if k != "time" else v[frame] for k, v in res.frames.items()}


def _colour_values(fr: dict[str, np.ndarray], color_by: str) -> tuple[np.ndarray, str]:
    if color_by == "vx":
        return fr["vel"][:, 0], r"$v_x$"
    if color_by == "omega":
        if fr["omega"].shape[0] != fr["vel"].shape[0]:
            raise ValueError("color_by='omega': this run carries no rotation (mu = 0)")
        return fr["omega"], r"$\omega$"
    raise ValueError(f"color_by must be 'vx' or 'omega', got {color_by!r}")


def snapshot(source: Source, *, vw: float | None = None, seed: int = 0, frame: int = -1,
             color_by: str = "vx", ax: Axes | None = None, cmap: str = "coolwarm") -> Axes:
    """The grains and wall grains of one saved frame, discs to scale, bulk grains
    coloured by v_x or by spin omega (needs frames=True in the sweep)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle
    res = _result(source)
    p, fr = _frame(res, vw, seed, frame)
    if ax is None:
        import matplotlib.pyplot as plt
        lx = float(res.params["lx"])
        height = float(np.max(fr["pos"][:, 1]) + 1)
        _, ax = plt.subplots(figsize=(min(12, 0.35 * lx + 1), min(10, 0.35 * height + 0.5)),
                             constrained_layout=True)
    values, label = _colour_values(fr, color_by)
    n = values.shape[0]
    lx = float(res.params["lx"])
    circles: list[Circle] = []
    walls: list[Circle] = []
    colours: list[float] = []
    for i, ((x, z), r) in enumerate(zip(fr["pos"], fr["radius"])):
        for shift in (-lx, 0.0, lx):  # periodic images near the edges
            if -r <= x + shift <= lx + r:
                (circles if i < n else walls).append(Circle((x + shift, z), r))
                if i < n:
                    colours.append(values[i])
    lim = float(np.max(np.abs(values))) or 1.0
    bulk = PatchCollection(circles, cmap=cmap, lw=0)
    bulk.set_array(np.asarray(colours))
    bulk.set_clim(-lim, lim)
    ax.add_collection(bulk)
    ax.add_collection(PatchCollection(walls, color="0.4", lw=0))
    ax.set_xlim(0, lx)
    zs = fr["pos"][:, 1]
    ax.set_ylim(zs.min() - 1, zs.max() + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (d)")
    ax.set_ylabel("z (d)")
    ax.set_title(f"{_param_label(res, p)}, seed {res.seeds[seed]}, t = {fr['time']:.4g}")
    ax.figure.colorbar(bulk, ax=ax, label=label, shrink=0.8)
    return ax


def animation(source: Source, *, vw: float | None = None, seed: int = 0,
              color_by: str = "vx", path: FilePath | None = None, fps: int = 5) -> FuncAnimation:
    """A matplotlib animation of one member's saved frames (needs frames=True).

    Args:
      path: save it there and close its figure (a .gif is written with Pillow; other
        suffixes need the matching matplotlib writer, e.g. ffmpeg for .mp4).

    Returns:
      matplotlib.animation.FuncAnimation.
    """
    import matplotlib.pyplot as plt
    from matplotlib import animation as mpl_animation
    res = _result(source)
    _frame(res, vw, seed, 0)  # checks that there are frames
    n_frames = res.frames["time"].shape[0]
    fig = plt.figure(figsize=(6, 6))

    def draw(k: int) -> list:
        fig.clear()
        snapshot(res, vw=vw, seed=seed, frame=k, color_by=color_by, ax=fig.add_subplot())
        return []

    anim = mpl_animation.FuncAnimation(fig, draw, frames=n_frames, interval=1000 / fps)
    if path is not None:
        path = os.fspath(path)
        writer = mpl_animation.PillowWriter(fps=fps) if path.endswith(".gif") else None
        anim.save(path, writer=writer)
        plt.close(fig)  # saved: no stray figure in a notebook
    return anim


def compare(dem: Source, meso: Source, *, discard: float = 0.0,
            meso_discard: float = 0.0) -> dict[str, Figure]:
    """Side-by-side panels of two models' results, e.g. the DEM (left) and the
    mesoscopic model (right): n_sb (Fig. 4a with 4b), stress (4c with 4d), P(s) (2 with 5).

    Returns:
      dict name -> Figure ("compare_fig4_nsb", "compare_fig4_stress",
      "compare_avalanches").
    """
    import matplotlib.pyplot as plt
    left, right = _result(dem), _result(meso)
    figs: dict[str, Figure] = {}
    panels: tuple[tuple[str, Any], ...] = (
        ("compare_fig4_nsb", shear_bands), ("compare_fig4_stress", stress),
        ("compare_avalanches", avalanche_distribution))
    for name, fn in panels:
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
        fn(left, ax=a, discard=discard)
        fn(right, ax=b, discard=meso_discard)
        a.set_title(f"{_model_title(left)}: " + a.get_title())
        b.set_title(f"{_model_title(right)}: " + b.get_title())
        figs[name] = fig
    return figs


def _model_title(res: Result) -> str:
    return str(models.lookup(res.model, "title", res.model))


def profiles_figure(source: Source, *, discard: float = 0.0) -> Figure:
    """Paper Fig. 3: three instantaneous profiles of the slowest v_w (left) and one of
    the fastest (right), each with the time mean. Returns the Figure."""
    import matplotlib.pyplot as plt
    res = _result(source)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    velocity_profiles(res, vw=res.param_values.min(), ax=a, discard=discard)
    velocity_profiles(res, vw=res.param_values.max(), ax=b, samples=1, discard=discard)
    return fig


def figures(source: Source, outdir: FilePath | None = None, fmt: str = "png",
            discard: float = 0.0, partner: Source | None = None,
            partner_discard: float = 0.0) -> dict[str, Figure]:
    """The paper's figures that a result supports: those its model lists
    (`Model.figures`, kind -> file name) for which the result holds the data. Kinds:
    n_sb and stress against the parameter (Fig. 4), P(s) (Figs. 2, 5), transients
    (Fig. 1), velocity profiles (Fig. 3), E_kin / v_w^2 (Fig. 6), a snapshot of the last
    frame.

    Args:
      source: a Result or a sweep file path.
      outdir: save each figure there as `<name>.<fmt>` when given.
      discard: transient (time units) left out of the averages.
      partner: a result (or file) of the model this one's is compared with
        (`Model.compare_with`, e.g. the DEM with the mesoscopic model), for the
        side-by-side panels (`compare`); partner_discard its transient.

    Returns:
      dict figure name -> matplotlib Figure.
    """
    import matplotlib.pyplot as plt
    res = _result(source)
    listed = models.lookup(res.model, "figures", None)
    names: dict[str, str] = dict(listed) if isinstance(listed, dict) and listed else {
        "n_sb": f"{res.model}_nsb", "stress": f"{res.model}_stress",
        "avalanches": f"{res.model}_avalanches"}
    panels: list[tuple[str, Any]] = []
    if "n_sb" in names and "n_sb" in res.blocks:
        panels.append(("n_sb", shear_bands))
    if "stress" in names and "stress" in res.blocks:
        panels.append(("stress", stress))
    if "avalanches" in names and "stress" in res.data:
        panels.append(("avalanches", avalanche_distribution))
    if "ekin" in names and "ekin" in res.blocks:
        panels.append(("ekin", ekin_scaling))
    figs: dict[str, Figure] = {}
    for key, fn in panels:
        fig, ax = plt.subplots(figsize=(4.5, 3.5), constrained_layout=True)
        fn(res, ax=ax, discard=discard)
        figs[names[key]] = fig
    series = [n for n in ("ekin", "stress") if n in res.data]
    if "transients" in names and series and "gap" in res.blocks:
        figs[names["transients"]] = _figure(transients(res, names=series)[0])
    if "profiles" in names and "velocity_profile" in res.data and "gap" in res.blocks:
        figs[names["profiles"]] = profiles_figure(res, discard=discard)
    if "snapshot" in names and res.frames:
        figs[names["snapshot"]] = _figure(snapshot(res, vw=res.param_values.min()))
    if partner is not None:
        figs.update(compare(res, partner, discard=discard, meso_discard=partner_discard))
    if outdir is not None:
        os.makedirs(outdir, exist_ok=True)
        for name, fig in figs.items():
            fig.savefig(os.path.join(os.fspath(outdir), f"{name}.{fmt}"), dpi=120)
    return figs
