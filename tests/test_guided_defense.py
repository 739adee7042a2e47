"""The guided defensive schemes (`guided_dispatch.DEFENSES`): the terminal scheme's proposal
tables against the adjoint recursion enumerated over all modes, its defensive terms in closed
form, and its unbiasedness as an exact sum over every mode sequence (no Monte Carlo) on paper4
(i.i.d. and Markov) and cycle:3 (Markov; the i.i.d. default on a triangle: test_guided.py) at
several step sizes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from test_guided import _W, _enumerate, _stats

import jaxcons as jc
from jaxcons._errors import InputError
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_dispatch as GD
from jaxcons._estimators.tables import guided_tables
from jaxcons._spectral.operators import host_params
from jaxcons._spectral.params import centering

X4 = np.array([5.0, 2.0, 1.0, 1.0])


def test_terminal_tables_follow_the_reweighted_recursion():
    """The proposal's `H_k = w_k J + E[W' H_{k+1} W]` (all 16 modes of paper4 enumerated) with
    `w_K` times `TERMINAL`, so `V_0(x0) = K + TERMINAL`; the exact moments are the tables'."""
    g = jc.paper4()
    model = jc.IIDModel(g, 0.5)
    K, tau = 6, 1.14
    tab = guided_tables(model, tau, K, x0=X4)
    ptab = GD.proposal_tables(host_params(model, "test"), tab, "terminal")
    w = np.array(tab.weights)
    w[-1] *= GD.TERMINAL
    np.testing.assert_array_equal(GD.proposal_weights(tab, "terminal"), w)
    np.testing.assert_array_equal(ptab.m, tab.m)
    J = centering(g.n)
    H = w[K] * J
    np.testing.assert_allclose(ptab.H[K], H, rtol=1e-12)
    for k in range(K - 1, -1, -1):
        EH = np.zeros((g.n, g.n))
        for bits in itertools.product([0, 1], repeat=g.num_edges):
            b = np.array(bits)
            Wb = _W(g, b, tau)
            EH += np.prod(np.where(b == 1, 0.5, 0.5)) * Wb.T @ H @ Wb
        H = w[k] * J + EH
        np.testing.assert_allclose(ptab.H[k], H, rtol=1e-10, atol=1e-12)
    assert ptab.value0(X4) == pytest.approx(K + GD.TERMINAL, rel=1e-10)
    assert tab.value0(X4) == pytest.approx(K + 1, rel=1e-10)
    # the other schemes follow the tables themselves
    for scheme in ("decay", "constant", "none"):
        assert GD.proposal_tables(host_params(model, "test"), tab, scheme) is tab


def test_terminal_defensive_terms_in_closed_form():
    """`delta_k = TERMINAL_DECAY * r_k`, `r_k = sum_{j > k} w_j m_j = K - 1 - k + TERMINAL`
    under the reweighted weights: non-increasing, as the bound needs."""
    model = jc.MarkovModel(jc.paper4(), p=0.6, q=0.9)
    K = 12
    tab = guided_tables(model, 1.1, K, x0=X4)
    k = np.arange(K)
    dl = GD.defense_terms(tab, "terminal")
    np.testing.assert_allclose(dl, GD.TERMINAL_DECAY * (K - 1 - k + GD.TERMINAL), rtol=1e-10)
    np.testing.assert_allclose(GD.defense_terms(tab, "decay"), GD.DECAY * (K - k), rtol=1e-10)
    assert np.all(np.diff(dl) <= 0)
    # the Markov model's default keeps the cumulative target's own value function
    assert G.GuidedEstimator.build(model, tab, x0=X4).defense_name == "decay"
    est = G.GuidedEstimator.build(model, tab, x0=X4, defense="terminal")
    iid = guided_tables(jc.IIDModel(jc.paper4(), 0.5), 1.1, K, x0=X4)
    assert GD.default_defense(iid, "modes") == "terminal"
    assert est.layout.endswith(
        f"delta terminal {GD.TERMINAL_DECAY:g}, last step weight x{GD.TERMINAL:g})"
    )
    np.testing.assert_array_equal(np.asarray(est.defense), dl)
    with pytest.raises(InputError, match="defense must be one of terminal, decay"):
        G.GuidedEstimator.build(model, tab, x0=X4, defense="terminall")


@pytest.mark.parametrize(
    ("kind", "graph", "tau"),
    [
        ("iid", "paper4", 1.0),
        ("iid", "paper4", 1.3),
        ("markov", "paper4", 0.9),
        ("markov", "cycle:3", 1.3),
    ],
)
def test_terminal_scheme_exactly_unbiased(kind, graph, tau):
    """Over every mode sequence of K = 3 steps: `Q L = P`, the weighted statistics equal the
    model's, the weighted `||d(k)||^2` the exact `m_k`, and the bound
    `L_k (||d(k)||^2 / m_k + delta_{k-1}) <= V_0 + delta_0` with `V_0 = K + TERMINAL`."""
    g = jc.paper4() if graph == "paper4" else jc.cycle(3)
    x0 = X4 if graph == "paper4" else np.array([1.0, -2.0, 0.5])
    model = jc.IIDModel(g, 0.5) if kind == "iid" else jc.MarkovModel(g, p=0.6, q=0.9)
    K = 3
    tab = guided_tables(model, tau, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, defense="terminal")
    assert est.sampler == "modes"
    d0 = est.step_delta(0)
    for k, (x, P, Q, L) in enumerate(_enumerate(model, tab, x0, est)):
        assert Q.sum() == pytest.approx(1.0, rel=1e-12)
        np.testing.assert_allclose(Q * L, P, rtol=1e-10, atol=1e-300)
        f = _stats(x)
        for name in ("d2", "X", "X2", "above"):
            assert np.sum(Q * L * f[name]) == pytest.approx(np.sum(P * f[name]), rel=1e-10)
        assert np.sum(Q * L * f["d2"]) == pytest.approx(tab.m[k], rel=1e-10)
        dl = est.step_delta(max(k - 1, 0))
        lhs = L[Q > 0] * (f["d2"][Q > 0] / tab.m[k] + dl)
        assert np.all(lhs <= (K + GD.TERMINAL + d0) * (1 + 1e-9))
