"""The guided estimator against brute-force enumeration and the exact recursions.

Truth first: the tables `H_k` / `U_k^s` against `E[W' H W]` enumerated over all subgraphs; the
proposal against `P(b) V(W_b x)` enumerated over all modes; the unbiasedness of every weighted
statistic as an exact sum over all edge / mode sequences of a tiny graph (no Monte Carlo); the
bound `L_k V_k(x_k) <= V_0` on every path; zero variance of `E||d(K)||^2` when only the last step
is targeted.
"""

from __future__ import annotations

import functools
import itertools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons._engine import core as engine_core
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_dispatch as GD
from jaxcons._estimators import guided_edges as GE
from jaxcons._estimators import guided_harness as GH
from jaxcons._estimators import guided_modes as GM
from jaxcons._estimators import guided_moments as GMo
from jaxcons._estimators.tables import guided_tables
from jaxcons._spectral.operators import host_params

TRI = jc.Graph(3, [(0, 1), (1, 2), (2, 0)], weights=[1.0, 0.7, 1.3])
Q3 = np.array([0.3, 0.6, 0.8])
X0 = np.array([1.0, -2.0, 0.5])
SCHEDULES = {
    "uniform": jc.Schedule(0.9),
    "periodic": jc.Schedule([0.7, 1.3]),
    "exp": jc.Schedule([0.8, 1.6], variant="exp"),
}


def _modes(E):
    """All modes as a (2^E, E) 0/1 array, edge 0 the most significant bit."""
    return np.array(list(itertools.product([0, 1], repeat=E)), dtype=np.int64)


def _W(graph, mode, s):
    return np.eye(graph.n) - s * np.tensordot(mode, edge_laplacians_np(graph), 1)


def _markov_pi(p, q):
    """Dense (M, M) transition matrix of independent two-state chains (state 0 = off)."""
    out = np.ones((1, 1))
    for pe, qe in zip(p, q, strict=True):
        out = np.kron(out, np.array([[1 - qe, qe], [pe, 1 - pe]]))
    return out


def _stats(x, eps=1e-6):
    d = x - x.mean(0, keepdims=True)
    d2 = (d * d).sum(0)
    X = x.max(0) - x.min(0)
    return {"d2": d2, "X": X, "X2": X * X, "above": (X > eps).astype(float)}


# ------------------------------------------------------------------------------- tables
@pytest.mark.parametrize("sched", list(SCHEDULES))
def test_iid_tables_match_enumeration(sched):
    model = jc.IIDModel(TRI, Q3)
    K = 4
    tab = guided_tables(model, SCHEDULES[sched], K, x0=X0)
    ref = jc.exact_second_moments(model, SCHEDULES[sched], X0, K)
    np.testing.assert_allclose(tab.m, ref.d2, rtol=1e-12)
    modes = _modes(3)
    P = np.prod(np.where(modes == 1, Q3, 1 - Q3), 1)
    J = np.eye(3) - 1 / 3
    np.testing.assert_allclose(tab.H[K], J / tab.m[K], rtol=1e-12)
    for k in range(K):
        s = tab.step_sizes[k]
        EW = sum(
            P[t] * _W(TRI, modes[t], s).T @ tab.H[k + 1] @ _W(TRI, modes[t], s) for t in range(8)
        )
        np.testing.assert_allclose(tab.H[k], J / tab.m[k] + EW, rtol=1e-11, atol=1e-13)
    # V_0(x0) = K + 1 (the expectation of the weighted cumulative objective)
    assert tab.value0(X0) == pytest.approx(K + 1, rel=1e-12)


def test_markov_tables_match_enumeration():
    p, q = np.array([0.6, 0.3, 0.5]), np.array([0.9, 0.4, 0.7])
    model = jc.MarkovModel(TRI, p=p, q=q)
    K = 3
    sched = SCHEDULES["periodic"]
    tab = guided_tables(model, sched, K, x0=X0)
    ref = jc.exact_second_moments(model, sched, X0, K)
    np.testing.assert_allclose(tab.m, ref.d2, rtol=1e-12)
    Pi = _markov_pi(p, q)
    modes = _modes(3)
    J = np.eye(3) - 1 / 3
    for k in range(K):
        s = tab.step_sizes[k]
        Hn = tab.U[k + 1] + J / tab.m[k + 1]
        for a in range(8):
            G_ = sum(Pi[a, b] * Hn[b] for b in range(8))
            W = _W(TRI, modes[a], s)
            np.testing.assert_allclose(tab.U[k, a], W.T @ G_ @ W, rtol=1e-11, atol=1e-13)
    assert tab.value0(X0) == pytest.approx(K + 1, rel=1e-12)


@pytest.mark.parametrize("x_init", ["normal", "uniform"])
def test_random_initial_state_moments(x_init):
    """m_k for random x0 is linear in E[x0 x0']: I = sum_i e_i e_i' (normal), I/12 + 11'/4."""
    model = jc.IIDModel(TRI, Q3)
    sched = SCHEDULES["periodic"]
    tab = guided_tables(model, sched, 4, x_init=x_init)
    basis = sum(jc.exact_second_moments(model, sched, np.eye(3)[i], 4).d2 for i in range(3))
    np.testing.assert_allclose(tab.m, basis if x_init == "normal" else basis / 12, rtol=1e-12)


def test_table_memory_refused_with_size():
    model = jc.MarkovModel(jc.complete(4), p=0.5, q=0.5)  # 12 edges: 4096 modes
    with pytest.raises(jc.ProblemTooLargeError, match=r"2\^\|E\| N\^2 = 101 \* 2\^12 \* 4\^2"):
        guided_tables(model, 1.0, 100, x0=np.arange(4.0), max_bytes=10**6)
    with pytest.raises(jc.ProblemTooLargeError, match=r"\(K\+1\) N\^2"):
        guided_tables(jc.IIDModel(jc.cycle(50), 0.5), 1.0, 100, x0=np.arange(50.0), max_bytes=8)


# ----------------------------------------------------------------------------- proposals
def test_iid_proposal_is_prior_times_value():
    model = jc.IIDModel(TRI, Q3)
    tab = guided_tables(model, 1.1, 2, x0=X0)
    H = tab.H[1]
    x = np.random.default_rng(0).normal(size=(3, 6))
    modes = _modes(3)
    P = np.prod(np.where(modes == 1, Q3, 1 - Q3), 1)
    total = np.zeros(6)

    @jax.jit  # one program for the 8 modes (op by op, every operation compiles on its own)
    def step(forced):
        return GE.iid_edges_step(
            jnp.asarray(x), jnp.asarray(H), 1.1, Q3, TRI.weights, TRI.src, TRI.dst, forced=forced
        )[1:]

    with jax.enable_x64(True):
        for t in range(8):
            lr, u = step(np.broadcast_to(modes[t].astype(bool)[:, None], (3, 6)))
            Qb = P[t] * np.exp(-np.asarray(lr))
            y = _W(TRI, modes[t], 1.1) @ x
            np.testing.assert_allclose(Qb, P[t] * np.einsum("it,ij,jt->t", y, H, y) / u, rtol=1e-12)
            total += Qb
    np.testing.assert_allclose(total, 1.0, rtol=1e-13)


def test_iid_proposal_on_a_graph_past_the_unrolled_size():
    """Past `UNROLL_EDGES` edges the proposal runs as a loop over the edges (with the rank-one
    update of `H y` applied one edge late): it is still `P(b) y^T H y / u` for every one of the
    2^E modes, and sums to 1."""
    E = GE.UNROLL_EDGES + 2
    g = jc.Graph(6, [(i, (i + 1) % 6) for i in range(6)] + [(0, 3), (4, 1), (2, 5), (5, 2)])
    assert g.num_edges == E
    rng = np.random.default_rng(1)
    q = rng.uniform(0.2, 0.8, size=E)
    model = jc.IIDModel(g, q)
    H = guided_tables(model, 0.6, 2, x0=rng.normal(size=6)).H[1]
    x = rng.normal(size=(6, 3))
    modes = _modes(E)  # (M, E)
    M = modes.shape[0]
    P = np.prod(np.where(modes == 1, q, 1 - q), 1)
    with jax.enable_x64(True):
        forced = jnp.asarray(np.repeat(modes.T, 3, axis=1), bool)  # (E, M * 3): mode-major
        xs = jnp.asarray(np.tile(x, (1, M)))
        # compiled (op by op, each operation of the loop would compile on its own)
        step = jax.jit(lambda xs, H, forced: GE.iid_edges_step(
            xs, H, 0.6, q, g.weights, g.src, g.dst, forced=forced))  # fmt: skip
        _, lr, u = step(xs, jnp.asarray(H), forced)
    Qb = P[:, None] * np.exp(-np.asarray(lr)).reshape(M, 3)
    y = np.einsum("mij,jt->mit", np.stack([_W(g, b, 0.6) for b in modes]), x)
    want = P[:, None] * np.einsum("mit,ij,mjt->mt", y, H, y) / np.asarray(u).reshape(M, 3)
    np.testing.assert_allclose(Qb, want, rtol=1e-11)
    np.testing.assert_allclose(Qb.sum(0), 1.0, rtol=1e-12)


def test_markov_proposal_sums_to_one():
    p, q = np.array([0.6, 0.3, 0.5]), np.array([0.9, 0.4, 0.7])
    model = jc.MarkovModel(TRI, p=p, q=q)
    tab = guided_tables(model, 1.1, 2, x0=X0)
    est = G.GuidedEstimator.build(model, tab, x0=X0)
    Pi = _markov_pi(p, q)
    x = np.random.default_rng(1).normal(size=(3, 5))
    prev = jnp.asarray([0, 3, 5, 7, 2], jnp.int32)
    tot = np.zeros(5)

    @jax.jit  # one program for the 8 modes (op by op, every operation compiles on its own)
    def step(forced):
        return GM.markov_modes_step(
            jnp.asarray(x), jnp.asarray(tab.U[1]), prev, jnp.asarray(est.P),
            jnp.asarray(est.init_modes), forced=forced,
        )[1]  # fmt: skip

    with jax.enable_x64(True):
        for t in range(8):
            lr = step(np.full((5,), t, np.int32))
            prior = Pi[np.asarray(prev), t]
            tot += prior * np.exp(-np.asarray(lr))
    np.testing.assert_allclose(tot, 1.0, rtol=1e-13)


# ------------------------------------------------------------- exact unbiasedness (no MC)
# The steps of the enumerations compiled with the step's inputs as arguments (op by op, every
# operation of a step would compile on its own at every shape).
@jax.jit
def _modes_lr(x, table, prev, P, init, forced, delta):
    return GM.markov_modes_step(x, table, prev, P, init, forced=forced, delta=delta)[1]


@functools.partial(jax.jit, static_argnames=("src", "dst"))
def _edges_lr(x, table, s, q, a, forced, delta, src, dst):
    return GE.iid_edges_step(x, table, s, q, a, np.array(src), np.array(dst), forced=forced,
                             delta=delta)[1]  # fmt: skip


def _enumerate(model, tab, x0, est):
    """All mode sequences of `tab.steps` steps, expanded breadth first: for each step k the
    states `x_k` (N, S_k), the proposal probability Q and the model probability P of each prefix,
    and the likelihood ratio the kernels carry (`exp` of the summed log-ratios)."""
    E = model.graph.num_edges
    M = 1 << E
    modes = _modes(E)
    K = tab.steps
    x = np.asarray(x0, float)[:, None]
    Pp = np.ones(1)
    Qp = np.ones(1)
    Lk = np.ones(1)
    prev = np.zeros(1, np.int64)
    out = [(x, Pp, Qp, Lk)]
    if model.kind == "markov":
        Pi = _markov_pi(np.asarray(model.p), np.asarray(model.q))
        mu = np.asarray(tab.init_modes)
    # every step evaluated on M^K columns (the prefixes so far repeated): one program per
    # step function for every step and case on the graph
    width = M**K
    edges = tuple(tuple(int(v) for v in a) for a in (model.graph.src, model.graph.dst))

    with jax.enable_x64(True):
        for k in range(K):
            S = x.shape[1]
            xr = np.repeat(x, M, axis=1)
            tr = np.tile(np.arange(M), S)
            cols = np.arange(width) % tr.size  # padding: the real columns first
            s = tab.step_sizes[k]
            delta = est.step_delta(k)
            if model.kind == "iid" and est.sampler == "modes":
                lr = _modes_lr(xr[:, cols], est.table[k], None, est.P, est.init_modes,
                               tr[cols].astype(np.int32), delta)  # fmt: skip
                pstep = np.prod(np.where(modes[tr] == 1, est.q, 1 - est.q), 1)
            elif model.kind == "iid":
                forced = modes[tr[cols]].T.astype(bool)
                lr = _edges_lr(xr[:, cols], est.table[k], s, est.q, est.a, forced, delta,
                               src=edges[0], dst=edges[1])  # fmt: skip
                pstep = np.prod(np.where(modes[tr] == 1, est.q, 1 - est.q), 1)
            else:
                pr = np.repeat(prev, M)
                prev_k = pr[cols].astype(np.int32) if k else None
                lr = _modes_lr(xr[:, cols], est.table[k], prev_k, est.P, est.init_modes,
                               tr[cols].astype(np.int32), delta)  # fmt: skip
                pstep = Pi[pr, tr] if k else mu[tr]
            lr = np.asarray(lr)[: tr.size]
            qstep = pstep * np.exp(-lr)
            x = np.stack([_W(model.graph, modes[t], s) @ xr[:, c] for c, t in enumerate(tr)], 1)
            Pp = np.repeat(Pp, M) * pstep
            Qp = np.repeat(Qp, M) * qstep
            Lk = np.repeat(Lk, M) * np.exp(lr)
            prev = tr
            out.append((x, Pp, Qp, Lk))
    return out


def _proposal_tables(model, tab, est):
    """The tables whose value function `est`'s proposal follows (`"terminal"`: the last step
    weighted more; otherwise `tab`)."""
    return GD.proposal_tables(host_params(model, "the guided estimator"), tab, est.defense_name)


def _deltas(est, k):
    """`(delta_0, delta_{k-1})` of `est`'s defensive terms (`delta_{-1} = delta_0`)."""
    if not est.steps:
        return 0.0, 0.0
    return est.step_delta(0), est.step_delta(max(k - 1, 0))


@pytest.mark.parametrize(
    ("kind", "sched", "target"),
    [
        ("iid-edges", "periodic", "all"),
        ("iid-edges", "exp", "last"),
        ("iid-modes", "uniform", "all"),
        ("iid-modes", "exp", "last"),
        ("markov", "periodic", "all"),
        ("markov", "exp", "all"),
        ("markov", "uniform", "last"),
    ],
)
def test_weighted_statistics_exactly_unbiased(kind, sched, target):
    """sum over all sequences of Q * L * f(x_k) equals sum of P * f(x_k) and the exact m_k."""
    if kind.startswith("iid"):
        model = jc.IIDModel(TRI, Q3)
    else:
        model = jc.MarkovModel(TRI, p=[0.6, 0.3, 0.5], q=[0.9, 0.4, 0.7])
    K = 3
    tab = guided_tables(model, SCHEDULES[sched], K, x0=X0, target=target)
    sampler = kind.split("-")[1] if kind.startswith("iid") else None
    est = G.GuidedEstimator.build(model, tab, x0=X0, sampler=sampler)
    ptab = _proposal_tables(model, tab, est)
    V0 = ptab.value0(X0)
    for k, (x, P, Q, L) in enumerate(_enumerate(model, tab, X0, est)):
        assert Q.sum() == pytest.approx(1.0, rel=1e-12)
        np.testing.assert_allclose(Q * L, P, rtol=1e-10, atol=1e-300)
        f = _stats(x)
        for name in ("d2", "X", "X2", "above"):
            guided = np.sum(Q * L * f[name])
            truth = np.sum(P * f[name])
            assert guided == pytest.approx(truth, rel=1e-10), (k, name)
        assert np.sum(Q * L * f["d2"]) == pytest.approx(tab.m[k], rel=1e-10)
        # the bound, per term, with the (non-increasing) defensive terms delta_k and the value
        # function V the proposal follows (its weights w_k >= 1 / m_k):
        # L_k (||d(k)||^2 / m_k + delta_{k-1}) <= L_k (V_k(x_k) + delta_{k-1}) <= V_0 + delta_0
        d0, dl = _deltas(est, k)
        if target == "all":
            lhs = L[Q > 0] * (f["d2"][Q > 0] / tab.m[k] + dl)
            assert np.all(lhs <= (V0 + d0) * (1 + 1e-9))
        if model.kind == "iid" and target == "all":
            Vk = np.einsum("it,ij,jt->t", x, ptab.H[k], x)
            assert np.all(L[Q > 0] * (Vk[Q > 0] + dl) <= (V0 + d0) * (1 + 1e-9))
        if target == "last" and k == K:  # zero variance: every term equals m_K
            np.testing.assert_allclose(L[Q > 0] * f["d2"][Q > 0], tab.m[K], rtol=1e-9)


def test_unbiased_conditional_on_random_initial_states():
    """Random x0: the tables use E[x0 x0'] = I; conditional on each x0 the weighted sums over
    all sequences equal the conditional exact moments (so the estimator is unbiased)."""
    model = jc.IIDModel(TRI, Q3)
    tab = guided_tables(model, SCHEDULES["periodic"], 3, x_init="normal")
    est = G.GuidedEstimator.build(model, tab, x_init="normal", sampler="edges")
    for x0 in np.random.default_rng(3).normal(size=(3, 3)):
        ref = jc.exact_second_moments(model, SCHEDULES["periodic"], x0, 3).d2
        for k, (x, _, Q, L) in enumerate(_enumerate(model, tab, x0, est)):
            assert np.sum(Q * L * _stats(x)["d2"]) == pytest.approx(ref[k], rel=1e-10)
            Vk = np.einsum("it,ij,jt->t", x, tab.H[k], x)
            bound = (tab.value0(x0) + est.delta) * (1 + 1e-9)
            assert np.all(L[Q > 0] * (Vk[Q > 0] + est.delta) <= bound)


# ------------------------------------------------------------------ sampled paths (tile)
def _model(kind):
    g = jc.paper4()
    return jc.IIDModel(g, 0.5) if kind.startswith("iid") else jc.MarkovModel(g, p=0.6, q=0.9)


#: Steps and paths of the sampled tiles below: one compiled tile program per sampler and
#: defensive scheme, shared by the tests.
TILE_K, TILE_PATHS = 30, 2048


def _tile(model, sched, K, paths, seed=0, sampler=None, delta=None, defense=None, **kw):
    x0 = kw.pop("x0", np.array([5.0, 2.0, 1.0, 1.0]))
    tab = guided_tables(model, sched, K, x0=x0, **kw)
    if sampler is None and model.kind == "iid":
        sampler = "edges"
    est = G.GuidedEstimator.build(
        model, tab, x0=x0, dtype=jnp.float64, sampler=sampler, delta=delta, defense=defense
    )
    return tab, est, GH.run_tile(est, seed, paths)


@pytest.mark.parametrize("kind", ["iid-edges", "iid-modes", "markov"])
def test_sampled_likelihood_ratio_matches_proposal(kind):
    """The log-ratio a sampled path carries is that of its own draws under the exact proposal
    (quantised thresholds change it by at most ~2^-32 relative per draw); both i.i.d. samplers
    draw from the same proposal, so the edge-by-edge kernel evaluates either one's draws."""
    g = jc.paper4()
    model = _model(kind)
    sampler = kind.split("-")[1] if kind.startswith("iid") else None
    tab, est, (obs, lw, xs, modes) = _tile(model, 1.14, 6, 64, sampler=sampler)
    ptab = _proposal_tables(model, tab, est)  # the value function the proposal follows

    # the steps compiled, one program for all steps (op by op, every operation compiles alone)
    @jax.jit
    def edges_step(x, H, s, mode, delta):
        b = GM.mode_bits(mode, g.num_edges)
        return GE.iid_edges_step(x, H, s, est.q, est.a, g.src, g.dst, forced=b, delta=delta)[1]

    @jax.jit
    def modes_step(x, U, prev, mode, delta):
        P_, init = jnp.asarray(est.P), jnp.asarray(est.init_modes)
        return GM.markov_modes_step(x, U, prev, P_, init, forced=mode, delta=delta)[1]

    with jax.enable_x64(True):
        acc = np.zeros(64)
        for k in range(6):
            x = xs[k]
            if model.kind == "iid":
                lr = edges_step(x, ptab.H[k + 1], tab.step_sizes[k], modes[k], est.step_delta(k))
            else:
                prev = modes[k - 1] if k else None
                lr = modes_step(x, ptab.U[k], prev, modes[k], est.step_delta(k))
            acc += np.asarray(lr)
            np.testing.assert_allclose(lw[k + 1], acc, rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind", ["iid-edges", "iid-modes", "markov"])
def test_bound_on_every_sampled_path(kind):
    """L_k ||d(k)||^2 <= V_0 m_k = (K+1) m_k on every path and step (and L_k V_k <= V_0)."""
    model = _model(kind)
    K = TILE_K
    sampler = kind.split("-")[1] if kind.startswith("iid") else None
    for delta, defense in ((0.0, None), (None, "constant"), (None, "decay"), (None, None)):
        tab, est, (obs, lw, xs, _) = _tile(
            model, 1.14, K, TILE_PATHS, sampler=sampler, delta=delta, defense=defense
        )
        L = np.exp(lw)
        # delta_{k-1} per row k (delta_{-1} = delta_0): non-increasing, as the bound needs
        dk = np.array([_deltas(est, k)[1] for k in range(K + 1)])[:, None]
        d0 = est.step_delta(0)
        assert np.all(np.diff(dk[:, 0]) <= 0)
        if est.defense_name in ("decay", "terminal"):
            assert dk[-1, 0] < dk[1, 0]
        if delta is None and defense is None:  # the defaults
            want = {"edges": "none", "modes": "terminal", None: "decay"}[sampler]
            assert est.defense_name == want
        # V the value function the proposal follows: V_0 = K + 1 (the cumulative target) or
        # K + TERMINAL ("terminal": the last step weighted TERMINAL times)
        ptab = _proposal_tables(model, tab, est)
        V0 = ptab.value0(np.array([5.0, 2.0, 1.0, 1.0]))
        last = GD.TERMINAL if est.defense_name == "terminal" else 1.0
        assert V0 == pytest.approx(K + last, rel=1e-9)
        # L_k (c_k(x_k) + delta_{k-1}) <= V_0 + delta_0, so L_k <= (V_0 + delta_0) / delta_{k-1}
        assert np.all(obs["d2"] / tab.m[:, None] + dk * L <= (V0 + d0) * (1 + 1e-9))
        if d0:
            assert np.all(L * dk <= (V0 + d0) * (1 + 1e-9))
        if model.kind == "iid":
            Vk = np.einsum("kit,kij,kjt->kt", xs, ptab.H, xs)
            assert np.all(L * (Vk + dk) <= (V0 + d0) * (1 + 1e-9))


def test_last_step_target_has_zero_variance():
    model = jc.IIDModel(jc.paper4(), 0.5)
    K = TILE_K
    tab, est, (obs, *_) = _tile(model, 1.14, K, TILE_PATHS, target="last")
    # exact up to the uint32 quantisation of the proposal's thresholds (~2^-32 relative per
    # draw, 120 draws per path here) and float64 rounding
    np.testing.assert_allclose(obs["d2"][K], tab.m[K], rtol=1e-6)
    assert np.std(obs["d2"][K]) / tab.m[K] < 1e-7


@pytest.mark.parametrize("kind", ["iid-edges", "iid-modes", "markov"])
@pytest.mark.parametrize("tau", [1.0, 1.14])
def test_sampled_estimates_agree_with_exact(kind, tau):
    """2048 paths, K = 30: every step's z-score against the exact m_k is within 4.5 (the
    maximum of 30 correlated N(0, 1) scores exceeds 4.5 with probability < 2e-4), and the
    relative standard error at k = 30 is below 5% (plain Monte Carlo: far larger)."""
    model = _model(kind)
    K = TILE_K
    sampler = kind.split("-")[1] if kind.startswith("iid") else None
    tab, est, (obs, *_) = _tile(model, tau, K, TILE_PATHS, seed=11, sampler=sampler)
    acc = GMo.GuidedMoments(K)
    acc.merge(
        {
            n: obs[n].sum(1, keepdims=True) if op == "sum" else obs[n].max(1, keepdims=True)
            for n, op in GMo.GUIDED_COLUMNS
        },
        np.array([TILE_PATHS]),
    )
    out = acc.summary(TILE_PATHS)
    assert out["se_d2"][0] == 0.0 and out["mean_d2"][0] == pytest.approx(tab.m[0], rel=1e-12)
    z = (out["mean_d2"][1:] - tab.m[1:]) / out["se_d2"][1:]
    assert np.all(np.abs(z) < 4.5), z
    assert out["se_d2"][K] / out["mean_d2"][K] < 0.05
    assert out["ess"][0] == pytest.approx(TILE_PATHS)


# ------------------------------------------------------------------ coverage (an error bar)
def _replicates(kind, tau, R, n, K=50, seed=1, defense=None):
    """R independent replicates of n paths of the guided estimate of E||d(k)||^2, k = 1..K
    (`guided_harness.replicate_d2`): `(mean, se, exact)`, the first two shape `(K, R)`."""
    model = _model(kind)
    x0 = np.array([5.0, 2.0, 1.0, 1.0])
    tab = guided_tables(model, tau, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, defense=defense)
    mean, se = GH.replicate_d2(est, seed, R, n)
    return mean, se, tab.m[1:, None]


def _coverage(mean, se, exact, se_factor=1.0):
    """Per-step coverage of the 95% interval `mean +- 1.96 se_factor se`."""
    return (np.abs(mean - exact) <= 1.96 * se_factor * se).mean(1)


#: Replicates of the coverage test: a step's coverage estimate has sd 0.010 at 0.93.
COVERAGE_REPLICATES = 600
#: Every step: at most 10% of the replicates miss. A step that truly covers 0.93 has more than
#: 60 misses of 600 with binomial probability 0.0025 (the defaults' lowest per-step coverage over
#: 1000 replicates is in benchmarks/results/estimators.json); the seeds are fixed, so a pass is
#: reproducible. The interval without a defensive term (`defense="none"`) and an interval 15%
#: too narrow fall below it.
COVERAGE_MIN = 0.90


def _check_coverage(cov):
    assert cov.min() >= COVERAGE_MIN, (cov.min(), int(cov.argmin()) + 1, cov)
    # the mean over the steps (50 correlated estimates, sd about 0.004): within 0.02 of 0.95
    assert abs(cov.mean() - 0.95) <= 0.02, cov.mean()


@pytest.mark.parametrize(("kind", "tau"), [("iid-modes", 1.14), ("markov", 1.0)])
def test_guided_interval_coverage(kind, tau):
    """The default scheme passes; the same replicates with a standard error 15% too small
    fail the same check (the check can tell a wrong interval)."""
    reps = _replicates(kind, tau, R=COVERAGE_REPLICATES, n=512)
    _check_coverage(_coverage(*reps))
    with pytest.raises(AssertionError):
        _check_coverage(_coverage(*reps, se_factor=0.85))


def test_guided_interval_coverage_nodes_default():
    """The sampler the default takes past the small-graph bound (`"nodes"`, i.i.d. cycle:14,
    q = 0.6, tau = 1.2 where E||d(k)||^2 grows): the same per-step coverage check."""
    model = jc.IIDModel(jc.cycle(14), 0.6)
    x0 = np.arange(14.0)
    tab = guided_tables(model, 1.2, 50, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0)
    assert est.sampler == "nodes"
    mean, se = GH.replicate_d2(est, 2, COVERAGE_REPLICATES, 512)
    cov = _coverage(mean, se, tab.m[1:, None])
    _check_coverage(cov)
    with pytest.raises(AssertionError):
        _check_coverage(_coverage(mean, se, tab.m[1:, None], se_factor=0.85))


def test_coverage_check_fails_without_the_defensive_term():
    reps = _replicates("markov", 1.0, R=COVERAGE_REPLICATES, n=512, defense="none")
    with pytest.raises(AssertionError):
        _check_coverage(_coverage(*reps))


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("JAXCONS_SLOW"), reason="slow: set JAXCONS_SLOW=1")
@pytest.mark.parametrize("kind", ["iid-modes", "iid-edges", "markov"])
@pytest.mark.parametrize("tau", [1.0, 1.14])
def test_guided_interval_coverage_slow(kind, tau):
    _check_coverage(_coverage(*_replicates(kind, tau, R=COVERAGE_REPLICATES, n=1024, seed=5)))


# -------------------------------------------------------- through simulate(): invariances
#: The run of the simulate tests: 9000 paths are two tiles of 8192, one chunk by default.
SIM_PATHS = 9000


def _sim(**kw):
    base = dict(paths=SIM_PATHS, steps=20, seed=3, progress=False, estimator="guided")
    base.update(kw)
    return jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.14, [5.0, 2.0, 1.0, 1.0], **base)


def test_simulate_guided_result_and_chunk_invariance():
    one = jax.devices()[:1]  # one device: chunks of one and of two tiles
    b = _sim(chunk_size=1024, devices=one)
    a = _sim(devices=one)
    assert b.metadata["chunk_size"] != a.metadata["chunk_size"]
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "ess"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    assert a.estimator == "guided" and a.metadata["estimator"] == "guided"
    np.testing.assert_allclose(
        a.exact_d2,
        jc.exact_second_moments(jc.IIDModel(jc.paper4(), 0.5), 1.14, [5.0, 2.0, 1.0, 1.0], 20).d2,
        rtol=1e-12,
    )
    assert np.all(np.abs(a.z_d2) < 4.5) and a.first_untrusted_step is None
    assert a.ess[0] == pytest.approx(SIM_PATHS) and np.all(a.ess > 0)
    d = a.to_dict()
    assert d["metadata"]["estimator"] == "guided"


def test_guided_on_a_graph_past_the_row_by_row_update(monkeypatch):
    """More than `CONSENSUS_UNROLL_NODES` nodes: the guided paths take the gather/segment-sum
    consensus update; it adds in the same order as the row-by-row update (the same bits) and
    the estimates agree with the exact moments. Float64 states: with float32 states the nodes
    sampler (the default here) takes its proposal's own update instead."""
    forms = []
    real = G.consensus_step

    def spy(*args, **kw):
        forms.append(kw.get("unroll"))
        return real(*args, **kw)

    monkeypatch.setattr(G, "consensus_step", spy)
    # just past the bound: the row-by-row program grows with the nodes
    n = G.CONSENSUS_UNROLL_NODES + 1
    model = jc.IIDModel(jc.cycle(n), 0.7)
    kw = dict(paths=2000, steps=15, seed=5, progress=False, estimator="guided", dtype=jnp.float64)
    assert model.graph.n > G.CONSENSUS_UNROLL_NODES
    # the spy sees a trace, not a cached program: the engine's programs are built anew (the rest
    # of JAX's caches, which later tests use, are kept)
    engine_core._runner.cache_clear()
    seg = jc.simulate(model, 1.0, np.arange(float(n)), **kw)
    assert forms and set(forms) == {False}
    forms.clear()
    # the form is a static field chosen by build(): a new choice is a new program, no cache
    # clearing needed
    monkeypatch.setattr(G, "CONSENSUS_UNROLL_NODES", 64)
    rows = jc.simulate(model, 1.0, np.arange(float(n)), **kw)
    assert forms and set(forms) == {True}
    for name in ("mean_X", "mean_X2", "mean_d2", "se_d2"):
        np.testing.assert_array_equal(getattr(seg, name), getattr(rows, name))
    assert np.all(np.abs(seg.z_d2) < 4.5) and seg.first_untrusted_step is None


def test_simulate_estimator_choice_and_refusals():
    plain = _sim(estimator="plain", paths=600, steps=40)
    assert plain.estimator == "plain" and plain.exact_d2 is not None
    assert plain.se_d2_exact is not None and plain.first_untrusted_step is not None
    assert any("--estimator guided" in w for w in plain.warnings)
    auto = _sim(estimator="auto")  # the program of the runs above
    assert auto.estimator == "guided" and any("auto" in w for w in auto.warnings)
    kept = _sim(estimator="auto", paths=600, keep_paths=2)
    assert kept.estimator == "plain" and any("keep_paths" in w for w in kept.warnings)
    with pytest.raises(jc.InputError, match="estimator='guided' cannot run here: keep_paths"):
        _sim(keep_paths=2, paths=600)
    with pytest.raises(jc.InputError, match="estimator must be one of"):
        _sim(estimator="fancy")


def test_simulate_guided_device_count_invariance(tmp_path):
    """1 versus 2 host devices, a tile each: the same bits (subprocess, the device count is fixed
    at start)."""
    import json
    import subprocess
    import sys

    code = (
        "import json, numpy as np, jaxcons as jc\n"
        "r = jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.14, [5.0, 2.0, 1.0, 1.0],"
        f" paths={SIM_PATHS}, steps=20, seed=3, progress=False, estimator='guided')\n"
        "print(json.dumps([r.mean_d2.tolist(), r.se_d2.tolist(), r.mean_X2.tolist(),"
        " r.metadata['devices']]))\n"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    mean_d2, se_d2, mean_X2, devices = json.loads(out.stdout.strip().splitlines()[-1])
    assert devices == 2
    one = _sim(devices=jax.devices()[:1])  # the test process may hold several host devices
    # (the program of the chunk-invariance test)
    assert one.metadata["devices"] == 1
    assert mean_d2 == one.mean_d2.tolist() and se_d2 == one.se_d2.tolist()
    assert mean_X2 == one.mean_X2.tolist()
