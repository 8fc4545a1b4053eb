"""Command line: `python -m jshear sweep MODEL [options]` and `python -m jshear plot FILE`.

The sweep options come from the model (`jshear.models`): its sweep axis, the options
every sweep shares (`jshear.run.options`) and the fields of its parameters dataclass
(`jshear.params`), spelled with dashes: `--burn-in 2000`, `--delta 0.1 0.3 1.0`.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from jshear import models
from jshear.run import options as joptions
from jshear import params as jparams

_TRUE, _FALSE, _NONE = ("true", "yes", "1", "on"), ("false", "no", "0", "off"), ("none", "auto")


def _bool_parser(flag: str, optional: bool):
    def parse(text: str):
        word = text.strip().lower()
        if word in _TRUE:
            return True
        if word in _FALSE:
            return False
        if optional and word in _NONE:
            return None
        allowed = "true or false" + (" (or none: the default rule)" if optional else "")
        raise argparse.ArgumentTypeError(f"{flag} must be {allowed}, got {text!r}")
    return parse


def _optional_float(text: str):
    return None if text.strip().lower() in _NONE else float(text)


def _add_param(parser, field):
    meta = jparams.meta(field)
    flag = "--" + field.name.replace("_", "-")
    kind, default = meta["kind"], field.default
    help_text = f"{meta['help']} (default {default})"
    if kind is bool or kind == "optional bool":
        parser.add_argument(flag, type=_bool_parser(flag, kind == "optional bool"),
                            default=default, metavar="BOOL", help=help_text)
    elif kind == "optional float":
        parser.add_argument(flag, type=_optional_float, default=default, help=help_text)
    elif kind == "path":
        parser.add_argument(flag, default=default, help=help_text)
    elif kind in (int, float, str):
        parser.add_argument(flag, type=kind, default=default, choices=meta["choices"],
                            help=help_text)
    else:
        raise TypeError(f"parameter {field.name}: no command-line kind {kind!r}")


def _add_shared(parser, model):
    h = joptions.SHARED_HELP
    parser.add_argument("--" + model.axis.replace("_", "-"), dest=model.axis, type=float,
                        nargs="+", default=list(model.cli_axis),
                        help=f"sweep axis values (default {list(model.cli_axis)})")
    parser.add_argument("--seeds", type=int, nargs="+", default=[model.cli_seeds],
                        help=f"{h['seeds']} (default {model.cli_seeds})")
    parser.add_argument("--seed", type=int, default=joptions.SHARED["seed"],
                        help=f"{h['seed']} (default 0)")
    parser.add_argument("--n-blocks", type=int, default=None,
                        help=f"{h['n_blocks']} (default {joptions.SHARED['n_blocks']}; with "
                             f"--extend, the file's block length)")
    parser.add_argument("--chunk-blocks", type=int, default=joptions.SHARED["chunk_blocks"],
                        help=f"{h['chunk_blocks']} (default 1)")
    parser.add_argument("--member-group", default=None,
                        help=f"{h['member_group']} (default {model.member_group!r})")
    parser.add_argument("--observables", nargs="+", default=None,
                        help=f"{h['observables']}: {' '.join(model.observables.available)}")
    parser.add_argument("--series", nargs="*", default=None, help=h["series"])
    parser.add_argument("--part", default=None, metavar="K/N", help=h["part"])


def _sweep_kwargs(args, model) -> dict:
    kwargs = {model.axis: getattr(args, model.axis)}
    seeds = args.seeds
    kwargs["seeds"] = seeds[0] if len(seeds) == 1 else seeds
    for name in ("seed", "n_blocks", "chunk_blocks", "member_group", "observables", "series",
                 "part"):
        if getattr(args, name) is not None:
            kwargs[name] = getattr(args, name)
    for field in jparams.fields(model.params_type):
        kwargs[field.name] = getattr(args, field.name)
    return kwargs


def build_parser(model: str | None = None) -> argparse.ArgumentParser:
    """The command line of every registered model; given `model`, the sweep options of
    that model alone (the others are not imported: `sweep meso` starts without jax-md)."""
    parser = argparse.ArgumentParser(prog="python -m jshear", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_sweep = sub.add_parser("sweep", help="run a sweep and write an HDF5 file")
    kinds = p_sweep.add_subparsers(dest="model", required=True)
    for name in models.names():
        mp = kinds.add_parser(name, help=f"the {name} model")
        if model is not None and name != model:
            continue
        spec = models.get(name)
        mp.add_argument("--out", required=True, help="HDF5 file written as the sweep goes")
        mp.add_argument("--no-progress", action="store_true")
        mp.add_argument("--overwrite", action="store_true",
                        help="replace an --out file written by a different sweep")
        mp.add_argument("--max-chunks", type=int, default=None,
                        help="stop after this many chunks (resume by running again)")
        mp.add_argument("--extend", action="store_true",
                        help="go on from the finished sweep in --out to a longer run "
                             f"(a longer --{spec.length_param.replace('_', '-')}, every "
                             "other parameter the file's)")
        mp.add_argument("--devices", default="auto",
                        help="devices this process spreads the members over: 'auto' (on a "
                             "CPU one device per core, else every GPU) or a count")
        mp.add_argument("--workers", default=None,
                        help="run on this many worker processes ('auto': the cores "
                             "available), merged into --out")
        _add_shared(mp, spec)
        for field in jparams.fields(spec.params_type):
            _add_param(mp, field)
    p_merge = sub.add_parser("merge", help="join the files of the parts of a sweep "
                             "(run with --part K/N) into one sweep file")
    p_merge.add_argument("files", nargs="+")
    p_merge.add_argument("--out", required=True)
    p_merge.add_argument("--overwrite", action="store_true")
    p_plot = sub.add_parser("plot", help="draw the figures of sweep files (files of models "
                            "that pair, e.g. a DEM and a meso file, also give the side-by-side "
                            "panels)")
    p_plot.add_argument("files", nargs="+")
    p_plot.add_argument("--outdir", default="figures")
    p_plot.add_argument("--format", default="png")
    p_plot.add_argument("--discard", type=float, default=None,
                        help="transient (time units) left out of the averages "
                             "(default: the model's, e.g. the DEM's first quarter)")
    return parser


def _start_devices(argv) -> str | None:
    """For a sweep, make this process's CPU devices before anything starts jax (building
    the parser imports the models, and jax-md's import starts it). Returns an error."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] != "sweep":
        return None
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--devices", default="auto")
    pre.add_argument("--workers", default=None)
    known, _ = pre.parse_known_args(argv[1:])
    if known.workers is not None:
        return None  # the workers make their own
    from jshear.run import devices as jdevices
    try:
        jdevices.use_cpu_devices(jdevices.count(known.devices, "--devices"))
    except ValueError as err:
        return str(err)
    except RuntimeError as err:
        if known.devices == "auto":
            return None  # called in a process whose jax runs already: its devices
        return f"--devices: {err}"
    return None


def _sweep_model(argv) -> str | None:
    """The registered model that `sweep MODEL ...` names, else None."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) > 1 and argv[0] == "sweep" and argv[1] in models.names():
        return argv[1]
    return None


def main(argv=None) -> int:
    error = _start_devices(argv)
    args = build_parser(_sweep_model(argv)).parse_args(argv)
    if error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    if args.command == "sweep":
        import jshear
        # A process of its own: the persistent cache is on unless JSHEAR_COMPILATION_CACHE=off.
        jshear.enable_compilation_cache()
        model = models.get(args.model)
        try:
            res = jshear.sweep(args.model, out=args.out, progress=not args.no_progress,
                               overwrite=args.overwrite, max_chunks=args.max_chunks,
                               devices=args.devices if args.workers is None else "auto",
                               workers=args.workers, extend=args.extend,
                               **_sweep_kwargs(args, model))
        except (ValueError, RuntimeError, jshear.SimulationError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except jshear.WriteError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        except jshear.SweepStopped as stop:  # what to do is said on stderr already
            return stop.exit_code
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

    if args.command == "merge":
        from jshear.io import SweepLocked, merge
        try:
            res = merge(args.files, args.out, overwrite=args.overwrite)
        except (ValueError, FileNotFoundError, SweepLocked) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(res)
        print(f"wrote {args.out}")
        return 0

    import matplotlib
    matplotlib.use("Agg")
    from jshear import plots
    from jshear.io import load
    try:
        results = [load(path) for path in args.files]
        figs = {}
        for res in results:
            partner_model = models.lookup(res.model, "compare_with")
            partners = [r for r in results if r.model == partner_model]
            discard = (args.discard if args.discard is not None
                       else models.lookup(res.model, "default_discard", lambda p: 0.0)(res.params))
            figs.update(plots.figures(res, outdir=args.outdir, fmt=args.format,
                                      discard=discard,
                                      partner=partners[0] if len(partners) == 1 else None))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name in figs:
        print(f"wrote {os.path.join(args.outdir, name)}.{args.format}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
