"""The model registry: the driver, CLI, plan, plots and Result find models here by name.

A model is an object with the attributes of `Model` (the protocol). The built-in models
are imported only when first asked for, so a broken model shows its own import error and
`import jshear` stays light. Adding a model is its own module plus one `register` call (a
line in `_BUILTIN` for a model of jshear's own).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Callable, Protocol

import numpy as np

_BUILTIN = {
    "meso": "jshear.meso:MODEL",
    "dem": "jshear.dem.model:MODEL",
}
_entries: dict = dict(_BUILTIN)
_loaded: dict = {}
# Where a built-in model's parameters dataclass imports without the model's engine, so
# that a sweep names a bad parameter before the engine's heavy imports (jax-md, the
# steps). The meso model's lives with the model (its module is the model).
_PARAMS = {"dem": "jshear.dem.config:DemParams"}


@dataclasses.dataclass(frozen=True)
class ObservableSpec:
    """The observables a model can compute and what each is made of.

    Attributes:
      available: names a user may ask for.
      default: those computed when none are asked for (None: all available).
      needs: {observable: records it is made of} (default: the record of its own name).
      needs_series: {observable: records it needs as full series}.
      default_series: records kept as full series by default (those that are computed).
    """

    available: tuple
    needs: dict = dataclasses.field(default_factory=dict)
    needs_series: dict = dataclasses.field(default_factory=dict)
    default_series: tuple = ()
    default: tuple | None = None

    @property
    def computed_by_default(self) -> tuple:
        return self.available if self.default is None else self.default


class Model(Protocol):
    """What a model gives jshear (`ModelSpec` declares one as data).

    Attributes:
      name: its registry key. title: its name in figure titles. axis: the sweep axis parameter ("vw"); axis_label its
        axis label (matplotlib text).
      params_type: frozen dataclass of the model's own parameters, with defaults; its
        `__post_init__` validates them (one place), and its fields give the stored
        config and the CLI options (`jshear.params`).
      cli_axis: default axis values of `python -m jshear sweep <name>`; cli_seeds its
        default seeds.
      member_group: default member grouping ("auto", "all" or an int).
      observables: its `ObservableSpec`.
      phases: names of its (init, warm-up, run) phases in `Result.timing`.
      length_param: the parameter that sets a run's length ("duration", "steps"; plan),
        warm-up included, in time units.
      figures: {figure kind: file name} of the paper figures it supports (`plots`).
      compare_with: a model whose result the plots put beside this one's, or None.
      check_axis(values) -> `[P]` float array (or a ValueError naming the axis).
      build(values, params, options) -> `jshear.run.program.Program`.
      default_discard(params) -> transient (time units) left out of plotted averages.
    Optional result extras, called by `Result` (e.g. `Result.profile_z()`):
      profile_z(result), strain(result).
    Optional file extras, called by `jshear.merge`:
      pad_packings(leaves, shapes) -> the saved packings `{leaf: [S, ...]}` widened to
        another part's trailing `shapes` (parts whose capacities grew differently).
    """

    def check_axis(self, values) -> np.ndarray: ...

    def build(self, values, params, options): ...

    def default_discard(self, params: dict) -> float: ...


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """A `Model` made of data and functions (how jshear's own models are declared); the
    fields are those of the protocol. `extras` holds the optional result extras by name
    (e.g. {"profile_z": fn}), reached as attributes."""

    name: str
    title: str
    axis: str
    axis_label: str
    params_type: type
    cli_axis: tuple
    cli_seeds: int
    member_group: object
    observables: ObservableSpec
    phases: tuple
    length_param: str
    figures: dict
    check_axis: Callable
    build: Callable
    default_discard: Callable
    compare_with: str | None = None
    extras: dict = dataclasses.field(default_factory=dict)

    def __getattr__(self, name):
        extras = self.__dict__.get("extras", {})
        if name in extras:
            return extras[name]
        raise AttributeError(f"model {self.__dict__.get('name')!r} has no {name!r}")


def register(name: str, model) -> None:
    """Register a model under `name`: the object, or "module:attribute" to import lazily."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"model name must be a non-empty string, got {name!r}")
    _entries[name] = model
    _loaded.pop(name, None)


def unregister(name: str) -> None:
    """Remove a registered model (built-in ones come back as they were)."""
    _loaded.pop(name, None)
    if name in _BUILTIN:
        _entries[name] = _BUILTIN[name]
    else:
        _entries.pop(name, None)


def names() -> list:
    """Names of the registered models."""
    return list(_entries)


def get(name: str):
    """The model registered as `name`, imported on first use.

    Raises:
      ValueError: no model of that name (the message lists the registered ones).
      ImportError: the model's module failed to import (its own error, chained).
    """
    if name in _loaded:
        return _loaded[name]
    if name not in _entries:
        raise ValueError(f"model must be one of {', '.join(map(repr, _entries))}; got {name!r}")
    entry = _entries[name]
    if isinstance(entry, str):
        module_name, attr = entry.split(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ImportError(f"jshear model {name!r} could not be imported from "
                              f"{module_name}: {err}") from err
        entry = getattr(module, attr)
    _loaded[name] = entry
    return entry


def light_params_type(name: str):
    """The parameters dataclass of the model registered as `name` where it imports
    without the model (`_PARAMS`; None otherwise, and for a model registered as an
    object or already imported: `get(name).params_type` is as cheap then)."""
    if name in _loaded or _entries.get(name) != _BUILTIN.get(name) or name not in _PARAMS:
        return None
    module_name, attr = _PARAMS[name].split(":")
    return getattr(importlib.import_module(module_name), attr)


def axis_label(model_name: str, param_name: str) -> str:
    """The axis label of a model's sweep parameter (the name itself for a model that is
    not registered here, e.g. a file of a model of another installation)."""
    try:
        return get(model_name).axis_label
    except (ValueError, ImportError):
        return param_name


def lookup(model_name: str, attr: str, default=None) -> Callable | object:
    """An attribute of a registered model, or `default` where the model or attribute
    is missing."""
    try:
        return getattr(get(model_name), attr, default)
    except (ValueError, ImportError):
        return default
