"""A sweep's members spread over the devices of one process (`jshear.sweep(devices=...)`).

One process drives every local device of its backend: the members of a chunk are split
into equal shards, one per device, and run by `jax.shard_map` inside one compiled
program. On a GPU machine that is every GPU. On a CPU, jax shows one device for all cores
unless told otherwise before it starts; `use_cpu_devices` (or the environment variable
`JSHEAR_CPU_DEVICES`, read when jshear is imported) makes one device per core, so that a
sweep runs on every core with one compilation, one process and no merge. Each member
computes exactly what it computes alone: the records do not depend on the device count.

jshear never changes the device count of a process on its own, since that is jax's
global state, shared with the user's own jax code; the `jshear` command line (a process
of its own) does it by default.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

ENV = "JSHEAR_CPU_DEVICES"


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def count(n, name: str) -> int:
    """`n` as a count: "auto" (the cores available), an int >= 1, or its digits (from
    the command line); a ValueError naming `name` otherwise."""
    if n == "auto":
        return available_cores()
    if isinstance(n, str) and n.strip().isdigit():
        n = int(n)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name} must be 'auto' or an int >= 1, got {n!r}")
    return int(n)


def use_cpu_devices(n="auto") -> int:
    """Make jax show `n` CPU devices ("auto": one per core), so that a sweep's members
    run on all of them. Call it before anything in the process uses jax.

    Args:
      n: "auto" or an int >= 1.

    Returns:
      int: the number of CPU devices jax will show.

    Raises:
      ValueError: for a bad `n`.
      RuntimeError: if jax has already started with another count (it can't change then).
    """
    n = count(n, "n")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # jax refuses once its backends have started
        have = len(jax.devices("cpu"))
        if have != n:
            raise RuntimeError(
                f"jax already started with {have} CPU device(s); use_cpu_devices({n}) must "
                f"be called before anything uses jax (first thing after import jshear), "
                f"or set {ENV}={n} in the environment") from None
    return n


def from_env():
    """Apply `JSHEAR_CPU_DEVICES` ("auto" or a count) if it is set; on import of jshear."""
    value = os.environ.get(ENV, "").strip()
    if not value:
        return
    try:
        use_cpu_devices(count(value, ENV))
    except (ValueError, RuntimeError) as err:
        warnings.warn(f"{ENV}={value!r} ignored: {err}", stacklevel=2)


def resolve(devices) -> list:
    """`devices` as a list of jax devices: None / "auto" (every local device of the
    default backend), an int n >= 1 (the first n) or a list of devices."""
    local = jax.local_devices()
    if devices is None or devices == "auto":
        return local
    if isinstance(devices, (list, tuple)):
        if not devices or not all(isinstance(d, jax.Device) for d in devices):
            raise ValueError(f"devices must be 'auto', an int >= 1 or a list of jax devices, "
                             f"got {devices!r}")
        return list(devices)
    n = count(devices, "devices")
    if n > len(local):
        hint = (f" (on a CPU: jshear.use_cpu_devices({n}) first thing, or {ENV}={n})"
                if local[0].platform == "cpu" else "")
        raise ValueError(f"devices={n}, but this process has {len(local)} "
                         f"{local[0].platform} device(s){hint}")
    return local[:n]


def _pad(x, n_pad: int, axis: int):
    if not n_pad:
        return x
    last = jax.lax.slice_in_dim(x, x.shape[axis] - 1, x.shape[axis], axis=axis)
    return jnp.concatenate([x, jnp.repeat(last, n_pad, axis=axis)], axis=axis)


def _mesh(devices) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.array(devices), ("members",))


def home(devices):
    """Where a sharded function's inputs and outputs live: whole on the one device, or
    whole on every device of several (replicated; each takes its members' slice)."""
    if len(devices) == 1:
        return jax.sharding.SingleDeviceSharding(devices[0])
    return jax.sharding.NamedSharding(_mesh(devices), jax.sharding.PartitionSpec())


def members_per_device(n_members: int, devices) -> int:
    """The members each device runs (the last shard padded)."""
    return -(-n_members // len(devices))


def across(fn, devices, n_members: int, in_axes, out_axes):
    """`fn` for `n_members` members, run as equal shards of the members, one per device
    (`jax.shard_map`); to be called under jit.

    `fn` is written for the `members_per_device` members of one shard. Each positional
    argument's leaves have their member axis at `in_axes[i]` (0, 1, ...), or are the same
    for every member (None); each output's leaves have theirs at `out_axes[i]` (an output
    may be None). An int for `in_axes` / `out_axes` is that axis for all of them. The
    members are padded with copies of the last one to fill the shards, and the copies'
    results are dropped. The members are dealt to the shards in turn (device d gets
    members d, d + n_dev, ...), so that members next to each other in the sweep's order
    (one parameter value's seeds), which cost alike, are spread over the devices.
    """
    n_dev = len(devices)
    if n_dev == 1:
        return fn
    per_device = members_per_device(n_members, devices)
    n_pad = per_device * n_dev - n_members
    deal = np.arange(per_device * n_dev).reshape(per_device, n_dev).T.ravel()
    undeal = np.argsort(deal)
    spec = jax.sharding.PartitionSpec

    def spec_of(axis):
        return spec() if axis is None else spec(*([None] * axis + ["members"]))

    def pad(tree, axis):
        return tree if axis is None else jax.tree_util.tree_map(
            lambda x: jnp.take(_pad(x, n_pad, axis), deal, axis=axis), tree)

    def unpad(tree, axis):
        return jax.tree_util.tree_map(lambda x: jax.lax.slice_in_dim(
            jnp.take(x, undeal, axis=axis), 0, n_members, axis=axis), tree)

    def run(*args):
        axes_in = _axes(in_axes, len(args))
        # check_vma off: the loops inside start from member-independent constants.
        sharded = jax.shard_map(
            fn, mesh=_mesh(devices), in_specs=tuple(map(spec_of, axes_in)),
            out_specs=spec_of(out_axes) if isinstance(out_axes, int)
            else tuple(map(spec_of, out_axes)), check_vma=False)
        outs = sharded(*(pad(arg, axis) for arg, axis in zip(args, axes_in)))
        if isinstance(out_axes, int):
            return unpad(outs, out_axes)
        return tuple(unpad(out, axis) for out, axis in zip(outs, out_axes))
    return run


def _axes(axes, n: int) -> tuple:
    return (axes,) * n if isinstance(axes, int) else tuple(axes)


def in_groups(fn, group: int | None, n_members: int, in_axes, out_axes):
    """`fn` for `n_members` members run on groups of `group` members one after another
    (`lax.map`), inside one program; axes as for `across`. On a CPU a small group keeps a
    member's working set in cache. The last group is padded with copies of the last
    member, whose results are dropped."""
    if group is None or group >= n_members:
        return fn
    n_groups = -(-n_members // group)
    n_pad = n_groups * group - n_members

    def split(x, axis):  # member axis -> [n_groups, group] in front
        x = jnp.moveaxis(_pad(x, n_pad, axis), axis, 0)
        return x.reshape((n_groups, group) + x.shape[1:])

    def join(x, axis):  # [n_groups, ..., group at 1 + axis, ...] -> members at axis
        x = jnp.moveaxis(x, 0, axis)
        x = x.reshape(x.shape[:axis] + (n_groups * group,) + x.shape[axis + 2:])
        return jax.lax.slice_in_dim(x, 0, n_members, axis=axis)

    def run(*args):
        axes_in = _axes(in_axes, len(args))
        mapped = [None if axis is None else jax.tree_util.tree_map(lambda x, a=axis: split(x, a), arg)
                  for arg, axis in zip(args, axes_in)]

        def one_group(parts):
            return fn(*(arg if axis is None else part
                        for arg, part, axis in zip(args, parts, axes_in)))
        outs = jax.lax.map(one_group, mapped)
        if isinstance(out_axes, int):
            return jax.tree_util.tree_map(lambda x: join(x, out_axes), outs)
        return tuple(jax.tree_util.tree_map(lambda x, a=axis: join(x, a), out)
                     for out, axis in zip(outs, out_axes))
    return run


_RUNNING_ON = contextvars.ContextVar("jshear_devices", default=None)


@contextlib.contextmanager
def running_on(devices):
    """The devices `spread` uses inside this block (the driver sets them for a model's
    init and load)."""
    token = _RUNNING_ON.set(tuple(devices))
    try:
        yield
    finally:
        _RUNNING_ON.reset(token)


def spread(fn, n_members: int, group: int | None = None):
    """`jax.jit(fn)` with its members split over the devices of `running_on` (one device
    outside it), and on each device run in groups of `group` (`in_groups`; None: all at
    once). Every argument and output leaf of `fn` is member-major `[M, ...]`; inputs may
    be anywhere, outputs come back as `home` places them. The members' results must not
    depend on which others run beside them.

    Returns:
      The compiled function, cached per (fn, n_members, group, devices).
    """
    devices = (_RUNNING_ON.get() or (jax.local_devices()[0],))[:n_members]
    return _spread(fn, n_members, group, devices)


@functools.lru_cache(maxsize=64)
def _spread(fn, n_members: int, group, devices: tuple):
    where = home(devices)
    per_device = members_per_device(n_members, devices)
    jitted = jax.jit(across(in_groups(fn, group, per_device, 0, 0), devices, n_members, 0, 0),
                     in_shardings=where, out_shardings=where)

    def call(*args):
        return jitted(*jax.device_put(args, where))
    return call
