"""The paper's certified almost-sure bounds against brute force written here, in the test."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs, zoo
from scipy.optimize import brentq

import jaxcons as jc


# ------------------------------------------------------------------------ brute-force helpers
def lam_min(L: np.ndarray, tau) -> np.ndarray:
    """lambda_min(tau L'JL - JL - L'J) by a dense eigensolver, for each tau of a 1-D grid."""
    n = L.shape[0]
    J = np.eye(n) - np.ones((n, n)) / n
    tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    M = tau[:, None, None] * (L.T @ J @ L) - (J @ L + L.T @ J)
    return np.linalg.eigvalsh((M + np.swapaxes(M, 1, 2)) / 2)[:, 0]


def scan_threshold(L: np.ndarray, grid: np.ndarray, tol: float = 1e-9) -> float:
    """The first grid point where lambda_min >= -tol (inf if none)."""
    ok = lam_min(L, grid) >= -tol
    return float(grid[np.argmax(ok)]) if ok.any() else math.inf


def event_probability_brute(g: jc.Graph, q: np.ndarray) -> np.ndarray:
    """P(D_e) per edge by summing subgraph probabilities: e on, other edges into i off, edges
    into j off."""
    pats = subgraphs(g.num_edges)
    prob = np.prod(np.where(pats, q, 1 - q), axis=1)
    out = []
    for e, (j, i) in enumerate(g.edges):
        ok = pats[:, e].copy()
        for f, (_, i2) in enumerate(g.edges):
            if f != e and i2 in (i, j):
                ok &= ~pats[:, f]
        out.append(prob[ok].sum())
    return np.array(out)


# --------------------------------------------------------------------------------- Lemma 1
@pytest.mark.parametrize("name", ["paper4", "cycle4", "complete3", "star4"])
def test_lemma1_and_indegree_are_the_row_stochastic_limits(name):
    g = zoo()[name]
    lem, ind = jc.tau_lemma1(g), jc.tau_indegree(g)
    assert lem.value == pytest.approx(1 / (g.n - 1), rel=1e-15)
    indeg = np.zeros(g.n)
    for _, i in g.edges:
        indeg[i] += 1
    assert ind.value == pytest.approx(1 / indeg.max(), rel=1e-15)
    assert ind.value >= lem.value
    assert lem.certifies == ind.certifies == "consensus below"
    # The meaning of the bound: below it every W = I - tau L_s is nonnegative (row stochastic),
    # above it some subgraph gives a negative entry.
    Ls = np.einsum("me,eab->mab", subgraphs(g.num_edges), edge_laplacians_np(g))
    eye = np.eye(g.n)
    assert (eye - ind.value * (1 - 1e-9) * Ls).min() >= 0
    assert (eye - ind.value * (1 + 1e-6) * Ls).min() < 0


def test_lemma1_weighted():
    g = jc.Graph(3, [(0, 1), (1, 2), (0, 2)], weights=[2.0, 1.0, 0.5])
    assert jc.tau_lemma1(g).value == pytest.approx(1 / (2 * 2.0))
    assert jc.tau_indegree(g).value == pytest.approx(1 / 2.0)


# ------------------------------------------------------------------------------- tau_sharp
def mode_order(num_edges: int) -> np.ndarray:
    """The 2^E subgraphs, row m with edge e iff bit e of m (written out, not by the library)."""
    return np.array([[(m >> e) & 1 == 1 for e in range(num_edges)] for m in range(1 << num_edges)])


@pytest.mark.parametrize(
    "g",
    [jc.Graph(2, [(0, 1)]), jc.Graph(2, [(0, 1), (1, 0)]), jc.Graph(2, [(1, 0)], weights=[1.6])],
)
def test_tau_sharp_n2_matches_scan(g):
    grid = np.arange(0, 4.0, 1e-3)
    per = jc.tau_sharp_subgraphs(g)
    Ls = np.einsum("me,eab->mab", mode_order(g.num_edges), edge_laplacians_np(g))
    for L, t in zip(Ls, per, strict=True):
        assert math.isfinite(t)
        assert abs(scan_threshold(L, grid) - t) <= 1e-3 + 1e-12
    b = jc.tau_sharp(g)
    assert b.value == pytest.approx(per.max(), rel=1e-12)
    # For N = 2 every single edge gives 2 / a_e (tau_sharp = 2 unweighted).
    assert b.value == pytest.approx(2 / float(np.min(np.asarray(g.weights))), rel=1e-9)


@pytest.mark.parametrize("name", ["paper4", "complete3"])
def test_tau_sharp_per_subgraph_matches_scan_and_is_inf_for_n3(name):
    g = zoo()[name]
    grid = np.arange(0, 8.0, 2e-3)
    per = jc.tau_sharp_subgraphs(g)
    pats = mode_order(g.num_edges)
    # rows in the models' mode order, as `masks=model.modes()` gives them
    np.testing.assert_array_equal(jc.tau_sharp_subgraphs(g, jc.IIDModel(g, 0.5).modes()), per)
    Ls = np.einsum("me,eab->mab", pats, edge_laplacians_np(g))
    for L, t in zip(Ls, per, strict=True):
        s = scan_threshold(L, grid)
        if math.isfinite(t):
            assert abs(s - t) <= 2e-3 + 1e-12, (t, s)
        else:
            # No tau works: lambda_min < 0 on the whole scan, strictly.
            assert s == math.inf
            assert lam_min(L, grid).max() < -1e-4
    # Every single-edge subgraph is among the infeasible ones (the argument for N >= 3).
    single = pats.sum(axis=1) == 1
    assert np.all(np.isinf(per[single]))
    auto, enum = jc.tau_sharp(g), jc.tau_sharp(g, method="enumerate")
    assert auto.value == enum.value == math.inf
    assert "N >= 3" in auto.method and "every tau" in auto.reason
    # The witness of the argument: v = -e_k + c e_i makes the form negative at every tau.
    j, i = auto.details["witness_edge"]
    k = auto.details["witness_node_k"]
    L = np.zeros((g.n, g.n))
    L[i, i], L[i, j] = 1.0, -1.0
    J = np.eye(g.n) - 1.0 / g.n
    for tau in [0.5, 2.0, 50.0, 1e4]:
        c = 1.0 / (tau * g.n)
        v = -np.eye(g.n)[k] + c * np.eye(g.n)[i]
        assert v @ (tau * L.T @ J @ L - J @ L - L.T @ J) @ v < 0


def test_tau_sharp_q1_uses_only_the_graph_itself():
    g = zoo()["paper4"]
    L = edge_laplacians_np(g).sum(axis=0)
    b = jc.tau_sharp(jc.IIDModel(g, 1.0))
    assert b.details["subgraphs_total"] == 1
    assert abs(scan_threshold(L, np.arange(0, 8.0, 1e-3)) - b.value) <= 1e-3


def test_tau_sharp_enumeration_limit():
    g = jc.complete(5)  # 20 edges: allowed; the shortcut answers at once
    assert jc.tau_sharp(g).value == math.inf
    g6 = jc.complete(6)  # 30 edges
    with pytest.raises(jc.InputError, match=r"at most 20 random edges \(got 30\)"):
        jc.tau_sharp(g6, method="enumerate")
    with pytest.raises(jc.InputError, match="method must be"):
        jc.tau_sharp(g, method="scan")


# ------------------------------------------------------------------------- q_star, tau_flat
@pytest.mark.parametrize("name,q", [("paper4", 0.5), ("cycle4", 0.3), ("star4", 0.8)])
def test_tau_flat_is_the_root_of_m(name, q):
    g = zoo()[name]
    nb = [sum(1 for (_, i2) in g.edges if i2 == v) for v in range(g.n)]
    qstar = min((1 - q) ** (nb[i] + nb[j]) for (j, i) in g.edges)
    a = qstar * q / (1 - q)
    n = g.n

    def m(tau):
        return a * np.log((tau - 1) / (n - 1)) + (1 - a) * np.log(1 / (2 * n))

    hi = 2.0
    while m(hi) <= 0:
        hi *= 2
    root = brentq(m, 1 + 1e-12, hi, xtol=1e-14, rtol=1e-14)
    model = jc.IIDModel(g, q)
    assert jc.q_star(model).value == pytest.approx(qstar, rel=1e-12)
    assert jc.q_star(model).details["a"] == pytest.approx(a, rel=1e-12)
    b = jc.tau_flat(model)
    assert b.value == pytest.approx(root, rel=1e-10)
    assert b.certifies == "divergence above"
    np.testing.assert_allclose(jc.m_function(model, [root * 0.9, root * 1.1]) > 0, [False, True])


def test_paper_example_value():
    b = jc.tau_flat(jc.IIDModel(jc.paper4(), 0.5))
    assert b.value == 1 + 3 * 8**7


def test_a_per_edge_matches_subgraph_enumeration():
    g = zoo()["paper4"]
    q = np.array([0.3, 0.6, 0.5, 0.9])
    brute = event_probability_brute(g, q)
    b = jc.q_star(jc.IIDModel(g, q))
    np.testing.assert_allclose(b.details["per_edge_event_probability"], brute, rtol=1e-12)
    assert b.details["a"] == pytest.approx(brute.min(), rel=1e-12)


def test_q_equal_one_is_explicit_not_zero_over_zero():
    # Directed out-star: each leaf hears only the hub, the hub hears nobody: a = 1.
    g = jc.Graph(3, [(0, 1), (0, 2)])
    b = jc.tau_flat(jc.IIDModel(g, 1.0))
    assert b.details["a"] == 1.0 and b.value == 3.0
    nat = jc.tau_natural(jc.IIDModel(g, 1.0))
    assert math.isfinite(nat.value)
    # The certificate is right: above tau_natural the deterministic W diverges on 1-perp
    # (here W has eigenvalues 1 and 1 - tau, so the radius on 1-perp is |1 - tau|).
    L = edge_laplacians_np(g).sum(axis=0)
    J = np.eye(3) - 1 / 3
    for tau in [nat.value * 1.01, nat.value * 3]:
        rad = max(abs(np.linalg.eigvals(J @ (np.eye(3) - tau * L))))
        assert rad > 1
    # paper4 with q = 1: no edge qualifies (node 1 hears two nodes, node 2 hears node 1): a = 0.
    b0 = jc.tau_flat(jc.IIDModel(jc.paper4(), 1.0))
    assert b0.details["a"] == 0.0 and b0.value == math.inf
    assert "never applies" in b0.reason


# ------------------------------------------------------------------------------ tau_natural
def test_tau_natural_is_inf_for_n3_with_reason():
    b = jc.tau_natural(jc.IIDModel(jc.paper4(), 0.5))
    assert b.value == math.inf
    assert b.details["tau_flat"] == 1 + 3 * 8**7
    assert "certifies nothing" in b.reason and "tau_sharp = inf" in b.reason


def test_theorem7_complete_graphs():
    # N = 2 complete: tau_sharp = 2, tilde_tau_flat = 1 + (2N)^{(1-q~)/q~}, q~ = min(1-p, q).
    m = jc.MarkovModel(jc.complete(2), 0.6, 0.9)
    qt = min(1 - 0.6, 0.9)
    b = jc.tilde_tau_natural(m)
    assert b.details["tau_flat"] == pytest.approx(1 + 4 ** ((1 - qt) / qt), rel=1e-12)
    assert b.value == pytest.approx(max(2.0, 1 + 4 ** ((1 - qt) / qt)), rel=1e-12)
    assert jc.tau_natural(m).value == b.value
    m3 = jc.MarkovModel(jc.complete(3), 0.3, 0.2)
    assert jc.tau_natural(m3).value == math.inf
    assert jc.tau_flat(m3).value == pytest.approx(1 + 2 * 6 ** ((1 - 0.2) / 0.2), rel=1e-12)


def test_bad_inputs_have_specific_errors():
    with pytest.raises(jc.GraphError, match="complete graphs only"):
        jc.tilde_tau_natural(jc.MarkovModel(jc.paper4(), 0.6, 0.9))
    with pytest.raises(jc.GraphError, match="complete graphs only"):
        jc.tau_natural(jc.MarkovModel(jc.cycle(3), 0.6, 0.9))
    with pytest.raises(jc.ModelError, match="tilde_tau_natural .*MarkovModel"):
        jc.tilde_tau_natural(jc.IIDModel(jc.complete(3), 0.5))
    no_tree = jc.Graph(4, [(0, 1), (2, 3)])
    for f in (jc.tau_lemma1, jc.tau_indegree, jc.tau_sharp):
        with pytest.raises(jc.SpanningTreeError, match="directed spanning tree"):
            f(no_tree)
    for f in (jc.tau_flat, jc.tau_natural, jc.almost_sure_bounds):
        with pytest.raises(jc.SpanningTreeError, match=r"does not reach nodes \[2, 3\]"):
            f(jc.IIDModel(no_tree, 0.5))
    with pytest.raises(jc.ModelError, match=r"q must lie in \(0, 1\], got 1.5"):
        jc.IIDModel(jc.paper4(), 1.5)
    with pytest.raises(jc.ModelError, match="q_star .* i.i.d."):
        jc.q_star(jc.MarkovModel(jc.paper4(), 0.6, 0.9))
    with pytest.raises(jc.InputError, match="expected a network model"):
        jc.tau_flat(jc.paper4())


def test_as_bounds_collects_everything():
    b = jc.almost_sure_bounds(jc.IIDModel(jc.paper4(), 0.5))
    d = b.to_dict()
    assert d["tau_lemma1"] == pytest.approx(1 / 3)
    assert d["tau_indegree"] == 0.5
    assert d["tau_sharp"] == math.inf and d["tau_natural"] == math.inf
    assert d["tau_flat"] == 1 + 3 * 8**7
    assert set(d["details"]) >= {"tau_lemma1", "tau_indegree", "tau_sharp", "tau_flat"}
    bm = jc.almost_sure_bounds(jc.MarkovModel(jc.paper4(), 0.6, 0.9))
    assert bm.tau_flat is None and "complete graphs only" in bm.notes["tau_natural"]


def test_event_probabilities_by_node_equal_the_direct_products():
    # the O(N + E) per-node form (used for large graphs) against the direct product over the
    # edges into i or j, with some q_e = 1 (zero factors) among them
    from jaxcons._almost_sure import bounds as B

    g = jc.erdos_renyi(40, 0.25, 3)
    q = np.random.default_rng(0).uniform(0.05, 1.0, g.num_edges)
    q[[3, 17]] = 1.0
    direct = B._event_probabilities(jc.IIDModel(g, q))
    by_node = B._event_probabilities_by_node(g, q)
    for a, b in zip(direct, by_node, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=0)


def test_bounds_on_a_large_graph_finish_or_refuse_up_front():
    import time

    t0 = time.perf_counter()
    b = jc.almost_sure_bounds(jc.IIDModel(jc.cycle(100_000), 0.5))
    # closed forms on a cycle: q_* = (1/2)^2, a = q_* q / (1 - q) = 1/4
    assert b.tau_indegree.value == 1.0 and b.q_star.value == 0.25
    assert b.tau_flat.value == pytest.approx(1 + 99_999 * 200_000.0**3, rel=1e-12)
    assert b.tau_sharp.value == math.inf and "skipped" in b.tau_sharp.method
    assert time.perf_counter() - t0 < 30
    # q = 1: only the whole graph can occur, a dense N x N eigenproblem: refused with the figure
    with pytest.raises(jc.ProblemTooLargeError, match=r"GiB.*N <= 3000"):
        jc.tau_sharp(jc.IIDModel(jc.cycle(5000), 1.0))


# ------------------------------------------------------------------------- weighted graphs
def lyapunov_n2_exact(weights, q, tau) -> float:
    """N = 2, edges 0 -> 1 and 1 -> 0 with weights a, b: d = x1 - x0 is multiplied by
    1 - tau (b_01 a + b_10 b), so lambda = sum over the 4 patterns of P log|1 - tau (.)|."""
    a, b = weights
    lam = 0.0
    for b1 in (0, 1):
        for b2 in (0, 1):
            p = (q if b1 else 1 - q) * (q if b2 else 1 - q)
            lam += p * math.log(abs(1 - tau * (b1 * a + b2 * b)))
    return lam


@pytest.mark.parametrize("w", [0.01, 0.5, 7.0])
def test_equal_weights_rescale_every_bound_by_one_over_w(w):
    # W(k) = I - tau L(k) with every weight w is the unit-weight update at w tau: each bound is
    # the unit-weight one over w (Theorem 5 and Theorem 7 alike).
    for g1 in (jc.complete(2), jc.complete(3)):
        gw = g1.with_weights([w] * g1.num_edges)
        for make in (lambda g: jc.IIDModel(g, 0.5), lambda g: jc.MarkovModel(g, 0.3, 0.6)):
            m1, mw = make(g1), make(gw)
            assert jc.tau_flat(mw).value == pytest.approx(jc.tau_flat(m1).value / w, rel=1e-13)
            assert jc.tau_natural(mw).value == pytest.approx(
                jc.tau_natural(m1).value / w, rel=1e-13
            )
            assert jc.tau_indegree(mw).value == pytest.approx(jc.tau_indegree(m1).value / w)
            t = np.array([1.5, 3.0, 40.0]) * jc.tau_flat(m1).value
            np.testing.assert_allclose(jc.m_function(mw, t / w), jc.m_function(m1, t), rtol=1e-12)


@pytest.mark.parametrize("weights", [(0.01, 0.01), (0.01, 0.5), (2.0, 0.3)])
def test_certified_divergence_is_true_on_weighted_n2(weights):
    # the verdict against the exact exponent: lambda > 0 just above tau_natural
    m = jc.IIDModel(jc.complete(2).with_weights(list(weights)), 0.5)
    nat = jc.tau_natural(m).value
    assert math.isfinite(nat)
    for f in (1.0001, 1.5, 10.0):
        assert lyapunov_n2_exact(weights, 0.5, f * nat) > 0
    # m(tau_flat) = 0 and m > 0 above: the closed form is the root of the weighted m
    flat = jc.tau_flat(m).value
    assert abs(float(jc.m_function(m, flat))) < 1e-12
    assert float(jc.m_function(m, 1.01 * flat)) > 0


def test_unit_weight_tau_flat_would_have_been_wrong_for_small_weights():
    # weights 0.01: the unit-weight tau_flat = 65 certifies nothing at tau = 66 (lambda < 0
    # there: consensus); the rescaled bound is 6500
    m = jc.IIDModel(jc.complete(2).with_weights([0.01, 0.01]), 0.5)
    assert lyapunov_n2_exact((0.01, 0.01), 0.5, 66.0) < 0
    assert jc.tau_flat(m).value == pytest.approx(6500.0, rel=1e-13)
    assert jc.tau_flat(m).details["w_min"] == 0.01
