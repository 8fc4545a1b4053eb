"""Helpers shared by the test modules (imported as `helpers`; conftest puts tests/ on the
path)."""

from __future__ import annotations

import numpy as np

# A small meso sweep of 2 x 5 members in four blocks: the parts, workers and merge tests'.
MESO = dict(delta=[0.05, 0.4], seeds=5, L=16, steps=400, burn_in=40, n_blocks=4,
            progress=False)


def assert_same_result(a, b) -> None:
    """Two finished Results hold the same sweep, bit for bit: the same records' block
    sums, the same series (avalanche sizes: the same arrays, one per parameter value),
    the same frames (and their times), seeds, sweep values and parameters."""
    assert a.complete and b.complete
    assert sorted(a.blocks) == sorted(b.blocks)
    for name in a.blocks:
        np.testing.assert_array_equal(a.blocks[name], b.blocks[name], err_msg=name)
    assert sorted(a.data) == sorted(b.data)
    for name in a.data:
        if name == "avalanche_sizes":  # a list of arrays, one per parameter value
            assert len(a.data[name]) == len(b.data[name])
            for x, y in zip(a.data[name], b.data[name]):
                np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            np.testing.assert_array_equal(a.data[name], b.data[name], err_msg=name)
    assert sorted(a.frames) == sorted(b.frames)
    for name in a.frames:
        np.testing.assert_array_equal(a.frames[name], b.frames[name], err_msg=f"frames/{name}")
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_array_equal(a.param_values, b.param_values)
    assert a.params == b.params
