"""optax design of reliabilities and weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons._design import capped_simplex


def test_capped_simplex_constraint_and_derivative():
    z = jnp.array([0.3, -1.2, 2.0, 0.1])
    q = capped_simplex(z, 2.5)
    assert abs(float(q.sum()) - 2.5) < 1e-12 and bool(jnp.all((q > 0) & (q < 1)))
    np.testing.assert_allclose(capped_simplex(jnp.zeros(4), 2.5), 0.625, rtol=1e-12)
    v = jnp.array([1.0, -0.5, 0.2, 0.7])
    _, jv = jax.jvp(lambda z: capped_simplex(z, 2.5), (z,), (v,))
    h = 1e-6
    fd = (capped_simplex(z + h * v, 2.5) - capped_simplex(z - h * v, 2.5)) / (2 * h)
    np.testing.assert_allclose(jv, fd, rtol=1e-6, atol=1e-9)
    assert abs(float(jv.sum())) < 1e-12  # the budget is kept to first order


def test_design_reliabilities_improves_on_uniform():
    g = jc.paper4()
    r = jc.design_reliabilities(jc.IIDModel(g, 0.5), 2.0, steps=25, learning_rate=0.1)
    assert abs(r.values.sum() - 2.0) < 1e-9 and np.all((r.values > 0) & (r.values < 1))
    # the reported thresholds are those of the allocations, checked independently
    assert abs(r.tau_dagger_uniform - jc.tau_dagger(jc.IIDModel(g, 0.5)).tau) < 1e-10
    assert abs(r.tau_dagger - jc.tau_dagger(jc.IIDModel(g, r.values)).tau) < 1e-10
    assert r.gain > 0.05 and r.relative_gain == pytest.approx(r.gain / r.tau_dagger_uniform)


def test_design_weights_improves_on_uniform():
    g = jc.paper4()
    r = jc.design_weights(jc.IIDModel(g, 0.5), steps=20, learning_rate=0.1)
    assert abs(r.values.sum() - 4.0) < 1e-9 and np.all(r.values > 0)
    assert abs(r.tau_dagger - jc.tau_dagger(jc.IIDModel(g.with_weights(r.values), 0.5)).tau) < 1e-10
    assert r.gain > 0.05


def test_design_bad_budget():
    with pytest.raises(jc.InputError, match="budget"):
        jc.design_reliabilities(jc.IIDModel(jc.paper4(), 0.5), 4.0)
