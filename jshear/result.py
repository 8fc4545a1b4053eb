"""The result of a sweep: labelled arrays, means with errors, timing."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from jshear import models, observables

if TYPE_CHECKING:
    import xarray


class Result:
    """What `jshear.sweep` and `jshear.load` return.

    Attributes:
      model: the model's name in `jshear.models` ("meso", "dem").
      param_name: the sweep axis ("delta", "vw").
      param_values: `[P]` values of the sweep axis, also reachable as
        `result.<param_name>` (e.g. `result.delta`).
      seeds: `[S]` seed numbers.
      params: dict of every parameter of the sweep.
      data: dict name -> array: full series `[P, S, T, ...]` for the names stored as
        series, "time" `[T]` (model time at the end of each record interval), and, where
        the observables include it, "avalanche_sizes": a list of `P` arrays of sizes
        (time units) pooled over seeds (the excursions below each member's mean
        stress).
      blocks: dict name -> `[P, S, B, ...]` block sums over the records of each time
        block.
      block_count: `[B]` records in each block (0 for a block not yet run).
      block_start: `[B]` model time at each block's start.
      timing: dict of wall seconds by phase ("compile_s", "<phase>_s", "io_s",
        "total_s") and the work done ("<phase>_<unit>").
      complete: False for a sweep stopped early (see `max_chunks`), or still running.
      chunks_done: recorded chunks committed.
      time_per_record: model time of one record interval.
      n_recorded: records `[T]` written so far (all of them in a complete result).
      frames: dict of snapshots (DEM with frames=True): "time" `[F]` and `[P, S, F, ...]`
        arrays "pos" (bulk then wall grains), "radius", "vel", "omega" (bulk grains).
      warmup_time: model time run before the records (a burn-in), not recorded.
      phases: names of the (init, warm-up, run) phases of `timing`.
      extensions: the extensions of a finished sweep this one went on from
        (`sweep(..., extend=True)`), oldest first: dicts with length_param,
        extended_from, extended_to, from_records, to_records, from_blocks, to_blocks,
        when and jshear_version; () for a sweep run to its length in one go.
    """

    model: str
    param_name: str
    param_values: np.ndarray
    seeds: np.ndarray
    params: dict[str, Any]
    data: dict[str, Any]
    blocks: dict[str, np.ndarray]
    block_count: np.ndarray
    block_start: np.ndarray
    timing: dict[str, Any]
    complete: bool
    chunks_done: int
    time_per_record: float
    n_recorded: int
    frames: dict[str, np.ndarray]
    warmup_time: float
    phases: tuple[str, ...]
    extensions: tuple[dict, ...]

    def __init__(self, *, model: str, param_name: str, param_values: Any, seeds: Any,
                 params: dict[str, Any], data: dict[str, Any], blocks: dict[str, np.ndarray],
                 block_count: Any, block_start: Any, timing: dict[str, Any], complete: bool,
                 chunks_done: int, time_per_record: float, n_recorded: int,
                 frames: dict[str, np.ndarray] | None = None, warmup_time: float = 0.0,
                 phases: Sequence[str] | None = None, extensions: Sequence[dict] = ()):
        self.model = model
        self.param_name = param_name
        self.param_values = np.asarray(param_values)
        self.seeds = np.asarray(seeds)
        self.params = params
        self.data = data
        self.blocks = blocks
        self.block_count = np.asarray(block_count)
        self.block_start = np.asarray(block_start)
        self.timing = timing
        self.complete = complete
        self.chunks_done = chunks_done
        self.time_per_record = time_per_record
        self.n_recorded = n_recorded
        self.frames = frames or {}
        self.warmup_time = float(warmup_time)
        self.phases = tuple(phases or _model_phases(model))
        self.extensions = tuple(dict(e) for e in extensions)
        if "avalanche_sizes" in params.get("observables", ()) and "stress" in data:
            # Pooled over seeds, below each member's mean (`avalanche_sizes` for others).
            data["avalanche_sizes"] = self.avalanche_sizes()

    def __getattr__(self, name: str) -> np.ndarray:
        if name != "param_name" and name == self.__dict__.get("param_name"):
            return self.param_values
        raise AttributeError(name)

    def __repr__(self) -> str:
        names = sorted(self.blocks)
        state = "complete" if self.complete else f"partial ({self.chunks_done} chunks)"
        return (f"Result(model={self.model!r}, {self.param_name}={self.param_values.tolist()}, "
                f"seeds={len(self.seeds)}, records={names}, {state})")

    # -- statistics ------------------------------------------------------------------
    def _check_name(self, name: str) -> None:
        if name not in self.blocks:
            raise ValueError(f"no record {name!r} in this result; it has {sorted(self.blocks)}")

    def _selected_sums(self, name: str, discard: float) -> tuple[np.ndarray, np.ndarray]:
        """Block sums `[P, S, B', ...]` and counts `[B']` of the times > discard: whole
        blocks, or (for a stored series) the kept records re-blocked."""
        if discard <= self.block_start[0]:
            return self.blocks[name], self.block_count
        if name in self.data:
            keep = (self.data["time"] > discard) & (np.arange(len(self.data["time"])) < self.n_recorded)
            series = self.data[name][:, :, keep]
            if series.shape[2] == 0:
                raise ValueError(f"discard={discard} leaves no recorded time "
                                 f"(records end at t = {self.data['time'][self.n_recorded - 1]:.6g})")
            n_blocks = min(len(self.block_count), series.shape[2])
            edges = (np.arange(n_blocks + 1) * series.shape[2]) // n_blocks
            return np.add.reduceat(series.astype(float), edges[:-1], axis=2), np.diff(edges)
        keep = self.block_start >= discard
        if not np.any(keep & (self.block_count > 0)):
            raise ValueError(f"discard={discard} leaves no whole time block of {name!r}; "
                             f"block starts: {self.block_start.tolist()}")
        return self.blocks[name][:, :, keep], self.block_count[keep]

    def stats(self, name: str, discard: float = 0.0) -> dict[str, Any]:
        """Mean and errors of a record over seeds and time (see
        `observables.ensemble_mean_sem`), after discarding times <= `discard`.

        A record with a weight (the DEM's n_sb, weighted by plastic_events) is the mean
        over the weighted samples only: sum(record) / sum(weight), per block and seed.

        Returns:
          dict of arrays `[P, ...]`: "mean", "sem", "sem_ensemble", "sem_time", and
          "wall_s", the wall seconds of the whole sweep that produced them.
        """
        discard = float(discard)
        if not np.isfinite(discard) or discard < 0:
            raise ValueError(f"discard must be a finite time >= 0, got {discard}")
        if name == "avalanche_sizes" and name not in self.blocks:
            return self._avalanche_stats(discard)
        self._check_name(name)
        sums, count = self._selected_sums(name, discard)
        weight = self.params.get("weights", {}).get(name)
        if weight is not None:
            if (name in self.data) != (weight in self.data) and discard > self.block_start[0]:
                # One stored as a series, one not: whole blocks for both.
                keep = self.block_start >= discard
                if not np.any(keep):
                    raise ValueError(f"discard={discard} leaves no whole time block; block "
                                     f"starts: {self.block_start.tolist()}")
                sums = self.blocks[name][:, :, keep]
                weight_sums = self.blocks[weight][:, :, keep]
            else:
                weight_sums, _ = self._selected_sums(weight, discard)
            out = observables.ensemble_mean_sem(sums, weight_sums)
        else:
            out = observables.ensemble_mean_sem(sums, count)
        out["wall_s"] = float(self.timing.get("total_s", np.nan))
        return out

    def mean(self, name: str, discard: float = 0.0) -> np.ndarray:
        """Mean of a record over seeds and time, `[P, ...]`."""
        return self.stats(name, discard)["mean"]

    def sem(self, name: str, discard: float = 0.0, kind: str = "combined") -> np.ndarray:
        """Standard error of `mean(name)`, `[P, ...]`.

        kind: "combined" (the larger of the two below), "ensemble" (seed scatter) or
        "time" (block averaging within seeds).
        """
        keys = {"combined": "sem", "ensemble": "sem_ensemble", "time": "sem_time"}
        if kind not in keys:
            raise ValueError(f"kind must be one of {list(keys)}, got {kind!r}")
        return self.stats(name, discard)[keys[kind]]

    # -- avalanches ------------------------------------------------------------------
    def _avalanche_stats(self, discard: float) -> dict[str, Any]:
        """Mean avalanche size (time units): mean over seeds of each seed's mean size,
        its error the seed scatter (`ensemble_mean_sem` with one block per seed)."""
        per_member = self.avalanche_sizes(discard=discard, pooled=False)
        sums = np.array([[[m.sum()] for m in row] for row in per_member])    # [P, S, 1]
        counts = np.array([[[m.size] for m in row] for row in per_member])  # [P, S, 1]
        out = observables.ensemble_mean_sem(sums, counts)
        out["wall_s"] = float(self.timing.get("total_s", np.nan))
        return out

    def avalanche_sizes(self, *, name: str = "stress", level: float | None = None,
                        kind: str = "below", discard: float = 0.0,
                        pooled: bool = True) -> list:
        """Avalanche sizes for each parameter value, pooled over seeds.

        Args:
          name: the series (must be stored as a series).
          level: the level; None takes each member's own time-mean.
          kind: "below" (default: the excursions under the level), "above" or "both"
            (see `observables.avalanche_sizes`).
          discard: drop times <= discard first.
          pooled: pool the seeds (else one array per seed).

        Returns:
          list of `P` float arrays of sizes in time units (pooled), or `P` lists of `S`.
        """
        if name not in self.data:
            raise ValueError(f"avalanche sizes need the full series of {name!r}; run the sweep "
                             f"with series=[{name!r}, ...] (stored series: "
                             f"{sorted(k for k in self.data if k != 'time')})")
        keep = (self.data["time"] > discard) & (np.arange(len(self.data["time"])) < self.n_recorded)
        out: list = []
        for p in range(len(self.param_values)):
            sizes: list[np.ndarray] = []
            for s in range(len(self.seeds)):
                series = np.asarray(self.data[name][p, s, keep], dtype=float)
                if series.size == 0:  # a partial sweep that has recorded nothing yet
                    sizes.append(np.zeros(0))
                    continue
                lvl = series.mean() if level is None else float(level)
                sizes.append(observables.avalanche_sizes(series, lvl, kind=kind,
                                                         dt=self.time_per_record))
            out.append(np.concatenate(sizes) if pooled else sizes)
        return out

    # -- the model's extras ---------------------------------------------------------
    def _extra(self, name: str) -> Callable[..., Any]:
        fn = models.lookup(self.model, name)
        if not callable(fn):
            raise ValueError(f"{name} is not defined for results of the {self.model!r} model")
        return fn

    def profile_z(self, discard: float = 0.0) -> np.ndarray:
        """Centres `[P, n_bins]` of the velocity-profile bins, each sweep value's own,
        from records after `discard` time units (the model's definition; the DEM:
        `jshear.dem.model.profile_z`)."""
        return self._extra("profile_z")(self, discard)

    def strain(self) -> np.ndarray:
        """Shear strain `[P, T]` at each record time (the model's definition; the DEM:
        `jshear.dem.model.strain`)."""
        return self._extra("strain")(self)

    # -- export --------------------------------------------------------------------
    def to_xarray(self) -> xarray.Dataset:
        """The result as an `xarray.Dataset` (the optional extra `xarray`), labelled by the
        model's own sweep axis.

        Dimensions: the sweep axis (`param_name`, e.g. "vw" or "delta", coordinate
        `param_values`), "seed" (`seeds`), "sample" (the recorded intervals, with the
        coordinate "time" at each one's end), "bin" (the bins of a binned record such as
        a velocity profile, with the coordinate "z" where the model defines `profile_z`;
        a record with more axes gets "<name>_dim<k>") and "block" (time blocks, with
        "block_start" and "block_count").

        Variables: every stored series `[P, S, sample, ...]` (the recorded samples only:
        a partial sweep stops at `n_recorded`); every record not stored as a series as its
        block means `[P, S, block, ...]` (weighted records divided by their weight's
        block sums; blocks without samples NaN).

        Attributes: every parameter (`params`; booleans as 0/1, None as "None", dicts
        and lists of strings as JSON, so that netCDF3 can hold them), "model",
        "param_name", "complete", "time_per_record", "warmup_time" and the timing as
        "timing_<key>". `ds.sel(**{result.param_name: value})` selects one parameter
        value; `ds.to_netcdf(path)` writes netCDF (scipy, a dependency of jax, writes
        netCDF3 with no further package).

        Raises:
          ImportError: xarray is not installed (pip install 'jshear[xarray]').
        """
        try:
            import xarray as xr
        except ImportError as err:
            raise ImportError("Result.to_xarray needs xarray, the optional extra "
                              "'xarray': pip install 'jshear[xarray]'") from err
        axis = self.param_name
        n_rec = int(self.n_recorded)
        coords = {axis: self.param_values, "seed": self.seeds,
                  "sample": np.arange(n_rec),
                  "time": ("sample", np.asarray(self.data["time"])[:n_rec]),
                  "block": np.arange(len(self.block_count)),
                  "block_start": ("block", self.block_start),
                  "block_count": ("block", self.block_count)}

        def extra_dims(name, shape):
            if len(shape) == 1:
                return ("bin",)
            return tuple(f"{name}_dim{k}" for k in range(len(shape)))

        variables = {}
        for name, values in self.data.items():
            if name == "time" or not isinstance(values, np.ndarray) or values.ndim < 3:
                continue
            values = values[:, :, :n_rec]
            variables[name] = ((axis, "seed", "sample") + extra_dims(name, values.shape[3:]),
                               values)
        weights = self.params.get("weights", {})
        for name, sums in self.blocks.items():
            if name in variables:
                continue
            sums = np.asarray(sums, float)
            weight = weights.get(name)
            if weight is not None and weight in self.blocks:
                count = np.asarray(self.blocks[weight], float)
            else:
                count = np.broadcast_to(self.block_count.astype(float), sums.shape[:3])
            count = count.reshape(count.shape + (1,) * (sums.ndim - 3))
            with np.errstate(invalid="ignore", divide="ignore"):
                means = np.where(count > 0, sums / np.where(count > 0, count, 1.0), np.nan)
            variables[name] = ((axis, "seed", "block") + extra_dims(name, sums.shape[3:]),
                               means)
        if any("bin" in dims for dims, _ in variables.values()):
            try:
                coords["z"] = ((axis, "bin"), np.asarray(self.profile_z()))
            except (ValueError, KeyError, TypeError):
                pass  # a model without profile_z, or a result without what it needs
        attrs = {key: _attr(value) for key, value in self.params.items()}
        attrs.update(model=self.model, param_name=axis, complete=int(bool(self.complete)),
                     time_per_record=float(self.time_per_record),
                     warmup_time=float(self.warmup_time))
        attrs.update({f"timing_{k}": _attr(v) for k, v in self.timing.items()})
        return xr.Dataset(variables, coords=coords, attrs=attrs)


def _model_phases(model: str) -> tuple[str, ...]:
    """The model's phase names (init, warm-up, run); the generic ones for a model that is
    not registered here."""
    phases = models.lookup(model, "phases", None)
    return tuple(phases) if isinstance(phases, (tuple, list)) else ("init", "warmup", "run")


def _attr(value: Any) -> Any:
    """A parameter as a netCDF attribute: numbers, strings and numeric arrays as they
    are; booleans 0/1; None "None"; dicts and string lists JSON."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if value is None:
        return "None"
    if isinstance(value, (int, float, str, np.integer, np.floating)):
        return value
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True, default=str)
    array = np.asarray(value)
    if array.dtype.kind in "biuf" and array.ndim <= 1:
        return array.astype(int) if array.dtype.kind == "b" else array
    return json.dumps(np.asarray(value).tolist() if array.dtype.kind != "O" else list(value),
                      default=str)
