"""The tests' pytree comparisons compare structure, not just leaves."""

import jax.numpy as jnp
import pytest

from tree_checks import assert_trees_close, assert_trees_equal, trees_equal


def test_equal_leaves_in_another_structure_are_not_equal():
    a = {"x": jnp.zeros(2), "y": jnp.ones(2)}
    assert trees_equal(a, {"x": jnp.zeros(2), "y": jnp.ones(2)})
    assert not trees_equal(a, (jnp.zeros(2), jnp.ones(2)))  # same leaves, a tuple
    assert not trees_equal(a, {"x": jnp.zeros(2), "z": jnp.ones(2)})  # another key
    assert not trees_equal(a, {"x": jnp.zeros(2), "y": jnp.ones(2, jnp.int32)})  # another dtype
    with pytest.raises(AssertionError):
        assert_trees_equal(a, {"x": jnp.zeros(2), "y": jnp.ones(3)})
    assert_trees_close(a, {"x": jnp.zeros(2), "y": jnp.ones(2) + 1e-9})
    with pytest.raises(AssertionError):
        assert_trees_close(a, {"x": jnp.zeros(2), "y": jnp.ones(2) + 1e-3})
