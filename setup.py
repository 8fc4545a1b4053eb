"""Builds the compiled DEM step (csrc/dem_contact.cc, dem_rebuild.cc, dem_steps.cc) into the
package as jshear/dem/_contact_kernel*.so: a plain shared object holding three XLA FFI
handlers (JshearDemContact, the contact step; JshearDemRebuild, the neighbour-list
rebuild; JshearDemSteps, the steps between two rebuilds), which `jshear.dem.kernel`,
`compiled_rebuild` and `compiled_steps` load with ctypes and register with XLA (no Python
module in it). The FFI headers come from the jaxlib of the build environment
(pyproject.toml's [build-system]; which jaxlib ships which FFI API: docs/getting-started.md,
"The compiled kernel and jaxlib's FFI API versions"); `pip install -e .
--no-build-isolation` builds against the installed one. The object records what it was
built against (the FFI API version of the headers, this jaxlib's version as
JSHEAR_JAXLIB_VERSION, and the hash of csrc/'s sources as JSHEAR_SOURCE_HASH,
`jshear._sources`), and `jshear.dem.kernel` refuses, with its fallback warning, an object
whose FFI API the running jaxlib can't serve, or, in a source checkout, one built from
other sources than csrc/ holds (a failed rebuild leaves the old object in place).

The extension is optional: where it does not compile, the install goes on without it and
jshear runs the pure-JAX contact step (`jshear.dem.kernel.unavailable_reason()` says why).

Environment:
  JSHEAR_MARCH_NATIVE=1   compile for this machine's CPU (-march=native). Off by default
                          (the build must run on any x86-64): the law pass is compiled
                          for AVX-512, AVX2 and baseline x86-64 anyway and picked at load
                          time (GCC target_clones; measured: docs/performance-work.md).
"""

import importlib.util
import os

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class BuildKernel(build_ext):
    def build_extensions(self):
        import jax.ffi
        import jaxlib.version
        # -fopenmp-simd: the law's loop is vectorised (`#pragma omp simd`, no OpenMP
        # runtime); -fno-math-errno, -fno-trapping-math: sqrt inline and the law's
        # selects if-converted; none of them changes a value (unlike -ffast-math, which
        # must never be used here). -ffp-contract=off: no FMA, the same bits on every CPU.
        # The XLA headers are included as system headers (-isystem): their own warnings
        # (exhaustive enum switches with no return after them, api.h and ffi.h) are
        # XLA's, while every warning of csrc/ shows, and a missing return is an error.
        flags = ["-std=c++17", "-O3", "-fopenmp-simd", "-fno-math-errno",
                 "-fno-trapping-math", "-ffp-contract=off", "-Wall", "-Wextra",
                 "-Werror=return-type", "-isystem", jax.ffi.include_dir()]
        if os.environ.get("JSHEAR_MARCH_NATIVE") == "1":
            flags.append("-march=native")
        jaxlib_version = jaxlib.version.__version__
        here = os.path.dirname(os.path.abspath(__file__))
        spec = importlib.util.spec_from_file_location(
            "jshear_sources", os.path.join(here, "jshear", "_sources.py"))
        sources = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sources)
        source_hash = sources.source_hash(os.path.join(here, "csrc"))
        for ext in self.extensions:
            ext.define_macros.append(("JSHEAR_JAXLIB_VERSION", f'"{jaxlib_version}"'))
            ext.define_macros.append(("JSHEAR_SOURCE_HASH", f'"{source_hash}"'))
            ext.extra_compile_args = flags
        super().build_extensions()

    def get_export_symbols(self, ext):
        return []  # an FFI handler (exported by XLA_FFI_DEFINE_HANDLER_SYMBOL), no PyInit


setup(
    ext_modules=[Extension("jshear.dem._contact_kernel", ["csrc/dem_contact.cc", "csrc/dem_rebuild.cc", "csrc/dem_steps.cc"],
                           depends=["csrc/dem_contact_core.h", "csrc/dem_near.h", "csrc/ffi_batch.h", "csrc/periodic.h",
                                    "csrc/round_even.h"],
                           language="c++", optional=True)],
    cmdclass={"build_ext": BuildKernel},
)
