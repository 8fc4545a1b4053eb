"""benchmarks/RESULTS.md: every section a benchmark writes has its markers there, so that
a rerun replaces the section between them (`benchmarks/meso.py`'s `write_section`, which
appends a section whose markers it does not find)."""

import importlib.util
import pathlib
import re

import pytest

BENCHMARKS = pathlib.Path(__file__).parent.parent / "benchmarks"
RESULTS = BENCHMARKS / "RESULTS.md"


def _module(name):
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dem_kernel():
    return _module("dem_kernel")


@pytest.fixture(scope="module")
def write_section():
    return _module("meso").write_section


def _sections_written(dem_kernel) -> set:
    """The sections the benchmarks write: their literal start markers, and dem_kernel.py's
    (made from its SECTION)."""
    names = {m for path in BENCHMARKS.glob("*.py")
             for m in re.findall(r"<!-- ([\w-]+):start -->", path.read_text())}
    return names | {dem_kernel.SECTION}


def test_every_benchmark_section_has_its_markers(dem_kernel):
    text = RESULTS.read_text()
    names = _sections_written(dem_kernel)
    assert {"meso", "dem-goal", "workers"} <= names
    for name in sorted(names):
        start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
        assert text.count(start) == 1 and text.count(end) == 1, name
        assert text.index(start) < text.index(end), name


def _results(us: float) -> list:
    agreement = {k: dict(rel=1e-13, bitwise=0.5) for k in ("force", "torque", "xi")}
    return [dict(n=800, dtype=dtype, members=m, pairs=2176, agreement=agreement,
                 us={"contact step, JAX": us * m, "contact step, kernel": us / 2 * m})
            for dtype in ("float64", "float32") for m in (1, 8)]


def test_dem_kernel_rerun_replaces_its_section(tmp_path, dem_kernel, write_section):
    """Written twice into a copy of RESULTS.md, dem_kernel.py's section replaces the one
    between its markers each time: one section, the latest run's, and the rest of the
    file as it was."""
    path = tmp_path / "RESULTS.md"
    original = RESULTS.read_text()
    path.write_text(original)
    start, end = f"<!-- {dem_kernel.SECTION}:start -->", f"<!-- {dem_kernel.SECTION}:end -->"
    before, after = original[:original.index(start)], original[original.index(end) + len(end):]
    for us in (47.5, 31.25):
        lines = dem_kernel.section(_results(us), "a test machine", 1.0, 2.0, 2)
        assert lines[0] == start and lines[-1] == end
        write_section(str(path), dem_kernel.SECTION, "\n".join(lines))
        text = path.read_text()
        assert text == before + "\n".join(lines) + after
        assert text.count(start) == 1 and text.count(end) == 1
        assert f"| 800 | float64 | 1 | {us:.1f} | {us / 2:.1f} |" in text
    assert "| 800 | float64 | 1 | 47.5 |" not in text  # the first run's table is gone
