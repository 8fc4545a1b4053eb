import os
import sys

import numpy as np
import pytest

import jshear  # noqa: F401  (turns on jax x64 so float64 cases run)

sys.path.insert(0, os.path.dirname(__file__))

DTYPES = [np.float32, np.float64]
# Per-dtype tolerance for quantities computed in the simulation's dtype.
TOL = {np.dtype(np.float32): 1e-6, np.dtype(np.float64): 1e-12}


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return np.dtype(request.param)
