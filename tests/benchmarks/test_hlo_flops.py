"""`benchmarks/hlo_flops.py`: the floor of the step profile counts each matmul once per
trip of every loop around it, which XLA's own cost analysis does not."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp

_spec = importlib.util.spec_from_file_location(
    "hlo_flops", Path(__file__).resolve().parents[2] / "benchmarks" / "hlo_flops.py")
hlo_flops = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(hlo_flops)


def _flops(fn, *args) -> float:
    return hlo_flops.loop_weighted_dot_flops(jax.jit(fn).lower(*args).compile().as_text())


def test_a_matmul_is_two_m_n_k():
    a, b = jnp.ones((4, 8)), jnp.ones((8, 16))
    assert _flops(lambda a, b: a @ b, a, b) == 2 * 4 * 8 * 16


def test_nested_loops_weigh_the_body_by_every_trip_count():
    h0, w = jnp.ones((4, 8)), jnp.ones((8, 8))

    def inner(h, w):
        return jax.lax.scan(lambda h, _: (jnp.tanh(h @ w), None), h, None, length=7)[0]

    def outer(h, w):
        return jax.lax.scan(lambda h, _: (inner(h, w), None), h, None, length=3)[0]

    one = 2 * 4 * 8 * 8
    assert _flops(inner, h0, w) == 7 * one
    assert _flops(outer, h0, w) == 3 * 7 * one
