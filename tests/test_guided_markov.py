"""Guided Markov runs without mode tables (`surrogate.chain_tables`, the `"chain"` sampler).

Truth first: exact unbiasedness of every weighted statistic as a sum over all edge-state
sequences (cycle:3 and paper4, several tau and initial edge laws), against the model's own law
and the exact Markov recursion; the surrogate's marginal on-probabilities in closed form; the
surrogate equal to the exact i.i.d. tables where the chains have no memory (`p + q = 1`); and
through `simulate`: `auto` picks it where the mode tables are infeasible, agreement with the
exact moments, chunk invariance, and the resolved choice recorded.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from guided_cases import W, all_modes, statistics

import jaxcons as jc
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_dispatch as D
from jaxcons._estimators import proposals as P
from jaxcons._estimators.surrogate import chain_tables, marginal_on_probs
from jaxcons._estimators.tables import guided_tables


def _chain_law(p, q, prev, nxt):
    """P(nxt | prev) for independent two-state chains: (S, E) 0/1 arrays -> (S,)."""
    on = np.where(prev == 1, 1 - p, q)
    return np.prod(np.where(nxt == 1, on, 1 - on), 1)


CASES = [
    ("cycle3", 0.9, "stationary"),
    ("cycle3", 1.3, "off"),
    ("cycle3", 0.6, "given"),
    ("paper4", 1.14, "stationary"),
    ("paper4", 1.0, "on"),
    ("paper4", 1.3, "given"),
]


def _model(name, init):
    if name == "cycle3":
        g = jc.Graph(3, [(0, 1), (1, 2), (2, 0)], weights=[1.0, 0.7, 1.3])
        p, q = np.array([0.3, 0.6, 0.2]), np.array([0.8, 0.4, 0.5])
    else:
        g = jc.paper4()
        p, q = np.array([0.3, 0.5, 0.2, 0.6]), np.array([0.8, 0.4, 0.7, 0.9])
    if init == "given":
        init = np.linspace(0.2, 0.9, g.num_edges)
    return jc.MarkovModel(g, p=p, q=q, init=init)


@functools.partial(jax.jit, static_argnames=("src", "dst"))
def _grouped_lr(x, table, s, pon, a, forced, src, dst):
    """The grouped step's log-ratio at the forced bits (compiled, step `k`'s table, step size
    and on-probabilities as arguments: one program for every step and case of a graph)."""
    return P.iid_grouped_step(x, table, s, pon, a, np.array(src), np.array(dst), forced=forced)[1]


@pytest.mark.parametrize(("name", "tau", "init"), CASES)
def test_chain_guided_exactly_unbiased(name, tau, init):
    """Every edge-state sequence of K = 3 steps: sum Q L f(x_k) = sum P f(x_k) for d2, X, X^2
    and 1{X > eps}, and sum Q L ||d(k)||^2 equals the exact Markov m_k."""
    model = _model(name, init)
    g = model.graph
    x0 = np.array([1.0, -2.0, 0.5, 3.0])[: g.n]
    K = 3
    tab = chain_tables(model, tau, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0)
    assert est.sampler == "chain" and est.m is None
    ref = jc.exact_second_moments(model, tau, x0, K).d2
    p, q = np.asarray(model.p), np.asarray(model.q)
    r0 = np.asarray(model.initial_on_prob(), float)
    E = g.num_edges
    modes = all_modes(E)
    M = modes.shape[0]
    width = M**K  # every step evaluated on this many columns (the sequences so far repeated)
    edges = tuple(tuple(int(v) for v in a) for a in (g.src, g.dst))
    x = x0[:, None]
    prev = np.zeros((1, E), np.int64)
    Pp, Qp, Lk = np.ones(1), np.ones(1), np.ones(1)

    with jax.enable_x64(True):
        for k in range(K + 1):
            f = statistics(x)
            assert Qp.sum() == pytest.approx(1.0, rel=1e-12)
            # sequences the proposal never takes are those into an exact consensus state (no
            # future value), where every statistic is 0
            drawn = Qp > 0
            with np.errstate(invalid="ignore", over="ignore"):
                QL = np.where(drawn, Qp * np.where(drawn, Lk, 0.0), 0.0)
            np.testing.assert_allclose(QL[drawn], Pp[drawn], rtol=1e-10, atol=1e-300)
            lost = ~drawn & (Pp > 0)
            assert np.all(f["d2"][lost] == 0.0) and np.all(f["above"][lost] == 0.0)
            for nm, v in f.items():
                assert np.sum(QL * v) == pytest.approx(np.sum(Pp * v), rel=1e-10), nm
            assert np.sum(QL * f["d2"]) == pytest.approx(ref[k], rel=1e-10)
            if k == K:
                break
            S = x.shape[1]
            xr = np.repeat(x, M, axis=1)
            pr = np.repeat(prev, M, axis=0)  # (S M, E)
            tr = np.tile(np.arange(M), S)
            nxt = modes[tr]
            if k == 0:  # the initial law, then the chains' transitions
                pon = r0[:, None] * np.ones((1, S * M))
                pstep = np.prod(np.where(nxt == 1, r0, 1 - r0), 1)
            else:
                pon = np.where(pr.T == 1, 1 - p[:, None], q[:, None])
                pstep = _chain_law(p, q, pr, nxt)
            cols = np.arange(width) % (S * M)  # padding: the real columns first
            lr = _grouped_lr(xr[:, cols], est.table[k], tab.step_sizes[k], pon[:, cols], est.a,
                             nxt[cols].T.astype(bool), src=edges[0], dst=edges[1])  # fmt: skip
            lr = np.asarray(lr)[: S * M]
            # a sequence the model cannot take (an edge forced on with probability 0) the
            # proposal cannot take either (the sampler never draws it: its threshold is 0)
            lr = np.where(pstep > 0, np.asarray(lr), 0.0)
            s = tab.step_sizes[k]
            x = np.stack([W(g, nxt[c], s) @ xr[:, c] for c in range(S * M)], 1)
            Pp = np.repeat(Pp, M) * pstep
            Qp = np.repeat(Qp, M) * pstep * np.exp(-lr)
            Lk = np.repeat(Lk, M) * np.exp(lr)
            prev = nxt


def test_marginal_on_probabilities_closed_form():
    p, q = np.array([0.3, 0.1, 0.7]), np.array([0.8, 0.25, 0.6])
    r0 = np.array([0.0, 1.0, 0.4])
    r = marginal_on_probs(p, q, r0, 12)
    pi = q / (p + q)
    k = np.arange(13)[:, None]
    np.testing.assert_allclose(r, pi + (r0 - pi) * (1 - p - q) ** k, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(marginal_on_probs(p, q, pi, 5), np.broadcast_to(pi, (6, 3)))


def test_chain_tables_are_the_exact_iid_tables_without_memory():
    """p + q = 1: the edges are i.i.d. with on-probability q, and the surrogate tables are the
    exact i.i.d. tables (the value function is then exact)."""
    g = jc.paper4()
    q = np.array([0.3, 0.6, 0.8, 0.5])
    mk = jc.MarkovModel(g, p=1 - q, q=q)
    x0 = np.array([5.0, 2.0, 1.0, 1.0])
    sched = jc.Schedule([0.9, 1.2])
    ct = chain_tables(mk, sched, 6, x0=x0)
    it = guided_tables(jc.IIDModel(g, q), sched, 6, x0=x0)
    np.testing.assert_allclose(ct.m, it.m, rtol=1e-12)
    np.testing.assert_allclose(ct.H, it.H, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(ct.m, jc.exact_second_moments(mk, sched, x0, 6).d2, rtol=1e-12)


def test_chain_tables_refuse_bad_input():
    m = jc.MarkovModel(jc.cycle(4), p=0.3, q=0.8)
    with pytest.raises(jc.InputError, match="x0 must be"):
        chain_tables(m, 1.0, 5, x0=np.zeros(3))
    with pytest.raises(jc.InputError, match="steps"):
        chain_tables(m, 1.0, 0, x0=np.arange(4.0))
    with pytest.raises(jc.InputError, match="MarkovModel"):
        chain_tables(jc.IIDModel(jc.cycle(4), 0.5), 1.0, 5, x0=np.arange(4.0))


# ------------------------------------------------------------------------------ simulate
def _sim(**kw):
    base = dict(paths=3000, steps=30, seed=2, progress=False, estimator="auto")
    base.update(kw)
    m = jc.MarkovModel(jc.cycle(6), p=0.3, q=0.8)
    return jc.simulate(m, 1.2, np.arange(6.0), **base)


def test_auto_picks_the_chain_where_mode_tables_are_infeasible(monkeypatch):
    """cycle:6 with the mode tables' work cap below 2^6 * 6^2: `auto` (and `"guided"`) run the
    per-edge chains with the surrogate, record it, agree with the exact Markov moments (which
    the self-check computes: the surrogate's moments are not reported as exact), and give the
    same bits for any chunk size."""
    monkeypatch.setattr(D, "MARKOV_MAX_WORK", 64)
    monkeypatch.setattr(D, "GROUPED_TILE_ENTRIES", 1024 * 6)  # tiles of 1024 paths
    a = _sim(devices=jax.devices()[:1])
    assert a.estimator == "guided"
    assert a.metadata["layout"].startswith("guided-chain")
    assert any("surrogate" in w for w in a.warnings)
    ex = jc.exact_second_moments(jc.MarkovModel(jc.cycle(6), p=0.3, q=0.8), 1.2,
                                 np.arange(6.0), 30).d2  # fmt: skip
    np.testing.assert_allclose(a.exact_d2, ex, rtol=1e-12)
    z = (a.mean_d2[1:] - ex[1:]) / a.se_d2[1:]
    assert np.all(np.abs(z) < 4.5)
    b = _sim(devices=jax.devices()[:1], chunk_size=1024, estimator="guided")
    assert b.metadata["chunk_size"] != a.metadata["chunk_size"]
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_auto_keeps_the_exact_mode_tables_where_feasible():
    a = _sim(paths=600, steps=10)
    assert a.estimator == "guided" and a.metadata["layout"].startswith("guided-modes")


def test_surrogate_run_without_exact_moments_is_not_silently_trusted():
    """cycle:16 (mode tables infeasible, exact recursion skipped under exact='auto' for its
    cost): auto runs the surrogate-guided estimator, reports no exact moments of its own, and
    no step is 'checked'."""
    m = jc.MarkovModel(jc.cycle(16), p=0.3, q=0.8)
    r = jc.simulate(m, 1.2, np.arange(16.0), paths=2000, steps=30, progress=False)
    assert r.estimator == "guided" and r.metadata["layout"].startswith("guided-chain")
    assert r.exact_d2 is None
    assert r.trust_d2 is not None and "checked" not in set(r.trust_d2)
