"""The DEM contact step as a compiled C++ kernel (csrc/dem_contact.cc), called through
XLA's FFI on the CPU; which path a system takes (`contact_kernel`).

The kernel does what the pure-JAX `jshear.dem.step.contact_step` does: the contact law
(`jshear.dem.contact.pair_force`) once per pair of the pair list, with the same
floating-point operations in the same order, the new history, then each bulk grain's
force and torque summed over its row slots in slot order (partner order: the order that
makes a trajectory independent of when the list was rebuilt) and the walls' reaction
(per grain in slot order, then over the grains in index order). The pure-JAX step stays
the reference, the GPU path and the path to differentiate through: the kernel has no
derivative rules.

Paths (`DemParams.contact_kernel`, `SystemConfig.contact_kernel`):
* "jax": the pure-JAX contact step;
* "compiled": the kernel (a ValueError saying why where it is unavailable);
* "auto" (default): the kernel where the default backend is the CPU and the kernel is
  available, the pure-JAX step otherwise (one RuntimeWarning per process where a CPU
  run falls back because the kernel is missing or fails to load).

The shared object is built by `pip install -e .` (setup.py, an optional extension:
jshear/dem/_contact_kernel*.so); $JSHEAR_KERNEL_LIB names another build of it (a path).
It holds the compiled rebuild and steps too (`compiled_rebuild`, `compiled_steps`), which run
where this kernel does.
It says which XLA FFI API version it was built against (`build_info`), and it is handed
to XLA only where the running jaxlib registers that version (`runtime_ffi_api`): an object
built against a newer jaxlib's headers than the one installed is unavailable, with the
reason and the way to rebuild it. (XLA would refuse it too, calling into it to read its
version; and where jax's CPU backend has not started yet, jax defers the registration,
and XLA's refusal then fails the backend's start, and with it every jax computation of the
process.)
Under `jax.vmap` the call gets every input with the batch in front ("broadcast_all")
and loops over the members in C++ (one call per step for the whole batch).
"""

from __future__ import annotations

import ctypes
import glob
import os
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jshear import _checks
from jshear.dem.contact import ContactLaw

CONTACT_KERNELS = ("auto", "compiled", "jax")
TARGET = "jshear_dem_contact"
_SYMBOL = "JshearDemContact"
# XLA registers a handler built against an XLA FFI API version from MIN_FFI_API up to its
# own, and refuses a newer one (xla/ffi/ffi_api.cc). Every jaxlib of the supported range
# registers 0.1 (which jaxlib ships which version: docs/getting-started.md, "The compiled
# kernel and jaxlib's FFI API versions"). A different major version is a different ABI.
MIN_FFI_API = (0, 1)
REBUILD = ("rebuild it against the installed jaxlib: `pip install -e . --no-build-isolation` "
           "in a jshear checkout (needs setuptools>=77 and a C++17 compiler), or reinstall jshear")
_state: dict = {}


def library_path() -> str | None:
    """The shared object to load: $JSHEAR_KERNEL_LIB, else the one built into the
    package (None if there is none)."""
    env = os.environ.get("JSHEAR_KERNEL_LIB")
    if env:
        return env
    here = os.path.dirname(os.path.abspath(__file__))
    found = sorted(glob.glob(os.path.join(here, "_contact_kernel*.so")))
    return found[0] if found else None


def runtime_ffi_api() -> tuple[int, int] | None:
    """The XLA FFI API version of the running jaxlib, (major, minor): the one of the C API
    header it ships with (`jax.ffi.include_dir()`/xla/ffi/api/c_api.h, from the XLA it was
    built with). None where the header is missing."""
    try:
        with open(os.path.join(jax.ffi.include_dir(), "xla", "ffi", "api", "c_api.h")) as f:
            text = f.read()
    except OSError:
        return None
    found = [re.search(rf"^#define XLA_FFI_API_{part} (\d+)", text, re.M)
             for part in ("MAJOR", "MINOR")]
    if not all(found):
        return None
    return int(found[0].group(1)), int(found[1].group(1))


def _version(v) -> str:
    return f"{v[0]}.{v[1]}"


def _build_of(lib) -> dict:
    """What a loaded kernel object was built against (csrc/dem_contact.cc exports it):
    {"ffi_api": (major, minor), "jaxlib": version, "sources": the hash of the C++ sources
    (`jshear._sources`; None from an object that doesn't say)}; a RuntimeError where it
    doesn't say its FFI API."""
    try:
        major, minor = lib.JshearFfiApiMajor, lib.JshearFfiApiMinor
        built_with = lib.JshearBuiltWithJaxlib
    except AttributeError:
        raise RuntimeError(f"the kernel does not say which XLA FFI API version it was built "
                           f"against (built by an older jshear); {REBUILD}") from None
    major.restype = minor.restype = ctypes.c_int
    major.argtypes = minor.argtypes = built_with.argtypes = []
    built_with.restype = ctypes.c_char_p
    sources = getattr(lib, "JshearSourceHash", None)
    if sources is not None:
        sources.argtypes, sources.restype = [], ctypes.c_char_p
        sources = (sources() or b"unknown").decode("ascii", "replace")
    return {"ffi_api": (int(major()), int(minor())),
            "jaxlib": (built_with() or b"unknown").decode("ascii", "replace"),
            "sources": sources}


def source_dir() -> str | None:
    """The C++ sources beside the package (a source checkout: <root>/csrc), else None."""
    here = os.path.dirname(os.path.abspath(__file__))
    csrc = os.path.join(os.path.dirname(os.path.dirname(here)), "csrc")
    return csrc if os.path.isfile(os.path.join(csrc, "dem_contact.cc")) else None


def _check_sources(path: str, build: dict):
    """A RuntimeError where the package's own object, in a source checkout, was built
    from other sources than csrc/ holds now (an edit whose rebuild failed, or was never
    run, leaves the old object in place). An object named by $JSHEAR_KERNEL_LIB is the
    user's choice and is not checked."""
    csrc = source_dir()
    if csrc is None or os.environ.get("JSHEAR_KERNEL_LIB"):
        return
    from jshear._sources import source_hash
    now = source_hash(csrc)
    if build["sources"] != now:
        raise RuntimeError(
            f"stale kernel: {os.path.basename(path)} was built from other C++ sources "
            f"(hash {build['sources']}) than {csrc} holds now ({now}); {REBUILD}")


def _check_ffi_api(build: dict):
    """A RuntimeError where the running jaxlib can't register a handler of `build`'s XLA
    FFI API version (same major, from MIN_FFI_API to the runtime's)."""
    runtime = runtime_ffi_api()
    if runtime is None:  # no header to read: XLA's own check at registration
        return
    api = build["ffi_api"]
    if api[0] != runtime[0] or not MIN_FFI_API <= api <= runtime:
        import jaxlib.version
        raise RuntimeError(
            f"the kernel was built against jaxlib {build['jaxlib']} (XLA FFI API "
            f"{_version(api)}), and the installed jaxlib {jaxlib.version.__version__} "
            f"registers XLA FFI API {_version(MIN_FFI_API)} to {_version(runtime)} only; "
            f"{REBUILD}")


def _load() -> bool:
    if "ok" in _state:
        return _state["ok"]
    path = library_path()
    try:
        if path is None:
            raise OSError("not built: no jshear/dem/_contact_kernel*.so in the package; "
                          "reinstall with `pip install -e .` (needs a C++17 compiler)")
        lib = ctypes.CDLL(path)
        fn = getattr(lib, _SYMBOL)
        build = _build_of(lib)
        _check_ffi_api(build)  # before XLA sees the handler
        _check_sources(path, build)
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(fn), platform="cpu")
    except Exception as e:  # noqa: BLE001 -- any load failure means: fall back to JAX
        _state.update(ok=False, reason=f"{type(e).__name__}: {e}")
        return False
    _state.update(ok=True, reason=None, path=path, lib=lib, build=build)
    return True


class Companion:
    """A further handler of the kernel's shared object (the compiled rebuild, the steps):
    registered with XLA the first time it is asked for, where the kernel itself loaded
    (which checked the object's build); `available()` and `unavailable_reason()` as the
    kernel's."""

    def __init__(self, target: str, symbol: str, source: str):
        self.target, self.symbol, self.source = target, symbol, source
        self.state: dict = {}

    def load(self) -> bool:
        if "ok" in self.state:
            return self.state["ok"]
        try:
            if not available():
                raise RuntimeError(f"the contact kernel is unavailable "
                                   f"({unavailable_reason()})")
            path = library_path()
            lib = ctypes.CDLL(path)  # the object the kernel loaded (the same handle)
            try:
                fn = getattr(lib, self.symbol)
            except AttributeError:
                raise RuntimeError(f"{path} has no {self.symbol} (built without "
                                   f"{self.source})") from None
            jax.ffi.register_ffi_target(self.target, jax.ffi.pycapsule(fn), platform="cpu")
        except Exception as e:  # noqa: BLE001 -- any failure means: the JAX path
            self.state.update(ok=False, reason=f"{type(e).__name__}: {e}")
            return False
        self.state.update(ok=True, reason=None)
        return True

    def available(self) -> bool:
        return self.load()

    def unavailable_reason(self) -> str | None:
        self.load()
        return self.state.get("reason")


def law_attributes(law, dt: float, box, max_overlap: float, n_wall: int, friction: bool,
                   width: int) -> dict:
    """The attribute "law" of every compiled handler that runs the contact law (its
    decoding: csrc/dem_contact_core.h, LawAttrs): the law's constants, the time step, the
    box (lx, lz), the excess-overlap bound, the wall grains per wall, whether the history
    is carried and the rows' width W."""
    f64 = np.float64
    return dict(kn=f64(law.kn), kt=f64(law.kt), gamma_n=f64(law.gamma_n),
                gamma_t=f64(law.gamma_t), mu=f64(law.mu),
                limit_damping=np.bool_(law.limit_damping), dt=f64(dt), lx=f64(box[0]),
                lz=f64(box[1]), max_overlap=f64(max_overlap), n_wall=np.int64(n_wall),
                friction=np.bool_(friction), width=np.int64(width))


def build_info() -> dict | None:
    """The loaded kernel's path and what it was built against: {"path", "ffi_api":
    (major, minor), "jaxlib", "sources" (the hash of its C++ sources)} (None where it is
    unavailable)."""
    if not _load():
        return None
    return {"path": _state["path"], **_state["build"]}


def available() -> bool:
    """Whether the compiled kernel loaded and is registered with XLA (CPU only)."""
    return _load()


def unavailable_reason() -> str | None:
    """Why `available()` is False (None where it is True)."""
    _load()
    return _state.get("reason")


def check_compiled(backend: str | None = None):
    """Raise a ValueError saying why contact_kernel="compiled" can't run here (the
    kernel is unavailable, or the default backend is not the CPU)."""
    if not available():
        raise ValueError(f"contact_kernel='compiled': the compiled contact kernel is "
                         f"unavailable ({unavailable_reason()}); use 'auto' or 'jax'")
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu":
        raise ValueError(f"contact_kernel='compiled': the compiled contact kernel runs on "
                         f"the CPU only, the default backend is {backend!r}; use 'auto' "
                         f"or 'jax'")


def check_choice(choice: str) -> str:
    """`contact_kernel=choice` validated: one of CONTACT_KERNELS, and "compiled" only
    where it can run (a ValueError naming the parameter and saying why)."""
    choice = _checks.check_choice("contact_kernel", choice, CONTACT_KERNELS)
    if choice == "compiled":
        check_compiled()
    return choice


def uses_compiled(choice: str) -> bool:
    """Whether a system of `contact_kernel=choice` takes the compiled path (decided when
    its step is traced). "auto" falls back to JAX with one warning per process where the
    kernel is unavailable on a CPU."""
    if check_choice(choice) != "auto":
        return choice == "compiled"
    if jax.default_backend() != "cpu":
        return False
    if not available():
        if not _state.get("warned"):
            _state["warned"] = True
            warnings.warn(f"jshear: the compiled DEM contact kernel is unavailable "
                          f"({unavailable_reason()}); running the pure-JAX contact step "
                          f"(same results, slower on a CPU)", RuntimeWarning, stacklevel=2)
        return False
    return True


def contact_forces(law: ContactLaw, dt: float, box, n: int, n_wall: int,
                   max_overlap: float, friction: bool,
                   x, z, vx, vz, radius, omega,
                   pair_i, pair_j, pair_meff, pair_slot, xi, width: int,
                   vmap_method: str = "broadcast_all"):
    """Contact forces of one member (vmap it for a batch), as `contact_step`.

    Args:
      law, dt: the contact law and time step (static).
      box: (lx, box_z), the periodic box of the minimum image (static).
      n, n_wall: bulk grains and grains per wall (static); n_total = n + 2 n_wall.
      max_overlap: overlap flagged as excessive (static).
      friction: static; False: the normal force only (omega, xi ignored, may be None).
      x, z, vx, vz, radius, omega: partner tables `[n_total]` (bulk grains, then the
        bottom and top walls' grains).
      pair_i, pair_j: `[P]` int32 grains of each pair; pair_meff `[P]`; pair_slot `[P]`
        int32 (a pair where < W n); xi `[2, P]` history from the lower index's side.
      width: W, the rows' slots (static).
      vmap_method: how vmap batches the call ("broadcast_all": a loop over the members
        in C++; "sequential": one call per member).

    Returns:
      (force `[n, 2]`, torque `[n]` or None, xi `[2, P]` or None, wall_force `[2, 2]`
      ((bottom, top) x (x, z); zeros without walls), excess overlap: bool scalar).
    """
    if not _load():
        raise RuntimeError(f"jshear contact kernel unavailable: {_state['reason']}")
    dtype = jnp.result_type(x)
    if dtype not in (jnp.float32, jnp.float64):
        raise TypeError(f"float32 or float64 only, got {dtype}")
    n_total = n + 2 * n_wall
    if x.shape[-1] != n_total:
        raise ValueError(f"tables of {x.shape[-1]} grains, expected n + 2 n_wall = {n_total}")
    n_pairs = pair_i.shape[-1]
    if not friction:
        omega = jnp.zeros((0,), dtype)
        xi = jnp.zeros((0, n_pairs), dtype)
    i32 = jnp.int32
    args = [jnp.asarray(a, dtype) for a in (x, z, vx, vz, radius, omega)]
    args += [jnp.asarray(pair_i, i32), jnp.asarray(pair_j, i32), jnp.asarray(pair_meff, dtype),
             jnp.asarray(pair_slot, i32), jnp.asarray(xi, dtype)]
    n_xi = 2 if friction else 0
    out_types = (jax.ShapeDtypeStruct((n, 2), dtype),
                 jax.ShapeDtypeStruct((n if friction else 0,), dtype),
                 jax.ShapeDtypeStruct((n_xi, n_pairs), dtype),
                 jax.ShapeDtypeStruct((2, 2), dtype),
                 jax.ShapeDtypeStruct((), jnp.bool_))
    call = jax.ffi.ffi_call(TARGET, out_types, vmap_method=vmap_method)
    force, torque, xi_new, wall_force, excess = call(
        *args, law=law_attributes(law, dt, box, max_overlap, n_wall, friction, width))
    if not friction:
        torque, xi_new = None, None
    return force, torque, xi_new, wall_force, excess
