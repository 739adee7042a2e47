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


def bisect_threshold(f, lo, hi, tol=1e-12):
    """The root of the increasing f(tau) - 1 on [lo, hi] (f(lo) < 1 <= f(hi)), by bisection."""
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 1 else (lo, mid)
    return 0.5 * (lo + hi)


def lyapunov_numpy(g: jc.Graph, q: float, tau: float, paths=300, steps=400, seed=1):
    """An independent estimate of lambda: renormalised float64 NumPy paths, mean of
    (1/K) log ||d(K)|| / ||d(0)||, with its standard error (-inf paths reach exact consensus)."""
    rng = np.random.default_rng(seed)
    Le = edge_laplacians_np(g)
    n = g.n
    x = rng.standard_normal((paths, n))
    x -= x.mean(axis=1, keepdims=True)
    logs = np.zeros(paths)
    for _ in range(steps):
        b = rng.random((paths, g.num_edges)) < q
        L = np.einsum("pe,eab->pab", b.astype(float), Le)
        x = x - tau * np.einsum("pab,pb->pa", L, x)
        x -= x.mean(axis=1, keepdims=True)
        nrm = np.linalg.norm(x, axis=1)
        with np.errstate(divide="ignore"):
            logs += np.log(nrm)
        x /= np.where(nrm > 0, nrm, 1.0)[:, None]
    per = logs / steps
    if np.any(np.isneginf(per)):
        return -math.inf, 0.0
    return float(per.mean()), float(per.std() / np.sqrt(paths))


def test_paper4_regimes_across_tau():
    # every verdict against an independent truth: rho by enumeration of the 16 subgraphs,
    # tau_dagger by bisection on that rho, Lemma 1 by inspecting every W_s, the sign of lambda
    # by a NumPy simulation, and tau_sharp = inf by an explicit negative quadratic form
    g = jc.paper4()
    m = jc.IIDModel(g, 0.5)
    Le = edge_laplacians_np(g)
    td = bisect_threshold(lambda t: ms_radius_brute(g, 0.5, t), 0.5, 2.0)
    assert abs(td - 1.0688575) < 1e-6
    # Theorem 5's tau_sharp = inf: the single-edge subgraph 0 -> 1 at tau = 1e6 has a negative
    # direction of tau L'JL - JL - L'J
    J = np.eye(4) - 0.25
    L = Le[0]
    assert np.linalg.eigvalsh(1e6 * L.T @ J @ L - J @ L - L.T @ J)[0] < 0
    for tau in (0.4, 1.0, 1.2, 1.6):
        c = jc.classify(m, tau, paths=P, steps=K, burn_in=B)
        rho = ms_radius_brute(g, 0.5, tau)
        assert c.numbers["rho"] == pytest.approx(rho, rel=1e-9)
        assert c.numbers["tau_dagger"] == pytest.approx(td, abs=1e-9)
        assert holds(c, jc.REGIMES[0]) == (tau < td)  # mean-square consensus (Theorem 2)
        assert holds(c, jc.REGIMES[1]) == (tau > td)
        # Lemma 1: every W_s = I - tau L_s is stochastic with a nonnegative diagonal for tau < 0.5
        stochastic = all(
            np.all(np.eye(4) - tau * np.tensordot(b.astype(float), Le, 1) >= 0)
            for b in subgraphs(4)
        )
        assert stochastic == (tau < 0.5)
        # certified a.s. consensus: Lemma 1, or rho < 1 (Theorem 3(i)), i.e. tau < tau_dagger
        assert holds(c, jc.REGIMES[2]) == (stochastic or tau < td)
        assert holds(c, jc.REGIMES[4]) is False  # tau_sharp = inf: nothing certified
        assert "tau_sharp = inf" in c[jc.REGIMES[4]].how
        assert c.consistent
    # the sign of lambda from the NumPy simulation where it is clear: 1.2 (inside
    # (tau_dagger, tau_as): a.s. consensus while the mean square diverges), 1.6 (divergence)
    for tau, sign in ((1.2, -1), (1.6, 1)):
        lam, se = lyapunov_numpy(g, 0.5, tau)
        assert sign * lam > 5 * se  # the independent estimate is clear
        c = jc.classify(m, tau, paths=P, steps=K, burn_in=B)
        assert holds(c, jc.REGIMES[3]) == (sign < 0) and holds(c, jc.REGIMES[5]) == (sign > 0)
        assert c.numbers["lyapunov"] == pytest.approx(lam, abs=5 * se + 5 * c.numbers["se"])
        assert jc.almost_sure_verdict(
            jc.lyapunov_exponent(m, tau, paths=P, steps=K, burn_in=B)
        ) == ("a.s. consensus" if sign < 0 else "a.s. divergence")
    c = jc.classify(m, 1.2, paths=P, steps=K, burn_in=B)
    assert "tau_dagger < tau < tau_as" in c.summary
    # tau = 1: a node whose only in-edge is on copies its neighbour; the paths reach exact
    # consensus (lambda = -inf)
    lam, _ = lyapunov_numpy(g, 0.5, 1.0, paths=50, steps=200)
    c = jc.classify(m, 1.0, paths=P, steps=K, burn_in=B)
    assert lam == -math.inf and c.numbers["lyapunov"] == -math.inf and holds(c, jc.REGIMES[3])
    table = c.table()
    for regime in jc.REGIMES:
        assert regime in table
    d = c.to_dict()
    assert list(d["regimes"]) == list(jc.REGIMES)


def test_tiny_q_mean_square_verdict_by_the_threshold():
    # q = 1e-300: rho(T_tau) = 1 - O(q) rounds to 1 (even to 1 + 7e-16); the verdict comes from
    # tau against tau_dagger (its q -> 0 limit 1.39445, the cycle-free closed form is not needed:
    # the value at q = 1e-3 by Brent is within 1e-3 of it)
    m = jc.IIDModel(jc.paper4(), 1e-300)
    ref = jc.tau_dagger(jc.IIDModel(jc.paper4(), 1e-3), method="brent").tau
    for tau, ms in ((1.0, True), (1.6, False)):
        c = jc.classify(m, tau, lyapunov=False)
        assert abs(c.numbers["tau_dagger"] - ref) < 1e-3
        assert holds(c, jc.REGIMES[0]) is ms and holds(c, jc.REGIMES[1]) is (not ms)
        assert "rounding" in c[jc.REGIMES[0]].how


def test_markov_tiny_q_where_no_threshold_resolves_is_not_decided():
    # Markov links with q = 1e-15: below the tau where the links that stay on make E||d||^2
    # grow, rho(T_tau) = 1 - O(q) is 1 to float64 rounding (the threshold's root find refuses),
    # so neither side of 1 may be claimed; below 1/max indeg = 0.5 Lemma 1 still certifies a.s.
    # consensus; at tau = 1.3 rho is clearly above 1 (a link on with probability 1 - p per
    # step: 0.7 rho(W (x) W) > 1), which decides without a threshold. With q = 1e-3 the same
    # calls decide (the rule is about rounding, not about Markov models).
    m = jc.MarkovModel(jc.paper4(), p=0.3, q=1e-15)
    for tau in (0.7, 1.0):
        c = jc.classify(m, tau, lyapunov=False)
        assert abs(c.numbers["rho"] - 1.0) < 1e-13 and c.numbers["tau_dagger"] is None
        for regime in jc.REGIMES[:2]:
            assert c[regime].status == "inconclusive" and c[regime].holds is None
            assert "not decided" in c[regime].how
        assert c[jc.REGIMES[2]].holds is False
    assert jc.classify(m, 0.3, lyapunov=False)[jc.REGIMES[2]].holds is True
    c = jc.classify(m, 1.3, lyapunov=False)
    assert c.numbers["rho"] > 1.5 and c[jc.REGIMES[1]].holds is True
    decided = jc.MarkovModel(jc.paper4(), p=0.3, q=1e-3)
    td = jc.tau_dagger(decided).tau
    for tau in (0.7, 1.3):
        c = jc.classify(decided, tau, lyapunov=False)
        assert c[jc.REGIMES[0]].holds is (tau < td) and c[jc.REGIMES[1]].holds is (tau > td)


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
    # tilde_tau_dagger(N=3) = 1.0531 (Figure 6's caption values): tau = 1 is mean-square consensus.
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


def test_tau_inside_the_threshold_bracket_is_undecided():
    # at tau = tau_dagger (and anywhere strictly inside the solver's bracket) the computed rho
    # is 1 to the solver's accuracy: no side of the threshold may be certified
    m = jc.IIDModel(jc.paper4(), 0.5)
    td = jc.tau_dagger(m)
    lo, hi = td.bracket
    for tau in (td.tau, 0.5 * (lo + td.tau), 0.5 * (td.tau + hi)):
        c = jc.classify(m, tau, lyapunov=False)
        for regime in jc.REGIMES[:3]:
            assert c[regime].holds is None and c[regime].status == "inconclusive", regime
            assert "bracket" in c[regime].how
        assert "1 < 1" not in c.table() and "holds" not in c.table().split("summary")[0]
        assert "not decided" in c.summary
        assert c.numbers["tau_dagger_bracket"] == [lo, hi]
    # just outside the bracket the verdicts are decided again, with rho printed to enough
    # digits to show its side of 1 (the truth: rho by enumeration of the 16 subgraphs)
    width = hi - lo
    for tau, below in ((lo - 2 * width, True), (hi + 2 * width, False)):
        c = jc.classify(m, tau, lyapunov=False)
        rho = ms_radius_brute(jc.paper4(), 0.5, tau)
        assert (rho < 1) is below
        assert holds(c, jc.REGIMES[0]) is below and holds(c, jc.REGIMES[1]) is (not below)
        printed = float(c[jc.REGIMES[0]].how.split("= ")[1].split(" ")[0])
        assert (printed < 1) is below


@pytest.mark.parametrize("tau", [1.999998, 1.0688599, 1e-17, 0.1 + 0.2])
def test_table_prints_the_tau_it_classified(tau):
    """The table's first line reads back as the classified value: near a threshold the verdict
    turns on digits that six significant ones would round away."""
    c = jc.classify(jc.IIDModel(jc.paper4(), 0.5), tau, lyapunov=False)
    first = c.table().splitlines()[0]
    assert float(first.removeprefix("tau = ")) == tau
    c = jc.classify(jc.IIDModel(jc.paper4(), 0.5), jc.Schedule.uniform(tau, "exp"), lyapunov=False)
    printed = c.table().splitlines()[0].split(" (step size s = ")
    assert float(printed[0].removeprefix("tau = ")) == tau
    # s = -expm1(-tau) is tau itself at 1e-17 (then not printed twice)
    assert len(printed) == (2 if c.step_size != tau else 1)
    step = printed[1].rstrip(")") if len(printed) == 2 else printed[0].removeprefix("tau = ")
    assert float(step) == c.step_size
