"""optax design of reliabilities and weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons._design import capped_simplex


@pytest.mark.float64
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


def _grid_best(g, budget, step):
    """Brute force: the best tau_dagger over a grid of (q_0, q_1), q_2 = budget - q_0 - q_1."""
    best, arg = -np.inf, None
    for a in np.arange(step, 1.0, step):
        for b in np.arange(step, 1.0, step):
            c = budget - a - b
            if 0.0 < c < 1.0:
                t = jc.tau_dagger(jc.IIDModel(g, [a, b, c]), verify=False).tau
                if t > best:
                    best, arg = t, (a, b, c)
    return best, np.array(arg)


def _kkt_gap(q, d_q, tol=0.01):
    """First-order optimality of max tau(q) s.t. sum q = B, 0 <= q <= 1 (the sigmoid parametrisation
    reaches a bound only in the limit: within `tol` counts as on it): one multiplier mu with
    d_q = mu on interior edges, d_q >= mu at q = 1, d_q <= mu at q = 0. Returns the violation."""
    inner = (q > tol) & (q < 1 - tol)
    mu = float(np.mean(d_q[inner])) if inner.any() else float(np.median(d_q))
    gap = np.abs(d_q[inner] - mu).tolist()
    gap += (
        np.maximum(mu - d_q[q >= 1 - tol], 0).tolist() + np.maximum(d_q[q <= tol] - mu, 0).tolist()
    )
    return max(gap) / max(abs(mu), 1.0)


def _fd_grad(g, q, h=1e-6):
    """`d tau_dagger / d q_e` by central differences of the host threshold."""

    def tau(x):
        return jc.tau_dagger(jc.IIDModel(g, x), tol=1e-13, scan=0).tau

    return np.array([(tau(q + h * e) - tau(q - h * e)) / (2 * h) for e in np.eye(len(q))])


def test_design_reliabilities_against_brute_force_and_kkt():
    # three nodes, root 0, edges 0->1, 0->2, 1->2; budget 1.5. The uniform start is a saddle:
    # 0->2 and 1->2 keep equal gradients there and the ascent stops at a stationary point (KKT
    # holds) well below the best allocation, which the random starts find (one of the two
    # edges into node 2 nearly off).
    g = jc.Graph(3, [(0, 1), (0, 2), (1, 2)])
    B = 1.5
    grid, _ = _grid_best(g, B, 0.05)
    plain = jc.design_reliabilities(jc.IIDModel(g, 0.5), B, steps=60, learning_rate=0.1)
    assert abs(plain.values.sum() - B) < 1e-9 and np.all((plain.values > 0) & (plain.values < 1))
    assert abs(plain.tau_dagger - jc.tau_dagger(jc.IIDModel(g, plain.values)).tau) < 1e-10
    # the gradient by central differences of the host threshold (no derivative to compile)
    d_q = _fd_grad(g, plain.values)
    assert _kkt_gap(plain.values, d_q) < 0.05  # a stationary point
    assert plain.tau_dagger < grid - 0.1  # ... but not the best: the saddle
    multi = jc.design_reliabilities(
        jc.IIDModel(g, 0.5), B, steps=60, learning_rate=0.1, starts=3, seed=0
    )
    assert multi.starts == 3 and abs(multi.values.sum() - B) < 1e-9
    assert abs(multi.tau_dagger - jc.tau_dagger(jc.IIDModel(g, multi.values)).tau) < 1e-10
    assert multi.tau_dagger >= grid - 1e-6  # at least as good as the brute-force grid
    assert abs(multi.tau_dagger_uniform - jc.tau_dagger(jc.IIDModel(g, B / 3)).tau) < 1e-10


def test_design_weights_against_brute_force():
    # paper4 with q = 0.5 and total weight 4: a grid over the weights of the three edges into
    # nodes 1 and 2, the fourth by the budget; the design must match the grid's best
    g = jc.paper4()
    r = jc.design_weights(jc.IIDModel(g, 0.5), steps=40, learning_rate=0.1)
    assert abs(r.values.sum() - 4.0) < 1e-9 and np.all(r.values > 0)
    assert abs(r.tau_dagger - jc.tau_dagger(jc.IIDModel(g.with_weights(r.values), 0.5)).tau) < 1e-10
    best = -np.inf
    for a in np.arange(0.25, 2.0, 0.25):
        for b in np.arange(0.25, 2.0, 0.25):
            for c in np.arange(0.25, 2.0, 0.25):
                w = np.array([a, b, c, 4.0 - a - b - c])
                if w[3] > 0:
                    m = jc.IIDModel(g.with_weights(w), 0.5)
                    best = max(best, jc.tau_dagger(m, verify=False).tau)
    assert r.tau_dagger >= best - 1e-6


def test_design_bad_budget():
    with pytest.raises(jc.InputError, match="budget"):
        jc.design_reliabilities(jc.IIDModel(jc.paper4(), 0.5), 4.0)
