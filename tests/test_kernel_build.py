"""How the compiled contact kernel is built and loaded across jaxlib versions
(jshear.dem.kernel's load check).

XLA registers an FFI handler built against its own XLA FFI API version or an older one,
and refuses a newer one (after calling into it; and where jax's CPU backend has not
started, only when it starts, which then fails). So the kernel says which version it was
built against, and `jshear.dem.kernel` compares it with the running jaxlib's before XLA
sees the handler: a
kernel the runtime can't serve (or one that doesn't say, or not a kernel at all, or no
file) is unavailable with a reason that says how to rebuild, one RuntimeWarning, and the
pure-JAX step, never a crash.

Stand-ins for kernels built against other jaxlibs are tiny shared objects compiled here
(skipped without a C compiler): they report a version, and their handler aborts the
process if XLA ever calls it. They run in subprocesses (a crash there fails the test, not
the session, and the kernel's load is cached per process).
"""

from __future__ import annotations

import ctypes.util
import json
import os
import shutil
import subprocess
import sys
import textwrap

import jaxlib.version
import pytest

from jshear.dem import kernel

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The XLA FFI API version in the C API header (xla/ffi/api/c_api.h) of each jaxlib wheel,
# read from the wheels: the independent reference for runtime_ffi_api.
FFI_API_OF_JAXLIB = {"0.6.1": (0, 1), "0.6.2": (0, 1), "0.7.0": (0, 1), "0.7.1": (0, 1),
                     "0.7.2": (0, 1), "0.8.0": (0, 1), "0.8.1": (0, 2), "0.8.2": (0, 2),
                     "0.8.3": (0, 2), "0.9.0": (0, 2), "0.9.0.1": (0, 2), "0.9.1": (0, 3),
                     "0.9.2": (0, 3), "0.10.0": (0, 3), "0.10.1": (0, 3), "0.10.2": (0, 3)}

needs_kernel = pytest.mark.skipif(not kernel.available(),
                                  reason=f"no contact kernel: {kernel.unavailable_reason()}")


def test_runtime_ffi_api_is_the_jaxlib_wheels():
    if jaxlib.version.__version__ not in FFI_API_OF_JAXLIB:
        pytest.skip(f"jaxlib {jaxlib.version.__version__}: FFI API version not tabulated")
    assert kernel.runtime_ffi_api() == FFI_API_OF_JAXLIB[jaxlib.version.__version__]


@needs_kernel
def test_built_kernel_records_a_version_the_runtime_serves():
    """The object's FFI API version (its headers) is the one of the jaxlib it names
    (setup.py's JSHEAR_JAXLIB_VERSION), and lies in what the runtime registers."""
    info = kernel.build_info()
    assert info["path"] == kernel.library_path()
    runtime = kernel.runtime_ffi_api()
    assert info["ffi_api"][0] == runtime[0]
    assert kernel.MIN_FFI_API <= info["ffi_api"] <= runtime
    if info["jaxlib"] in FFI_API_OF_JAXLIB:
        assert info["ffi_api"] == FFI_API_OF_JAXLIB[info["jaxlib"]]


@pytest.fixture
def reloaded(monkeypatch):
    """The kernel's load redone in this process (its cached state restored after)."""
    saved = dict(kernel._state)
    kernel._state.clear()
    yield monkeypatch
    kernel._state.clear()
    kernel._state.update(saved)


@needs_kernel
@pytest.mark.parametrize("runtime", ["older minor", "other major"])
def test_real_kernel_refused_by_an_older_runtime(reloaded, runtime):
    """The built kernel against a runtime that looks older (or of another ABI): refused
    before registration, with the versions and the rebuild command in the reason."""
    built = kernel.build_info()["ffi_api"]
    kernel._state.clear()
    fake = (built[0], built[1] - 1) if runtime == "older minor" else (built[0] + 1, 0)
    reloaded.setattr(kernel, "runtime_ffi_api", lambda: fake)
    assert not kernel.available()
    reason = kernel.unavailable_reason()
    assert reason.startswith("RuntimeError: the kernel was built against jaxlib ")
    assert f"(XLA FFI API {built[0]}.{built[1]})" in reason
    assert f"to {fake[0]}.{fake[1]} only" in reason
    assert "pip install -e . --no-build-isolation" in reason
    assert kernel.build_info() is None


@needs_kernel
def test_real_kernel_loads_where_the_runtime_header_is_missing(reloaded):
    """No header to read: XLA's own check decides (the kernel registers here)."""
    reloaded.setattr(kernel, "runtime_ffi_api", lambda: None)
    assert kernel.available() and kernel.unavailable_reason() is None


# --- Stand-in kernels, in subprocesses -------------------------------------------------

FAKE_SOURCE = r"""
#include <stdlib.h>
/* The handler: XLA calls it at registration (for its metadata); it must never get it. */
void *JshearDemContact(void *call_frame) { (void)call_frame; abort(); }
#ifdef FFI_MAJOR
int JshearFfiApiMajor(void) { return FFI_MAJOR; }
int JshearFfiApiMinor(void) { return FFI_MINOR; }
const char *JshearBuiltWithJaxlib(void) { return "9.9.9"; }
#endif
"""

# In a fresh process: load first (before jax's CPU backend starts, where a registration
# that XLA refuses would take the backend down), then the "auto" choice twice (one
# warning), jax still working, and optionally two grains colliding head-on (they
# rebound) on the "auto" path against the "jax" path.
LOAD_SCRIPT = textwrap.dedent(r"""
    import json, sys, warnings
    from jshear.dem import kernel
    available, reason = kernel.available(), kernel.unavailable_reason()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compiled = [kernel.uses_compiled("auto"), kernel.uses_compiled("auto")]
    import jax.numpy as jnp
    out = dict(available=available, reason=reason, compiled=compiled,
               warnings=[f"{w.category.__name__}: {w.message}" for w in caught],
               jax_works=int(jnp.arange(4).sum()) == 6)
    if sys.argv[1] == "run":
        import numpy as np
        from jshear import dem
        from jshear.dem import contact
        law = contact.ContactLaw(1e4, 2 / 7 * 1e4, 50.0, 25.0, 0.3)
        def trajectory(path):
            run, carry = dem.free_grains([[4.0, 5.0], [5.0, 5.0]], [[0.5, 0.0], [-0.5, 0.0]],
                                         [0.5, 0.5], law=law, dt=1e-3, box=(20.0, 20.0),
                                         contact_kernel=path)
            traj = run(carry, 300)[1]
            return np.asarray(traj["pos"]), np.asarray(traj["vel"])
        (pos, vel), (pos_ref, vel_ref) = trajectory("auto"), trajectory("jax")
        out.update(same_trajectory=bool(np.array_equal(pos, pos_ref)
                                        and np.array_equal(vel, vel_ref)),
                   rebounded=bool(vel[0, 0, 0] > 0 > vel[-1, 0, 0]))
    print(json.dumps(out))
""")


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang", "g++"):
        if name and shutil.which(name):
            return name
    return None


def _fake_kernel(tmp_path, version) -> str:
    """A stand-in kernel reporting XLA FFI API `version` ((major, minor); None: no
    version symbols, as a kernel built before they existed)."""
    compiler = _compiler()
    if compiler is None:
        pytest.skip("no C compiler for the stand-in kernels")
    src, lib = tmp_path / "fake.c", tmp_path / "fake_kernel.so"
    src.write_text(FAKE_SOURCE)
    cmd = [compiler, "-x", "c", "-shared", "-fPIC", str(src), "-o", str(lib)]
    if version is not None:
        cmd += [f"-DFFI_MAJOR={version[0]}", f"-DFFI_MINOR={version[1]}"]
    subprocess.run(cmd, check=True, capture_output=True)
    return str(lib)


def _load_in_subprocess(lib: str, run: bool = False) -> dict:
    env = dict(os.environ, JSHEAR_KERNEL_LIB=lib, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", LOAD_SCRIPT, "run" if run else "load"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"the process crashed ({proc.returncode}):\n{proc.stderr}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _assert_fell_back(out: dict, reason: str):
    """Unavailable for `reason` (a substring), one warning saying so, the pure-JAX path,
    and jax working after."""
    assert out["available"] is False
    assert reason in out["reason"], out["reason"]
    assert out["compiled"] == [False, False]
    assert len(out["warnings"]) == 1, out["warnings"]
    assert out["warnings"][0].startswith("RuntimeWarning: jshear: the compiled DEM contact "
                                         "kernel is unavailable (")
    assert out["reason"] in out["warnings"][0]
    assert "running the pure-JAX contact step" in out["warnings"][0]
    assert out["jax_works"]


@pytest.mark.heavy
def test_kernel_of_a_newer_jaxlib_falls_back(tmp_path):
    """A kernel built against headers one FFI API minor version newer than this jaxlib's
    (as one built against a newer jaxlib): the warning, the pure-JAX path (the same
    collision as contact_kernel="jax"), and the process alive."""
    major, minor = kernel.runtime_ffi_api()
    out = _load_in_subprocess(_fake_kernel(tmp_path, (major, minor + 1)), run=True)
    _assert_fell_back(out, f"built against jaxlib 9.9.9 (XLA FFI API {major}.{minor + 1})")
    assert "pip install -e . --no-build-isolation" in out["reason"]
    assert out["rebounded"] and out["same_trajectory"]


@pytest.mark.parametrize("which", ["next major", "below the minimum"])
def test_kernel_of_another_ffi_abi_falls_back(tmp_path, which):
    major, _ = kernel.runtime_ffi_api()
    version = (major + 1, 0) if which == "next major" else (0, kernel.MIN_FFI_API[1] - 1)
    out = _load_in_subprocess(_fake_kernel(tmp_path, version))
    _assert_fell_back(out, f"(XLA FFI API {version[0]}.{version[1]}), and the installed "
                           f"jaxlib {jaxlib.version.__version__} registers XLA FFI API")


def test_kernel_without_version_falls_back(tmp_path):
    """A kernel that doesn't say what it was built against (built before it did)."""
    out = _load_in_subprocess(_fake_kernel(tmp_path, None))
    _assert_fell_back(out, "RuntimeError: the kernel does not say which XLA FFI API version")
    assert "pip install -e . --no-build-isolation" in out["reason"]


@pytest.mark.heavy
def test_not_a_kernel_falls_back(tmp_path):
    """A shared object without the handler (the C maths library), a file that is no
    shared object, and no file."""
    libm = ctypes.util.find_library("m")
    if libm is not None:
        out = _load_in_subprocess(libm)
        _assert_fell_back(out, "undefined symbol: JshearDemContact")
        assert out["reason"].startswith("AttributeError: ")
    junk = tmp_path / "junk.so"
    junk.write_text("not a shared object")
    _assert_fell_back(_load_in_subprocess(str(junk)), f"OSError: {junk}")
    _assert_fell_back(_load_in_subprocess(str(tmp_path / "missing.so")), "OSError: ")


def test_kernel_object_is_built_from_the_sources_beside_it():
    """In a checkout, the built kernel records the hash of csrc/'s sources as they are now
    (setup.py, jshear._sources): the build is optional, so an edit that fails to compile
    leaves the old object in place; the kernel then refuses it (the next test), and here
    the suite fails, naming the rebuild."""
    from jshear._sources import source_hash
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    lib = kernel.library_path()
    if (kernel.source_dir() is None or lib is None or os.environ.get("JSHEAR_KERNEL_LIB")
            or not os.path.abspath(lib).startswith(os.path.join(root, "jshear") + os.sep)):
        pytest.skip("no kernel built in this checkout")
    info = kernel.build_info()
    assert info is not None, kernel.unavailable_reason()
    assert info["sources"] == source_hash(kernel.source_dir()), (
        f"{lib} was built from other sources than csrc/: its last build failed or was not "
        "run (`pip install -e . --no-deps` rebuilds it and shows the compiler's errors)")


@needs_kernel
def test_stale_kernel_falls_back(reloaded, tmp_path):
    """Sources that differ from the object's (a copy of csrc/ with one line added): the
    object is refused before registration, the reason naming both hashes and the
    rebuild; an object named by $JSHEAR_KERNEL_LIB is not checked."""
    if os.environ.get("JSHEAR_KERNEL_LIB") or kernel.source_dir() is None:
        pytest.skip("the package's own kernel in a checkout only")
    edited = tmp_path / "csrc"
    shutil.copytree(kernel.source_dir(), edited)
    with open(edited / "dem_steps.cc", "a") as f:
        f.write("// an edit\n")
    reloaded.setattr(kernel, "source_dir", lambda: str(edited))
    assert not kernel.available()
    reason = kernel.unavailable_reason()
    assert reason.startswith("RuntimeError: stale kernel: ")
    assert "pip install -e . --no-build-isolation" in reason
    kernel._state.clear()
    reloaded.setenv("JSHEAR_KERNEL_LIB", kernel.library_path() or "")
    assert kernel.available(), kernel.unavailable_reason()
