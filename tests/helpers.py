"""Helpers shared by the test modules (imported as `helpers`; conftest puts tests/ on the
path)."""

from __future__ import annotations

import ast
import pathlib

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


def import_graph(root: pathlib.Path, under: pathlib.Path | None = None) -> dict:
    """{module: set of the modules it imports}, for the `.py` files under `under`
    (default: `root`), named as imported from `root` (a folder on sys.path), read from
    the source: imports at any depth, function-local ones included. Imports of modules
    outside those files are left out."""
    files = {}
    for path in (under or root).rglob("*.py"):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        files[".".join(parts)] = path
    graph = {}
    for name, path in files.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in files and t != name}
        # `from pkg.x import y` names module pkg.x, not the package above it.
        graph[name] = {e for e in edges if not any(o.startswith(e + ".") for o in edges)
                       or not name.startswith(e)}
    return graph


def find_cycle(graph: dict):
    """A cycle of the graph as a list of modules (its first one again at the end), or
    None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None
    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None
