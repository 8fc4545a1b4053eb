"""What a model's import loads: the meso model imports without jax-md (the DEM's
engine) or the DEM, and its state is still a frozen pytree of its fields."""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from jshear import meso


def test_the_meso_model_imports_without_jax_md_or_the_dem():
    code = ("import sys, jshear.meso\n"
            "print([m for m in ('jax_md', 'jshear.dem') if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_meso_state_is_a_frozen_pytree_of_its_fields():
    state = meso.MesoState(mu=jnp.zeros(4), key=jnp.zeros(2, jnp.uint32),
                           step=jnp.uint32(3))
    leaves, treedef = jax.tree_util.tree_flatten(state)
    assert len(leaves) == 3 and leaves[2] == 3
    back = jax.tree_util.tree_unflatten(treedef, [leaf + 1 for leaf in leaves])
    assert isinstance(back, meso.MesoState) and int(back.step) == 4
    assert jax.vmap(lambda s: s.mu.sum())(
        jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), state)).shape == (2,)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.step = 0
