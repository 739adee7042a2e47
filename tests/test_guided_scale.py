"""The grouped i.i.d. proposal (`proposals.iid_grouped_step`) against the truth.

Truth first: its law `Q(b | x)` against `P(b) V(W_b x) / E_P[V]` enumerated over all `2^|E|`
edge subsets (it sums to 1), and against the edge-by-edge proposal (the same law, edge for
edge); the log-ratio a sampled path carries against the proposal's quantised probabilities
recomputed in NumPy; exact unbiasedness of every weighted statistic as a sum over all edge
sequences; and through `simulate`: agreement with the exact moments and bitwise invariance to
the chunk size and the device count.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons._estimators import guided as G
from jaxcons._estimators import proposals as P
from jaxcons._estimators.tables import guided_tables

# 6 nodes, 11 edges, in-degrees 0..3 (node 0 has none): blocks, nodes without edges, nodes
# with several edges
G6 = jc.Graph(
    6,
    [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 1), (0, 3), (4, 1), (2, 5), (1, 3), (4, 3)],
    weights=[1.0, 0.7, 1.3, 0.9, 1.1, 0.8, 1.2, 0.6, 1.0, 1.4, 0.5],
)
LAYOUTS = [P.GROUP_BLOCK, 1, 2, 4]


def _modes(E):
    return np.array(list(itertools.product([0, 1], repeat=E)), dtype=np.int64)


def _W(graph, mode, s):
    return np.eye(graph.n) - s * np.tensordot(mode, edge_laplacians_np(graph), 1)


def _setup(seed=1, cols=3):
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.15, 0.85, size=G6.num_edges)
    model = jc.IIDModel(G6, q)
    H = guided_tables(model, 0.6, 2, x0=rng.normal(size=6)).H[1]
    return q, H, rng.normal(size=(6, cols))


def test_layout_covers_every_edge_once_by_destination():
    for B in LAYOUTS:
        lay = P.group_layout(G6.n, G6.dst, B)
        flat = lay.edge.reshape(-1)
        E = G6.num_edges
        assert sorted(flat[flat < E].tolist()) == list(range(E))
        np.testing.assert_array_equal(flat[lay.pos], np.arange(E))
        for j in range(lay.blocks):
            es = lay.edge[j][lay.edge[j] < E]
            d = np.asarray(G6.dst)[es]
            assert np.all(d // lay.block == j) and np.all(np.diff(d) >= 0)
            np.testing.assert_array_equal(lay.local[j][: es.size], d % lay.block)
            first = np.concatenate([[True], d[1:] != d[:-1]])[: es.size]
            np.testing.assert_array_equal(lay.first[j][: es.size], first)


@pytest.mark.parametrize("block", LAYOUTS)
@pytest.mark.parametrize("gemm", ["float64", "float32"])
def test_grouped_law_is_prior_times_value_over_all_subsets(block, gemm):
    """For every one of the 2^11 edge subsets b: Q(b | x) = P(b) V(W_b x) / E_P[V(W_b x)] (the
    normaliser returned is E_P[V]); the law sums to 1; with float32 matrix products Q is still
    a law (each edge drawn from a Bernoulli) and close to the exact one."""
    q, H, x = _setup()
    E = G6.num_edges
    modes = _modes(E)
    M = modes.shape[0]
    Pb = np.prod(np.where(modes == 1, q, 1 - q), 1)
    y = np.einsum("mij,jt->mit", np.stack([_W(G6, b, 0.6) for b in modes]), x)
    V = np.einsum("mit,ij,mjt->mt", y, H, y)  # (M, 3)
    u_true = np.einsum("m,mt->t", Pb, V)
    lay = P.group_layout(G6.n, G6.dst, block)
    with jax.enable_x64(True):
        forced = jnp.asarray(np.repeat(modes.T, 3, axis=1), bool)  # (E, M*3), mode-major
        xs = jnp.asarray(np.tile(x, (1, M)))
        b, lr, u = P.iid_grouped_step(xs, jnp.asarray(H), 0.6, q, G6.weights, G6.src, G6.dst,
                                      forced=forced, layout=lay, gemm_dtype=jnp.dtype(gemm))  # fmt: skip
    np.testing.assert_array_equal(np.asarray(b), np.asarray(forced))
    Q = Pb[:, None] * np.exp(-np.asarray(lr)).reshape(M, 3)
    np.testing.assert_allclose(Q.sum(0), 1.0, rtol=1e-12)
    tol = 1e-11 if gemm == "float64" else 1e-5
    np.testing.assert_allclose(Q, Pb[:, None] * V / u_true, rtol=tol)
    np.testing.assert_allclose(np.asarray(u).reshape(M, 3), np.broadcast_to(u_true, (M, 3)),
                               rtol=1e-12 if gemm == "float64" else 1e-6)  # fmt: skip


def test_grouped_and_edge_by_edge_proposals_have_the_same_law():
    """Edge for edge: the same Q(b | x) for every subset b (the draw order differs, the law
    does not), also with a defensive constant."""
    q, H, x = _setup(seed=4, cols=2)
    modes = _modes(G6.num_edges)
    M = modes.shape[0]
    with jax.enable_x64(True):
        forced = jnp.asarray(np.repeat(modes.T, 2, axis=1), bool)
        xs = jnp.asarray(np.tile(x, (1, M)))
        for delta in (0.0, 3.0):
            _, lr_e, u_e = G.iid_edges_step(xs, jnp.asarray(H), 0.8, q, G6.weights, G6.src,
                                            G6.dst, forced=forced, delta=delta)  # fmt: skip
            _, lr_g, u_g = P.iid_grouped_step(xs, jnp.asarray(H), 0.8, q, G6.weights, G6.src,
                                              G6.dst, forced=forced, delta=delta,
                                              layout=P.group_layout(6, G6.dst, 2))  # fmt: skip
            np.testing.assert_allclose(np.exp(-np.asarray(lr_g)), np.exp(-np.asarray(lr_e)),
                                       rtol=1e-11)  # fmt: skip
            np.testing.assert_allclose(np.asarray(u_g), np.asarray(u_e), rtol=1e-12)


def test_sampled_ratio_uses_the_quantised_probabilities():
    """A sampled draw: the bits are `word < floor(p 2^32)` edge after edge in the layout's
    order, and the log-ratio is `sum log(P / Qhat)` with `Qhat` the quantised probabilities
    actually used, recomputed here in NumPy from the exact conditional law."""
    q, H, x = _setup(seed=2, cols=5)
    E = G6.num_edges
    s = 0.7
    words = np.random.default_rng(7).integers(0, 2**32, size=(E, 5), dtype=np.uint32)
    lay = P.group_layout(6, G6.dst, 2)
    with jax.enable_x64(True):
        b, lr, _ = P.iid_grouped_step(jnp.asarray(x), jnp.asarray(H), s, q, G6.weights, G6.src,
                                      G6.dst, words=jnp.asarray(words), layout=lay)  # fmt: skip
    b = np.asarray(b)
    Le = edge_laplacians_np(G6)
    order = [e for e in lay.edge.reshape(-1) if e < E]
    for t in range(5):
        fixed: dict[int, int] = {}
        want = 0.0
        for e in order:  # E[V | fixed bits], the remaining bits at their prior (enumerated)
            rest = [f for f in range(E) if f not in fixed and f != e]
            g = []
            for be in (0, 1):
                tot = 0.0
                for bits in itertools.product([0, 1], repeat=len(rest)):
                    m = np.zeros(E)
                    for f, v in fixed.items():
                        m[f] = v
                    m[e] = be
                    m[rest] = bits
                    pr = np.prod([q[f] if m[f] else 1 - q[f] for f in rest])
                    y = (np.eye(6) - s * np.tensordot(m, Le, 1)) @ x[:, t]
                    tot += pr * y @ H @ y
                g.append(tot)
            p1 = q[e] * g[1] / (q[e] * g[1] + (1 - q[e]) * g[0])
            thr = np.floor(p1 * 2.0**32)
            on = int(words[e, t] < thr)
            assert on == b[e, t]
            qhat = thr / 2.0**32 if on else 1 - thr / 2.0**32
            want += np.log(q[e] if on else 1 - q[e]) - np.log(qhat)
            fixed[e] = on
        assert np.asarray(lr)[t] == pytest.approx(want, rel=1e-11, abs=1e-12)


# ------------------------------------------------------------- exact unbiasedness (no MC)
TRI = jc.Graph(3, [(0, 1), (1, 2), (2, 0), (0, 2)], weights=[1.0, 0.7, 1.3, 0.9])


@pytest.mark.parametrize("block", [1, 2, P.GROUP_BLOCK])
@pytest.mark.parametrize("sched", [jc.Schedule([0.7, 1.3]), jc.Schedule([0.8, 1.6], variant="exp")])
def test_grouped_weighted_statistics_exactly_unbiased(block, sched, monkeypatch):
    """Every edge sequence of 3 steps: sum Q L f(x_k) = sum P f(x_k) for d2, X, X^2 and the
    indicator of X > eps, and sum Q L ||d(k)||^2 = m_k (the exact recursion); the float32
    table the estimator reads is used as is (any table leaves the estimator unbiased)."""
    monkeypatch.setattr(P, "GROUP_BLOCK", block)
    q = np.array([0.3, 0.6, 0.8, 0.45])
    x0 = np.array([1.0, -2.0, 0.5])
    model = jc.IIDModel(TRI, q)
    K = 3
    tab = guided_tables(model, sched, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, sampler="grouped")
    assert est.table.dtype == np.float32
    E = TRI.num_edges
    modes = _modes(E)
    M = modes.shape[0]
    x = x0[:, None]
    Pp, Qp, Lk = np.ones(1), np.ones(1), np.ones(1)
    lay = P.group_layout(3, TRI.dst, block)
    with jax.enable_x64(True):
        for k in range(K + 1):
            d = x - x.mean(0)
            X = x.max(0) - x.min(0)
            f = {"d2": (d * d).sum(0), "X": X, "X2": X * X, "above": (X > 1e-6) * 1.0}
            assert Qp.sum() == pytest.approx(1.0, rel=1e-12)
            np.testing.assert_allclose(Qp * Lk, Pp, rtol=1e-10, atol=1e-300)
            for name, v in f.items():
                assert np.sum(Qp * Lk * v) == pytest.approx(np.sum(Pp * v), rel=1e-10)
            assert np.sum(Qp * Lk * f["d2"]) == pytest.approx(tab.m[k], rel=1e-10)
            if k == K:
                break
            S = x.shape[1]
            xr = np.repeat(x, M, axis=1)
            tr = np.tile(np.arange(M), S)
            s = tab.step_sizes[k]
            _, lr, _ = P.iid_grouped_step(
                jnp.asarray(xr), jnp.asarray(est.table[k]), s, q, TRI.weights, TRI.src, TRI.dst,
                forced=jnp.asarray(modes[tr].T.astype(bool)), layout=lay,
                gemm_dtype=jnp.float32,
            )  # fmt: skip
            lr = np.asarray(lr)
            pstep = np.prod(np.where(modes[tr] == 1, q, 1 - q), 1)
            x = np.stack([_W(TRI, modes[t], s) @ xr[:, c] for c, t in enumerate(tr)], 1)
            Pp = np.repeat(Pp, M) * pstep
            Qp = np.repeat(Qp, M) * pstep * np.exp(-lr)
            Lk = np.repeat(Lk, M) * np.exp(lr)


# ----------------------------------------------------------------- sampled paths, simulate
def _er20():
    rng = np.random.default_rng(11)
    edges = [(j, i) for i in range(20) for j in range(20) if i != j and rng.random() < 0.12]
    return jc.Graph(20, edges)


def test_sampled_tile_ratio_matches_the_exact_proposal():
    """A tile of sampled paths (float32 table): each step's bits take x_k to x_{k+1}, and the
    log-ratio each path carries is that of its own draws under the exact float64 proposal
    (the edge-by-edge one), to the float32 table's rounding and the quantisation."""
    from jaxcons._engine.rng import Threefry, seed_key_words

    g = _er20()
    model = jc.IIDModel(g, 0.7)
    x0 = np.arange(20.0)
    K = 8
    tab = guided_tables(model, 0.25, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, dtype=jnp.float64, sampler="grouped")
    obs, lw, xs, _ = G.run_tile(est, 3, 256)
    assert np.all(np.isfinite(lw))
    rng = Threefry(20)
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(3), jnp.uint32)
        idx = jnp.arange(256, dtype=jnp.uint32)
        acc = np.zeros(256)
        for k in range(K):
            x = jnp.asarray(xs[k])
            words, _ = rng.word_array(None, key, idx, jnp.uint32(k), g.num_edges)
            b, _, _ = P.iid_grouped_step(x, jnp.asarray(est.table[k]), tab.step_sizes[k], est.q,
                                         est.a, g.src, g.dst, words=words,
                                         gemm_dtype=jnp.float32)  # fmt: skip
            W = np.eye(20)[None] - tab.step_sizes[k] * np.einsum(
                "et,eij->tij", np.asarray(b, float), edge_laplacians_np(g)
            )
            np.testing.assert_allclose(xs[k + 1], np.einsum("tij,jt->it", W, xs[k]), rtol=1e-12,
                                       atol=1e-9)  # fmt: skip
            _, lr, _ = G.iid_edges_step(x, jnp.asarray(tab.H[k + 1]), tab.step_sizes[k], est.q,
                                        est.a, g.src, g.dst, forced=b)  # fmt: skip
            acc += np.asarray(lr)
            np.testing.assert_allclose(lw[k + 1], acc, rtol=0, atol=1e-4)


def _sim(model, **kw):
    base = dict(paths=3000, steps=25, seed=3, progress=False, estimator="guided")
    base.update(kw)
    return jc.simulate(model, 0.25, np.arange(20.0), **base)


def test_simulate_grouped_agrees_with_exact_and_is_chunk_invariant(monkeypatch):
    monkeypatch.setattr(G, "GROUPED_MIN_NODES", 16)
    model = jc.IIDModel(_er20(), 0.7)
    # tiles of 1024 paths (the bound scales with the edges): chunks of one and of three tiles
    monkeypatch.setattr(G, "GROUPED_TILE_ENTRIES", 1024 * model.graph.num_edges)
    seen = []
    real = P.iid_grouped_step

    def spy(*a, **k):
        seen.append(True)
        return real(*a, **k)

    monkeypatch.setattr(G, "iid_grouped_step", spy)
    one = jax.devices()[:1]
    a = _sim(model, devices=one)
    assert seen, "the grouped sampler did not run"
    b = _sim(model, devices=one, chunk_size=1024)
    assert a.metadata["tile"] == 1024 and a.metadata["chunk_size"] != b.metadata["chunk_size"]
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "ess"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    ref = jc.exact_second_moments(model, 0.25, np.arange(20.0), 25).d2
    np.testing.assert_allclose(a.exact_d2, ref, rtol=1e-12)
    assert np.all(np.abs(a.z_d2) < 4.5)


def test_simulate_grouped_device_count_invariance():
    """1 versus 2 host devices (subprocess): the same bits."""
    code = (
        "import json, numpy as np, jaxcons as jc\n"
        "from jaxcons._estimators import guided as G\n"
        "G.GROUPED_MIN_NODES = 16\n"
        "rng = np.random.default_rng(11)\n"
        "edges = [(j, i) for i in range(20) for j in range(20) if i != j and rng.random() < 0.12]\n"
        "m = jc.IIDModel(jc.Graph(20, edges), 0.7)\n"
        "r = jc.simulate(m, 0.25, np.arange(20.0), paths=3000, steps=25, seed=3,"
        " progress=False, estimator='guided')\n"
        "print(json.dumps([r.mean_d2.tolist(), r.se_d2.tolist(), r.metadata['devices']]))\n"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=300)  # fmt: skip
    mean_d2, se_d2, devices = json.loads(out.stdout.strip().splitlines()[-1])
    assert devices == 2
    G.GROUPED_MIN_NODES, old = 16, G.GROUPED_MIN_NODES
    try:
        one = _sim(jc.IIDModel(_er20(), 0.7), devices=jax.devices()[:1])
    finally:
        G.GROUPED_MIN_NODES = old
    assert mean_d2 == one.mean_d2.tolist() and se_d2 == one.se_d2.tolist()


def test_grouped_tile_bound_depends_on_the_graph_only():
    g = _er20()
    model = jc.IIDModel(g, 0.7)
    tab = guided_tables(model, 0.25, 3, x0=np.arange(20.0))
    est = G.GuidedEstimator.build(model, tab, x0=np.arange(20.0), sampler="grouped")
    lo, hi = est.tile_bounds()
    assert hi * g.num_edges <= max(G.GROUPED_TILE_ENTRIES, lo * g.num_edges)
    assert hi & (hi - 1) == 0


# --------------------------------------------------- choices that depend on the arguments only
def test_auto_choice_does_not_depend_on_free_memory(monkeypatch):
    """`guided_feasible` (what `estimator="auto"` asks) compares the table with the fixed
    `TABLE_BUDGET_BYTES`: the same answer whatever the free memory reads; past the budget it
    refuses in every case."""
    from jaxcons._estimators import tables as T
    from jaxcons._spectral import memory as O

    model = jc.IIDModel(jc.cycle(100), 0.5)
    x0 = np.arange(100.0)
    steps = 6000  # (2K+1) N^2 float64: about 0.9 GiB, inside the budget
    need = T.table_bytes(T.guided_tables_type(model), 100, 100, steps)
    assert 0.5 * 2**30 < need < T.TABLE_BUDGET_BYTES
    answers = []
    for free in (2**40, 3 << 30, 1 << 30, 1 << 20):
        monkeypatch.setattr(T, "available_bytes", lambda free=free: free)
        monkeypatch.setattr(O, "available_bytes", lambda free=free: free)
        answers.append(G.guided_feasible(model, steps, keep=0, x_init="fixed", x0=x0))
        big = G.guided_feasible(model, 40 * steps, keep=0, x_init="fixed", x0=x0)
        assert big is not None and "TABLE_BUDGET_BYTES" in big
    assert answers == [None] * 4


def test_lack_of_memory_is_an_error_that_says_what_is_needed(monkeypatch):
    from jaxcons._estimators import tables as T

    model = jc.IIDModel(jc.paper4(), 0.5)
    monkeypatch.setattr(T, "available_bytes", lambda: 1000)
    with pytest.raises(jc.ProblemTooLargeError, match=r"need about .* GiB of memory and this "
                       r"machine has .* GiB free"):  # fmt: skip
        jc.simulate(model, 1.0, [5.0, 2.0, 1.0, 1.0], paths=100, steps=5, progress=False)


def test_same_call_same_numbers_whatever_the_free_memory(monkeypatch):
    """The same call with the free memory read as plenty and as just enough: the same
    estimator, the same recorded layout, the same numbers."""
    from jaxcons._estimators import tables as T
    from jaxcons._spectral import memory as O

    model = jc.IIDModel(_er20(), 0.7)
    kw = dict(paths=1000, steps=10, seed=4, progress=False, devices=jax.devices()[:1])
    runs = []
    for free in (2**40, 64 << 20):
        monkeypatch.setattr(T, "available_bytes", lambda free=free: free)
        monkeypatch.setattr(O, "available_bytes", lambda free=free: free)
        runs.append(jc.simulate(model, 0.25, np.arange(20.0), **kw))
    a, b = runs
    assert a.estimator == b.estimator == "guided"
    assert a.metadata["layout"] == b.metadata["layout"]
    assert a.metadata["rng"] == b.metadata["rng"]
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
