import atexit
import os
import shutil
import sys
import tempfile

import numpy as np
import pytest

# The suite's own compilation cache, shared by its subprocesses (the command line turns the
# cache on by default): never the user's ~/.cache.
os.environ["JSHEAR_COMPILATION_CACHE"] = tempfile.mkdtemp(prefix="jshear-test-cache-")
atexit.register(shutil.rmtree, os.environ["JSHEAR_COMPILATION_CACHE"], ignore_errors=True)

import jshear  # noqa: E402
from jshear import _x64  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))

DTYPES = [np.float32, np.float64]
# Per-dtype tolerance for quantities computed in the simulation's dtype.
TOL = {np.dtype(np.float32): 1e-6, np.dtype(np.float64): 1e-12}


def _kernel_built() -> bool:
    from jshear.dem import kernel
    return kernel.available()


def _lammps_problem() -> str | None:
    try:
        from jshear.lammps import open_lammps
        open_lammps().close()
    except Exception as err:  # noqa: BLE001  (absent or broken: say why)
        return f"{type(err).__name__}: {err}"
    return None


# What the tests skip where it is missing. `--require=kernel,lammps` (the README's test
# command and CI, which install both) turns a missing one into a failure of the session,
# so that their tests can't skip silently there.
OPTIONAL = {
    "kernel": lambda: None if _kernel_built() else
    f"the compiled contact kernel is unavailable ({_kernel_reason()})",
    "lammps": _lammps_problem,
}


def _kernel_reason():
    from jshear.dem import kernel
    return kernel.unavailable_reason()


def pytest_addoption(parser):
    parser.addoption("--require", default="", metavar="kernel,lammps",
                     help="fail the session where one of these is missing, instead of "
                          "skipping its tests")


def pytest_configure(config):
    wanted = [w.strip() for w in config.getoption("--require").split(",") if w.strip()]
    unknown = sorted(set(wanted) - set(OPTIONAL))
    if unknown:
        raise pytest.UsageError(f"--require: unknown {unknown}; choose from {sorted(OPTIONAL)}")
    problems = [f"--require={w}: {msg}" for w in wanted if (msg := OPTIONAL[w]())]
    if problems:
        pytest.exit("\n".join(problems), returncode=4)


# The DEM contact step's paths (`contact_kernel`): the pure-JAX reference and the compiled
# kernel (skipped where it is not built). A test parametrised over them runs on both.
PATHS = ["jax", pytest.param("compiled", marks=pytest.mark.skipif(
    not _kernel_built(), reason="the compiled contact kernel is not built"))]


@pytest.fixture
def x64():
    """jax's 64-bit mode for a test that calls jshear's lower-level functions in float64
    (`jshear.sweep` and the other entry points scope it themselves)."""
    import jax
    with _x64.scope():
        yield


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return np.dtype(request.param)


# A small DEM scene (60 grains, about 7 d high) and its default short sweep, shared by the
# DEM test modules: preparing a packing is most of a small sweep's time.
DEM_SCENE = dict(n_grains=60, lx=8.0, packing_start=0.45, relax_ekin=1e-6)
DEM_SMALL = dict(DEM_SCENE, duration=3.0, sample_every=0.1, n_blocks=3, progress=False)


@pytest.fixture(scope="session")
def dem_small_file(tmp_path_factory):
    """Path of a finished sweep vw = [0.1, 1.0] x seeds [0, 1] of DEM_SMALL with frames;
    its packings serve as `packings=` for the other DEM tests."""
    path = tmp_path_factory.mktemp("dem") / "small.h5"
    jshear.sweep("dem", vw=[0.1, 1.0], seeds=2, frames=True, out=path, **DEM_SMALL)
    return path


@pytest.fixture(scope="session")
def dem_small(dem_small_file):
    return jshear.load(dem_small_file)
