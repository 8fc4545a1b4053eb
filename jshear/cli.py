"""Command line: `python -m jshear sweep MODEL [options]` and `python -m jshear plot FILE`.

The sweep options are the model's parameters (those of `jshear.meso.program` or
`jshear.dem.program`), spelled with dashes: `--burn-in 2000`, `--delta 0.1 0.3 1.0`.
"""

from __future__ import annotations

import argparse
import inspect
import os
import sys

import numpy as np

DEFAULT_AXIS = {
    # The paper's Fig. 4b/4d range, denser where n_sb and the stress turn.
    "meso": ("delta", [0.001, 0.01, 0.03, 0.06, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7,
                       0.8, 0.9, 1.0, 1.2]),
    "dem": ("vw", [0.1, 0.3, 1.0, 3.0]),
}
DEFAULT_SEEDS = {"meso": 8, "dem": 2}


def _add_program_options(parser, builder, axis, seeds):
    for name, par in inspect.signature(builder).parameters.items():
        flag = "--" + name.replace("_", "-")
        default = par.default
        if name == axis[0]:
            parser.add_argument(flag, type=float, nargs="+", default=axis[1],
                                help=f"sweep axis values (default {axis[1]})")
        elif name == "seeds":
            parser.add_argument(flag, type=int, default=seeds,
                                help=f"seeds per value (default {seeds})")
        elif isinstance(default, (tuple, list)):
            parser.add_argument(flag, nargs="*", default=list(default),
                                help=f"default {' '.join(map(str, default))}")
        elif isinstance(default, bool):
            parser.add_argument(flag, type=lambda s: s.lower() in ("1", "true", "yes"),
                                default=default, help=f"default {default}")
        elif isinstance(default, (int, float, str)):
            parser.add_argument(flag, type=type(default), default=default,
                                help=f"default {default}")
        elif name == "packings":
            parser.add_argument(flag, default=None, help="sweep file whose packings to reuse")
        elif name == "series":
            parser.add_argument(flag, nargs="*", default=None,
                                help="full series to keep (default: the model's)")
        elif default is None:
            parser.add_argument(flag, type=float, default=None, help="default None")


def _discard(res, discard):
    if res.model != "dem":
        return 0.0  # the meso sweep's burn-in is already dropped
    return 0.25 * float(res.params["duration"]) if discard is None else discard


def main(argv=None) -> int:
    from jshear.driver import _programs
    programs = _programs()
    parser = argparse.ArgumentParser(prog="python -m jshear", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_sweep = sub.add_parser("sweep", help="run a sweep and write an HDF5 file")
    models = p_sweep.add_subparsers(dest="model", required=True)
    for model, builder in programs.items():
        mp = models.add_parser(model, help=f"the {model} model")
        mp.add_argument("--out", required=True, help="HDF5 file written as the sweep goes")
        mp.add_argument("--no-progress", action="store_true")
        mp.add_argument("--overwrite", action="store_true",
                        help="replace an --out file written by a different sweep")
        mp.add_argument("--max-chunks", type=int, default=None,
                        help="stop after this many chunks (resume by running again)")
        _add_program_options(mp, builder, DEFAULT_AXIS[model], DEFAULT_SEEDS[model])
    p_plot = sub.add_parser("plot", help="draw the figures of sweep files (a DEM and a "
                            "meso file together also give the side-by-side panels)")
    p_plot.add_argument("files", nargs="+")
    p_plot.add_argument("--outdir", default="figures")
    p_plot.add_argument("--format", default="png")
    p_plot.add_argument("--discard", type=float, default=None,
                        help="DEM transient (time units) left out of the averages "
                             "(default: the first quarter of the duration)")
    args = parser.parse_args(argv)

    if args.command == "sweep":
        import jshear
        builder = programs[args.model]
        params = {name: getattr(args, name) for name in inspect.signature(builder).parameters
                  if getattr(args, name, None) is not None}
        try:
            res = jshear.sweep(args.model, out=args.out, progress=not args.no_progress,
                               overwrite=args.overwrite, max_chunks=args.max_chunks, **params)
        except (ValueError, jshear.SimulationError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(res)
        for name in sorted(res.blocks):
            mean, sem = res.mean(name), res.sem(name)
            if mean.ndim == 1:
                rows = ", ".join(f"{m:.4g}±{s:.2g}" for m, s in zip(mean, np.nan_to_num(sem)))
                print(f"{name}: {rows}")
        t = res.timing
        print("timing: " + ", ".join(f"{k}={v:.3g}" for k, v in sorted(t.items())))
        print(f"wrote {args.out}")
        return 0

    import matplotlib
    matplotlib.use("Agg")
    from jshear import plots
    from jshear.io import load
    try:
        results = [load(path) for path in args.files]
        meso = [r for r in results if r.model == "meso"]
        figs = {}
        for res in results:
            partner = meso[0] if res.model == "dem" and len(meso) == 1 else None
            figs.update(plots.figures(res, outdir=args.outdir, fmt=args.format,
                                      discard=_discard(res, args.discard),
                                      meso=partner))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name in figs:
        print(f"wrote {os.path.join(args.outdir, name)}.{args.format}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
