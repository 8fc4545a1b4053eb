"""The wheel as a user gets it: build it, install it where the source tree can't be
imported, and run it.

Usage: python3 .ci/wheel_check.py [--keep]

1. copies the tree's files (those git tracks or would track) to a scratch folder and
   builds the wheel there (`python -m build --wheel`, in a venv of its own), so that the
   source tree gets no build/ or egg-info;
2. checks the wheel holds the compiled kernel (jshear/dem/_contact_kernel*.so) and the
   package data (jshear/py.typed);
3. installs it into a clean venv with binary packages only and no compiler on PATH;
4. from another folder, imports jshear from that venv, checks the kernel loads
   (`jshear.dem.kernel.unavailable_reason()` is None), the version is the wheel's and
   py.typed is there, and runs a tiny meso sweep and a tiny DEM sweep on the kernel.

Exits non-zero, saying which step failed. The scratch folder is removed unless --keep.
"""

import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Run in the installed venv, from a folder outside the source tree.
SMOKE = r"""
import importlib.metadata, importlib.resources, os, sys, time
import numpy as np
import jshear
from jshear.dem import kernel

here = os.path.dirname(jshear.__file__)
assert here.startswith(sys.prefix), f"jshear imported from {here}, not the installed wheel"
assert kernel.unavailable_reason() is None, kernel.unavailable_reason()
assert jshear.__version__ == importlib.metadata.version("jshear"), jshear.__version__
assert importlib.resources.files("jshear").joinpath("py.typed").is_file()
t0 = time.perf_counter()
meso = jshear.sweep("meso", delta=[0.1, 0.5], seeds=2, L=16, steps=200, burn_in=20,
                    n_blocks=4, progress=False, out="meso.h5")
assert meso.data["stress"].shape == (2, 2, 180), meso.data["stress"].shape
assert ((0 < meso.mean("stress")) & (meso.mean("stress") < 1)).all(), meso.mean("stress")
assert (jshear.load("meso.h5").data["stress"] == meso.data["stress"]).all()
t1 = time.perf_counter()
dem = jshear.sweep("dem", vw=[1.0], seeds=1, n_grains=60, lx=8.0, packing_start=0.45,
                   relax_ekin=1e-6, duration=1.0, sample_every=0.1, n_blocks=2,
                   contact_kernel="compiled", progress=False, out="dem.h5")
assert all(np.isfinite(dem.mean(name)).all() for name in dem.blocks), dem.blocks
assert sorted(jshear.load("dem.h5").blocks) == sorted(dem.blocks)
t2 = time.perf_counter()
print(f"jshear {jshear.__version__} from {here}: kernel loaded; "
      f"meso sweep {t1 - t0:.1f} s, DEM sweep {t2 - t1:.1f} s")
"""


def run(step: str, cmd: list, **kwargs) -> None:
    t0 = time.perf_counter()
    print(f"wheel check: {step}", flush=True)
    done = subprocess.run(cmd, **kwargs)
    if done.returncode != 0:
        sys.exit(f"wheel check failed: {step} (exit {done.returncode}): {' '.join(cmd)}")
    print(f"wheel check: {step}: {time.perf_counter() - t0:.0f} s", flush=True)


def tree_files() -> list:
    out = subprocess.run(["git", "-C", ROOT, "ls-files", "-z", "--cached", "--others",
                          "--exclude-standard"], capture_output=True, check=True)
    return [name for name in out.stdout.decode().split("\0")
            if name and os.path.isfile(os.path.join(ROOT, name))]


def venv(path: str) -> str:
    subprocess.run([sys.executable, "-m", "venv", path], check=True)
    return os.path.join(path, "bin", "python")


def main(keep: bool) -> None:
    scratch = tempfile.mkdtemp(prefix="jshear-wheel-")
    try:
        src, dist, work = (os.path.join(scratch, n) for n in ("src", "dist", "work"))
        for name in tree_files():
            os.makedirs(os.path.dirname(os.path.join(src, name)), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, name), os.path.join(src, name))
        builder = venv(os.path.join(scratch, "build-venv"))
        run("install build", [builder, "-m", "pip", "install", "-q", "build"])
        run("build the wheel", [builder, "-m", "build", "--wheel", "--outdir", dist, src])
        wheels = glob.glob(os.path.join(dist, "jshear-*.whl"))
        if len(wheels) != 1:
            sys.exit(f"wheel check failed: expected one wheel in {dist}, found {wheels}")
        names = zipfile.ZipFile(wheels[0]).namelist()
        kernels = [n for n in names if n.startswith("jshear/dem/_contact_kernel") and
                   n.endswith(".so")]
        if not kernels or "jshear/py.typed" not in names:
            sys.exit(f"wheel check failed: {os.path.basename(wheels[0])} lacks the compiled "
                     f"kernel or py.typed (kernel: {kernels})")
        print(f"wheel check: {os.path.basename(wheels[0])} holds {kernels[0]}", flush=True)
        target = os.path.join(scratch, "run-venv")
        python = venv(target)
        # No compiler to be found, and no source distribution to build with one.
        bare = dict(os.environ, PATH=os.path.join(target, "bin"), CC="false", CXX="false")
        bare.pop("PYTHONPATH", None)
        run("install the wheel", [python, "-m", "pip", "install", "-q", "--only-binary=:all:",
                                  wheels[0]], env=bare)
        os.makedirs(work)
        run("import and sweep", [python, "-c", SMOKE], cwd=work, env=bare)
    finally:
        if keep:
            print(f"wheel check: kept {scratch}")
        else:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main(keep="--keep" in sys.argv[1:])
