"""The circulant threshold (Fourier reduction, `_spectral/circulant.py`) against independent
truths: the directed-cycle closed form `N / (N - 1 + q)`, brute-force enumeration of the
`2^E` subgraphs, the dense `N^2 x N^2` operator, the generalized-eigenvalue method, and
finite differences of the gradient; the detection rule and the memory rule."""

from __future__ import annotations

import numpy as np
import pytest
from test_spectral import bf_rho_iid

import jaxcons as jc
from jaxcons._spectral import circulant as circ_mod
from jaxcons._spectral.operators import host_params, make_core


def _circulant_graph(n, offsets, weights):
    edges = [((i - d) % n, i) for d in offsets for i in range(n)]
    w = [a for a in weights for _ in range(n)]
    return jc.Graph(n, np.array(edges), weights=np.array(w))


def _per_offset(values, n):
    return np.repeat(np.asarray(values, np.float64), n)


def _circ(model):
    core = make_core(host_params(model))
    c = core.circulant()
    assert c is not None
    return core, c


@pytest.mark.parametrize("n", [3, 4, 7, 12])
@pytest.mark.parametrize("q", [0.35, 0.8])
def test_directed_cycle_closed_form_and_dense_rho(n, q):
    m = jc.IIDModel(jc.cycle(n), q)
    r = jc.tau_dagger(m)
    assert r.method == "circulant" and r.radius_method == "secular" and r.iterations == 0
    assert abs(r.tau - n / (n - 1 + q)) <= 4e-16 * r.tau
    lo, hi = r.bracket
    assert lo < r.tau < hi and r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    core, c = _circ(m)
    for t in (0.3 * r.tau, lo, hi, 1.2 * r.tau):  # rho itself, against the dense eigenvalues
        dense = np.max(np.abs(np.linalg.eigvals(core.dense(t))))
        assert abs(c.rho(t) - dense) <= 1e-12
    ge = jc.tau_dagger(m, method="geneig")
    assert ge.bracket[0] <= r.tau <= ge.bracket[1]


# (n, offsets, q per offset, weight per offset): a bidirectional cycle, offsets that are not
# symmetric, two non-unit offsets generating Z_8, the complete graph K_5
CASES = [
    (6, (1, 5), (0.55, 0.3), (1.0, 1.7)),
    (7, (1, 3), (0.4, 0.85), (0.6, 1.3)),
    (8, (2, 3), (0.7, 0.25), (1.2, 0.9)),
    (5, (1, 2, 3, 4), (0.5, 0.6, 0.7, 0.8), (1.0, 0.8, 1.1, 0.7)),
]


@pytest.mark.parametrize("case", CASES, ids=[str(c[1]) for c in CASES])
def test_circulant_networks_against_dense_and_geneig(case):
    n, offsets, q, w = case
    g = _circulant_graph(n, offsets, w)
    m = jc.IIDModel(g, _per_offset(q, n))
    r = jc.tau_dagger(m)
    assert r.method == "circulant"
    ge = jc.tau_dagger(m, method="geneig", tol=1e-12)
    assert abs(r.tau - ge.tau) <= 1e-11 * ge.tau
    core, c = _circ(m)
    for t in (0.2 * r.tau, 0.9 * r.tau, r.bracket[0], r.bracket[1], 1.1 * r.tau):
        dense = np.max(np.abs(np.linalg.eigvals(core.dense(t))))
        assert abs(c.rho(t) - dense) <= 1e-12
    # the Perron pair: T V = V, T* U = U at the threshold, both positive semidefinite
    U, V = c.vectors(r.tau)
    assert np.linalg.norm(core.apply(V, r.tau) - V) <= 1e-12
    assert np.linalg.norm(core.adjoint(U, r.tau) - U) <= 1e-12
    for X in (U, V):
        assert np.linalg.eigvalsh(X).min() >= -1e-12


def test_against_brute_force_enumeration():
    # 2^10 subgraphs of a two-offset circulant on 5 nodes, and the directed 3-cycle
    for g, q in (
        (_circulant_graph(5, (1, 2), (1.0, 1.4)), _per_offset((0.45, 0.7), 5)),
        (jc.cycle(3), np.full(3, 0.6)),
    ):
        t = jc.tau_dagger(jc.IIDModel(g, q)).tau
        assert bf_rho_iid(g, q, t * (1 - 1e-7)) < 1 < bf_rho_iid(g, q, t * (1 + 1e-7))


def test_mean_part_bound_when_the_edges_are_sure():
    # q = 1: no edge variance, W is deterministic and tau_dagger = 1 on a directed cycle (the
    # eigenvalues 1 - tau (1 - w^k) leave the unit disc there), as the brute force says
    g = jc.cycle(4)
    r = jc.tau_dagger(jc.IIDModel(g, 1.0))
    assert r.method == "circulant" and "mean part" in r.note
    assert abs(r.tau - 1.0) <= 4e-16
    assert bf_rho_iid(g, 1.0, r.tau * (1 - 1e-7)) < 1 < bf_rho_iid(g, 1.0, r.tau * (1 + 1e-7))


@pytest.mark.parametrize("q", [1e-10, 1e-300])
def test_edge_probabilities_near_zero(q):
    # rho - 1 is far below float64 rounding; its sign comes from the secular equation itself
    r = jc.tau_dagger(jc.IIDModel(jc.cycle(5), q))
    assert abs(r.tau - 5 / (4 + q)) <= 4e-16 * r.tau and "below float64 rounding" in r.note


def test_gradient_matches_closed_form_and_geneig():
    # d/dq N / (N - 1 + q) = -N / (N - 1 + q)^2, and the per-edge split of geneig's gradient
    n, q = 6, 0.6
    g = jc.threshold_gradient(jc.IIDModel(jc.cycle(n), q))
    assert abs(g.d_q.sum() + n / (n - 1 + q) ** 2) <= 1e-12
    assert abs(g.d_weights.sum() + g.tau) <= 1e-12  # tau(c a) = tau(a) / c
    n, offsets, qo, w = CASES[1]
    m = jc.IIDModel(_circulant_graph(n, offsets, w), _per_offset(qo, n))
    gc = jc.threshold_gradient(m)
    gg = jc.threshold_gradient(m, method="geneig")
    np.testing.assert_allclose(gc.d_q, gg.d_q, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(gc.d_weights, gg.d_weights, rtol=1e-7, atol=1e-10)


def test_detection_rule():
    n = 6
    cyc = jc.cycle(n)
    src, dst = np.asarray(cyc.src), np.asarray(cyc.dst)
    ones, q = np.ones(n), np.full(n, 0.5)
    found = circ_mod.circulant_offsets(n, src, dst, ones, q)
    assert found is not None and list(found[0]) == [1]
    # the edge order does not matter
    perm = np.random.default_rng(0).permutation(n)
    assert circ_mod.circulant_offsets(n, src[perm], dst[perm], ones, q) is not None
    # one edge's q, one weight, a missing edge, a relabelled node: not circulant
    q2 = q.copy()
    q2[2] = 0.6
    w2 = ones.copy()
    w2[0] = 2.0
    assert circ_mod.circulant_offsets(n, src, dst, ones, q2) is None
    assert circ_mod.circulant_offsets(n, src, dst, w2, q) is None
    assert circ_mod.circulant_offsets(n, src[1:], dst[1:], ones[1:], q[1:]) is None
    relabel = np.array([1, 0, 2, 3, 4, 5])
    assert circ_mod.circulant_offsets(n, relabel[src], relabel[dst], ones, q) is None
    # auto falls back to the general methods there; method='circulant' refuses
    m = jc.IIDModel(cyc, q2)
    r = jc.tau_dagger(m)
    assert r.method == "geneig"
    with pytest.raises(jc.InputError, match="circulant network"):
        jc.tau_dagger(m, method="circulant")
    with pytest.raises(jc.InputError, match="circulant network"):
        jc.tau_dagger(jc.MarkovModel(cyc, 0.4, 0.6), method="circulant")


def test_memory_rule_reads_the_method():
    # the reduction holds a few N-vectors: a long cycle passes a cap that N x N states do not
    m = jc.IIDModel(jc.cycle(20_000), 0.5)
    r = jc.tau_dagger(m, max_bytes=1 << 26)
    assert r.method == "circulant" and abs(r.tau - 20_000 / 19_999.5) <= 4e-16 * r.tau
    with pytest.raises(jc.ProblemTooLargeError, match="GiB"):
        jc.tau_dagger(m, method="geneig", max_bytes=1 << 26)
