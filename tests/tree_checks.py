"""Pytree comparisons for tests: the structure (node types, keys) first, then every leaf's
dtype, shape and values, so two trees with equal leaves in a different shape never pass."""

from __future__ import annotations

import jax
import numpy as np


def _pairs(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b), f"{jax.tree.structure(a)} != {jax.tree.structure(b)}"
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    for path, x, y in zip(paths, jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape, (path, x.dtype, x.shape, y.dtype, y.shape)
        yield path, x, y


def assert_trees_equal(a, b) -> None:
    for path, x, y in _pairs(a, b):
        assert np.array_equal(x, y, equal_nan=True), path


def trees_equal(a, b) -> bool:
    try:
        assert_trees_equal(a, b)
    except AssertionError:
        return False
    return True


def assert_trees_close(a, b, rtol: float = 1e-6, atol: float = 0.0) -> None:
    for path, x, y in _pairs(a, b):
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=path)
        else:
            assert np.array_equal(x, y), path
