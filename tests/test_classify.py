"""The regime table: verdicts against brute-force spectral radii and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs

import jaxcons as jc

P, K, B = 256, 400, 400  # shared with the other almost-sure tests (compiled once)


def ms_radius_brute(g: jc.Graph, q, tau: float) -> float:
    """rho(E[W (x) W] (J (x) J)) by summing over the 2^E subgraphs (i.i.d., per-edge q)."""
    q = np.broadcast_to(np.asarray(q, float), (g.num_edges,))
    Le = edge_laplacians_np(g)
    n = g.n
    J = np.eye(n) - 1.0 / n
    M = np.zeros((n * n, n * n))
    for b in subgraphs(g.num_edges):
        W = np.eye(n) - tau * np.tensordot(b.astype(float), Le, axes=1)
        M += np.prod(np.where(b, q, 1 - q)) * np.kron(W, W)
    return float(max(abs(np.linalg.eigvals(M @ np.kron(J, J)))))


def holds(c, regime):
    return c[regime].holds


def test_paper4_regimes_across_tau():
    g = jc.paper4()
    m = jc.IIDModel(g, 0.5)
    for tau in (0.4, 1.0, 1.2, 1.6):
        c = jc.classify(m, tau, paths=P, steps=K, burn_in=B)
        rho = ms_radius_brute(g, 0.5, tau)
        assert c.numbers["rho"] == pytest.approx(rho, rel=1e-9)
        assert holds(c, jc.REGIMES[0]) == (rho < 1)  # mean-square consensus
        assert holds(c, jc.REGIMES[1]) == (rho > 1)  # mean-square divergence
        # certified a.s. consensus iff rho < 1 here (Lemma 1's tau < 0.5 implies it)
        assert holds(c, jc.REGIMES[2]) == (rho < 1)
        # Theorem 5 certifies nothing for N >= 3
        assert holds(c, jc.REGIMES[4]) is False
        assert "tau_sharp = inf" in c[jc.REGIMES[4]].how
        assert c.consistent
        lo, hi = c.numbers["ci"]
        assert holds(c, jc.REGIMES[3]) == (True if hi < 0 else False if lo > 0 else None)
        assert holds(c, jc.REGIMES[5]) == (True if lo > 0 else False if hi < 0 else None)
    # The regime between tau_dagger = 1.069 and tau_as ~ 1.3: mean-square divergence while almost
    # every path converges.
    c = jc.classify(m, 1.2, paths=P, steps=K, burn_in=B)
    assert holds(c, jc.REGIMES[1]) and holds(c, jc.REGIMES[3])
    assert "tau_dagger < tau < tau_as" in c.summary
    c = jc.classify(m, 1.6, paths=P, steps=K, burn_in=B)
    assert holds(c, jc.REGIMES[5]) and not holds(c, jc.REGIMES[3])
    c = jc.classify(m, 1.0, paths=P, steps=K, burn_in=B)
    assert c.numbers["lyapunov"] == -math.inf and holds(c, jc.REGIMES[3])
    table = c.table()
    for regime in jc.REGIMES:
        assert regime in table
    d = c.to_dict()
    assert set(d["regimes"]) == set(jc.REGIMES)


def test_certified_divergence_on_a_deterministic_out_star():
    # 0 -> 1, 0 -> 2 with q = 1: W has eigenvalues 1, 1 - tau (twice): lambda = log|1 - tau|,
    # rho = (1 - tau)^2; Theorem 5 with a = 1 gives tau_natural = max(tau_sharp, N) = 3.
    g = jc.Graph(3, [(0, 1), (0, 2)])
    m = jc.IIDModel(g, 1.0)
    c = jc.classify(m, 3.5, paths=P, steps=K, burn_in=B)
    assert c.numbers["tau_natural"] == pytest.approx(3.0)
    assert holds(c, jc.REGIMES[4]) is True
    assert holds(c, jc.REGIMES[5]) is True
    assert c.numbers["lyapunov"] == pytest.approx(math.log(2.5), abs=1e-9)
    assert c.numbers["rho"] == pytest.approx(2.5**2, rel=1e-9)
    assert c.consistent
    c = jc.classify(m, 1.5, lyapunov=False)
    assert holds(c, jc.REGIMES[0]) and holds(c, jc.REGIMES[2])
    assert c[jc.REGIMES[3]].status == "not computed"


def test_markov_off_complete_graphs_theorem7_not_applicable():
    m = jc.MarkovModel(jc.cycle(3), 0.6, 0.9)
    c = jc.classify(m, 1.0, lyapunov=False)
    v = c[jc.REGIMES[4]]
    assert v.holds is None and v.status == "not applicable"
    assert "complete graphs only" in v.how
    # tilde_tau_dagger(N=3) = 1.0531 (MATH.md): tau = 1 is mean-square consensus.
    assert holds(c, jc.REGIMES[0]) is True


def test_classify_bad_inputs():
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.raises(jc.InputError, match=r"tau \(sampling interval\) must lie in \(0, inf\)"):
        jc.classify(m, -1.0)
    with pytest.raises(jc.InputError, match="uniform sampling interval"):
        jc.classify(m, jc.Schedule([1.0, 1.2]))
    with pytest.raises(jc.SpanningTreeError, match="directed spanning tree"):
        jc.classify(jc.IIDModel(jc.Graph(4, [(0, 1), (2, 3)]), 0.5), 1.0)
    with pytest.raises(KeyError, match="no regime"):
        jc.classify(m, 0.4, lyapunov=False)["mean consensus"]
