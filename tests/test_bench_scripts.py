"""The benchmark scripts that the CI can't run at their size: `benchmarks/gpu.py` (the GPU
check) runs here at a tiny size on the CPU, so that it can't rot before a GPU is at hand;
`benchmarks/dem_sweep.py`'s LAMMPS input (measure (b) of the DEM speed goal) records
through native computes and fix outputs only, sampled at a divisor of the window."""

import importlib.util
import pathlib
import sys

import pytest

from jshear import _x64

BENCHMARKS = pathlib.Path(__file__).parent.parent / "benchmarks"


def _module(name):
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec = importlib.util.spec_from_file_location(f"benchmarks_{name}",
                                                      BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCHMARKS))


@pytest.mark.heavy
def test_gpu_check_runs_small():
    """Both dtypes run, their status is clear, and the pure-JAX path agrees with the
    CPU's (the compiled kernel where built) after a record's steps: to rounding in
    float64, to float32's resolution in float32."""
    gpu = _module("gpu")
    with _x64.scope():
        results = gpu.main(["--small"])
    assert [r["dtype"] for r in results] == ["float32", "float64"]
    for r in results:
        assert r["rate"] > 0 and r["status"] == 0
        assert r["agreement_steps"] >= 50
    f32, f64 = results
    assert f64["max_dpos"] < 1e-10 and f64["max_dwall_rel"] < 1e-9
    assert f32["max_dpos"] < 1e-3 and f32["max_dwall_rel"] < 0.05


@pytest.mark.parametrize("n_sub, every", [(247, 19), (250, 25), (20, 20), (13, 13)])
def test_lammps_sampling_divides_the_window(n_sub, every):
    dem_sweep = _module("dem_sweep")
    assert dem_sweep.every_of(n_sub) == every
    assert n_sub % every == 0


def test_lammps_input_records_through_native_computes():
    """The LAMMPS side of measure (b): the top wall by aveforce + setforce + nve, every
    recorded quantity a native compute or fix output (no per-atom variable), sampled
    every `every` steps into window means."""
    from jshear.dem import DemParams
    from jshear.lammps.packing import Packing
    dem_sweep = _module("dem_sweep")
    packing = Packing(state=None, params=DemParams(n_grains=200, lx=10.0), seed=0)
    lines = dem_sweep.lammps_script(packing, 1.0, 0.3, 19, 247)
    text = "\n".join(lines)
    assert "fix top_load top aveforce NULL" in text and "fix top_x top setforce 0.0" in text
    assert "fix top_nve top nve" in text
    assert not [x for x in lines if x.startswith("variable") and " atom " in x]
    assert "fix series0 all ave/time 19 13 247" in text
    assert "fix profile bulk ave/chunk 19 13 247 layers vx" in text
    for compute in ("reduce sum fx fy", "bulk ke", "erotate/sphere", "reduce min y"):
        assert compute in text
