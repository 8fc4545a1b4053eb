import atexit
import os
import shutil
import sys
import tempfile

import numpy as np
import pytest

# The folder of what the suite's processes share (the xdist workers of `-n 2` inherit it
# from the controlling process, which removes it at the end).
_SUITE = "JSHEAR_TEST_SUITE_DIR"
if _SUITE not in os.environ:
    os.environ[_SUITE] = tempfile.mkdtemp(prefix="jshear-test-")
    atexit.register(shutil.rmtree, os.environ[_SUITE], ignore_errors=True)
# The suite's own compilation cache, shared by a test process and its subprocesses (the
# command line turns the cache on by default): never the user's ~/.cache. One per xdist
# worker: two processes writing one jax cache entry at once can leave a reader a torn one
# (a warning, and a compile), and the workers run different modules anyway.
os.environ["JSHEAR_COMPILATION_CACHE"] = os.path.join(
    os.environ[_SUITE], "jax-cache-" + os.environ.get("PYTEST_XDIST_WORKER", "main"))
# Under xdist (`-n 2`) each worker is one process on one core: XLA's own threads in each
# would oversubscribe the cores (as jshear's sweep workers, `jshear.run.workers`).
if "PYTEST_XDIST_WORKER" in os.environ and "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
os.makedirs(os.environ["JSHEAR_COMPILATION_CACHE"], exist_ok=True)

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


def shared(name: str, make):
    """The path `make(path)` wrote, made once for the whole run: the first process (of the
    xdist workers) to ask makes it under a lock, the others wait and reuse it. `make`
    writes one file at the path it is given."""
    import fcntl
    import pathlib
    path = pathlib.Path(os.environ[_SUITE]) / name
    with open(f"{path}.making", "w") as lock:  # not <out>.lock: the sweep locks that
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.exists():
            try:
                make(path)
            except BaseException:
                shutil.rmtree(f"{path}.commits", ignore_errors=True)
                path.unlink(missing_ok=True)
                raise
    return path


@pytest.fixture(scope="session")
def dem_small_file():
    """Path of a finished sweep vw = [0.1, 1.0] x seeds [0, 1] of DEM_SMALL with frames
    (made once for the whole run, `shared`); its packings serve as `packings=` for the
    other DEM tests. Read only: a test that writes copies it first."""
    return shared("dem_small.h5", lambda path: jshear.sweep(
        "dem", vw=[0.1, 1.0], seeds=2, frames=True, out=path, **DEM_SMALL))


@pytest.fixture(scope="session")
def dem_small(dem_small_file):
    return jshear.load(dem_small_file)


# The tests of the default suite that take seconds each (a subprocess, a sweep with
# preparation, a notebook, the pure-JAX rebuild at every step) carry `@pytest.mark.heavy`
# (a whole module: `pytestmark = pytest.mark.heavy`); `-m fast` leaves them out. Measured
# with --durations: a new test that takes over ~3 s is marked heavy.


# The modules that take longest, longest first (measured with --durations): under xdist
# (`-n 2 --dist loadfile`, each module on one worker) they start first, so that the two
# workers end together rather than one waiting on the last long module.
LONGEST_MODULES = ("test_rebuild", "test_workers", "test_dem", "test_notebooks", "test_meso",
                   "test_environment", "test_kernel", "test_crash_safety", "test_devices",
                   "test_study", "test_sweep_io", "test_parts")


def _module_order(item) -> int:
    module = item.module.__name__.rsplit(".", 1)[-1]
    return LONGEST_MODULES.index(module) if module in LONGEST_MODULES else len(LONGEST_MODULES)


def pytest_collection_modifyitems(config, items):
    """Order the modules longest first (a stable sort: each module's tests keep their
    order) and mark `fast` each test marked neither `heavy` nor `slow`."""
    items.sort(key=_module_order)
    for item in items:
        if not (item.get_closest_marker("heavy") or item.get_closest_marker("slow")):
            item.add_marker(pytest.mark.fast)
