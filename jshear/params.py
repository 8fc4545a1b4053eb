"""Model parameters as frozen dataclasses: one list of names for the stored config, the
packing identity and the command line.

A model declares its parameters once, each with `param(default, help, ...)`; from the
fields come the config stored in a sweep file (`stored`), the subset that identifies a
prepared packing (`packing_fields`), and the CLI options (`jshear.cli`).
"""

from __future__ import annotations

import dataclasses

_META = "jshear"


def param(default, help: str, *, kind=None, stored: bool = True, packing: bool = False,
          choices=None):
    """A dataclass field of a model's parameters.

    Args:
      default: the default value.
      help: one line for the command line's --help.
      kind: the value's type on the command line (float, int, str, bool, "optional
        float", "optional bool", "path", "names"); default: the default's type.
      stored: kept in the sweep file's config under its own name (False for a
        parameter stored as the value it derives, e.g. kt_ratio as kt).
      packing: part of the identity of a prepared packing (reusing a packing needs it
        equal).
      choices: the allowed values of a str parameter (for --help).
    """
    if kind is None:
        kind = type(default)
    return dataclasses.field(default=default, metadata={_META: dict(
        help=help, kind=kind, stored=stored, packing=packing, choices=choices)})


def meta(field: dataclasses.Field) -> dict:
    return field.metadata.get(_META, dict(help="", kind=type(field.default), stored=True,
                                          packing=False, choices=None))


def fields(params_type) -> tuple:
    return dataclasses.fields(params_type)


def stored(params) -> dict:
    """The parameters kept in the config under their own names."""
    return {f.name: getattr(params, f.name) for f in fields(params) if meta(f)["stored"]}


def packing_fields(params) -> dict:
    """The parameters that identify a prepared packing."""
    return {f.name: getattr(params, f.name) for f in fields(params) if meta(f)["packing"]}


def names(params_type) -> list:
    return [f.name for f in fields(params_type)]


def normalise(params, **values):
    """Set validated, normalised values inside `__post_init__` of a frozen
    dataclass (each attribute in place)."""
    for name, value in values.items():
        object.__setattr__(params, name, value)
