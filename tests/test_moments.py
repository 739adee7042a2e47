"""Exact second moments against brute-force enumeration over all edge sequences."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs

import jaxcons as jc


def bf_moments_iid(g, q, steps_sizes, x0):
    """E[d d'](k) by enumerating every sequence of subgraphs (prob prod_k P(s_k))."""
    Le = edge_laplacians_np(g)
    modes = subgraphs(g.num_edges).astype(float)
    probs = np.prod(np.where(modes > 0, q, 1 - q), axis=1)
    n = g.n
    J = np.eye(n) - 1 / n
    out = [np.outer(J @ x0, J @ x0)]
    for k in range(1, len(steps_sizes) + 1):
        acc = np.zeros((n, n))
        for seq in itertools.product(range(len(modes)), repeat=k):
            x, pr = x0.copy(), 1.0
            for t, m in enumerate(seq):
                x = (np.eye(n) - steps_sizes[t] * np.tensordot(modes[m], Le, 1)) @ x
                pr *= probs[m]
            d = J @ x
            acc += pr * np.outer(d, d)
        out.append(acc)
    return np.array(out)


def bf_moments_markov(g, p, q, init, steps_sizes, x0):
    Le = edge_laplacians_np(g)
    modes = subgraphs(g.num_edges)
    E, n = g.num_edges, g.n
    p0 = np.prod(np.where(modes, init, 1 - init), axis=1)
    P = np.ones((len(modes), len(modes)))
    for a, b in itertools.product(range(len(modes)), repeat=2):
        for e in range(E):
            Pe = [[1 - q[e], q[e]], [p[e], 1 - p[e]]]
            P[a, b] *= Pe[int(modes[a][e])][int(modes[b][e])]
    J = np.eye(n) - 1 / n
    out = [np.outer(J @ x0, J @ x0)]
    for k in range(1, len(steps_sizes) + 1):
        acc = np.zeros((n, n))
        for seq in itertools.product(range(len(modes)), repeat=k):
            pr = p0[seq[0]]
            for a, b in zip(seq[:-1], seq[1:], strict=False):
                pr *= P[a, b]
            x = x0.copy()
            for t, m in enumerate(seq):
                x = (np.eye(n) - steps_sizes[t] * np.tensordot(modes[m].astype(float), Le, 1)) @ x
            d = J @ x
            acc += pr * np.outer(d, d)
        out.append(acc)
    return np.array(out)


X0 = np.array([5.0, 2.0, 1.0, 1.0])


@pytest.mark.parametrize("sched", [jc.Schedule(1.0), jc.Schedule([0.6, 1.3], "exp")])
def test_iid_moments_equal_enumeration(sched):
    g = jc.paper4().with_weights([1.0, 0.8, 1.2, 1.0])
    q = np.array([0.5, 0.3, 0.7, 0.6])
    m = jc.exact_second_moments(jc.IIDModel(g, q), sched, X0, 3)
    # the step sizes from the schedule's definition, in float64 (not the library's own)
    taus = np.resize(np.asarray(sched.taus, np.float64), 3)
    ref = bf_moments_iid(g, q, -np.expm1(-taus) if sched.variant == "exp" else taus, X0)
    np.testing.assert_allclose(m.dd, ref, atol=1e-12)
    np.testing.assert_allclose(m.d2, np.trace(ref, axis1=1, axis2=2), atol=1e-12)
    np.testing.assert_allclose(m.X2_lo * 4, m.d2)
    np.testing.assert_allclose(m.X2_hi, 2 * m.d2)


@pytest.mark.parametrize("init", ["stationary", "on", [0.2, 0.9, 0.5, 0.0]])
def test_markov_moments_equal_enumeration(init):
    g = jc.paper4()
    p, q = np.array([0.6, 0.4, 0.5, 0.3]), np.array([0.9, 0.7, 0.2, 0.5])
    model = jc.MarkovModel(g, p, q, init=init)
    steps = [0.9, 1.1, 0.7]
    m = jc.exact_second_moments(model, jc.Schedule(steps), X0, 3)
    ref = bf_moments_markov(g, p, q, np.asarray(model.initial_on_prob()), steps, X0)
    np.testing.assert_allclose(m.dd, ref, atol=1e-12)


def test_memoryless_markov_moments_equal_iid_and_decay_below_threshold():
    g = jc.paper4()
    q = np.array([0.5, 0.3, 0.7, 0.6])
    a = jc.exact_second_moments(jc.MarkovModel(g, 1 - q, q), 0.8, X0, 30, return_matrices=False)
    b = jc.exact_second_moments(jc.IIDModel(g, q), 0.8, X0, 30)
    np.testing.assert_allclose(a.d2, b.d2, rtol=1e-12)
    assert a.dd is None
    # the decay rate of E||d||^2 is rho(T): log-ratio over many steps approaches log rho
    m = jc.IIDModel(jc.paper4(), 0.5)
    rho = jc.spectral_radius(m, 1.0).rho
    d2 = jc.exact_second_moments(m, 1.0, X0, 400, return_matrices=False).d2
    assert abs((d2[400] / d2[300]) ** (1 / 100) - rho) < 1e-6


def test_exact_columns():
    m = jc.IIDModel(jc.paper4(), 0.5)
    cols = jc.exact_columns(m, 1.0, X0, 5)
    assert set(cols) == {"exact_d2", "exact_X2_lo", "exact_X2_hi"} and cols["exact_d2"].shape == (
        6,
    )
    np.testing.assert_allclose(cols["exact_X2_hi"], 2 * cols["exact_d2"])
    assert jc.exact_columns(m, 1.0, None, 5) is None  # random / unknown initial state
    assert (
        jc.exact_columns(jc.MarkovModel(jc.complete(5), 0.5, 0.5), 1.0, np.arange(5.0), 5) is None
    )
    with pytest.raises(jc.InputError, match=r"x0 must have shape \(4,\)"):
        jc.exact_second_moments(m, 1.0, [1.0, 2.0], 3)
    with pytest.raises(jc.InputError, match="steps"):
        jc.exact_second_moments(m, 1.0, X0, -1)


def test_overflow_gives_inf_not_nan():
    # tau = 1e30: E||d(k)||^2 grows like tau^(2k) and overflows float64 at k = 6 on paper4;
    # from there on the value is inf (a sum of nonnegative terms), never nan
    x0 = np.array([5.0, 2.0, 1.0, 1.0])
    c = jc.exact_columns(jc.IIDModel(jc.paper4(), 0.5), 1e30, x0, 8)
    d2 = c["exact_d2"]
    assert not np.any(np.isnan(d2)) and np.all(d2[1:6] > d2[:5])
    assert np.isfinite(d2[5]) and np.all(np.isinf(d2[6:]))
    m = jc.exact_second_moments(jc.MarkovModel(jc.paper4(), 0.5, 0.5), 1e30, x0, 8)
    assert not np.any(np.isnan(m.d2)) and np.isinf(m.d2[-1]) and np.all(np.isinf(m.X2_hi[6:]))
