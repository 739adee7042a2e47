"""The by-destination i.i.d. proposal (`proposals.iid_nodes_step`, the `"nodes"` sampler)
against the truth.

Truth first: its law `Q(b | x)` over all `2^|E|` edge subsets against an independent NumPy
reference built from conditional expectations enumerated over the subsets (one lane per block:
`P(b) V(W_b x) / E_P[V]`, the law of the edge-by-edge proposal; wider blocks: the product over
each block's nodes of `P(b_i) E[V | b_i] / E[V]` given the earlier blocks); the sampled bits
and log-ratio against thresholds recomputed in NumPy; `W_b x` against the dense update; exact
unbiasedness of every weighted statistic as a sum over all edge sequences; the default rule.
Through `simulate` (agreement with the exact moments, bitwise invariance to the chunk size and
the device count): tests/test_guided_scale.py, beside the grouped sampler.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from guided_cases import (
    G6,
    TRI,
    all_modes,
    check_iid_exactly_unbiased,
    quantised_draw,
    step_inputs,
)
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_dispatch as D
from jaxcons._estimators import guided_edges as GE
from jaxcons._estimators import proposals as P
from jaxcons._estimators.tables import guided_tables

MODES = all_modes(G6.num_edges)


def _values(x, H, s):
    """V(W_b x) for every subset b: shape (M, T)."""
    Le = edge_laplacians_np(G6)
    W = np.eye(6)[None] - s * np.einsum("me,eij->mij", MODES.astype(float), Le)
    y = np.einsum("mij,jt->mit", W, x)
    return np.einsum("mit,ij,mjt->mt", y, H, y)


def _cond(V, q, fixed):
    """E[V | the bits in `fixed`], the others at their prior, for every subset: (M, T)."""
    free = [e for e in range(len(q)) if e not in fixed]
    pf = np.prod(np.where(MODES[:, free] == 1, q[free], 1 - q[free]), 1)
    key = MODES[:, sorted(fixed)] @ (1 << np.arange(len(fixed))) if fixed else np.zeros(
        len(MODES), np.int64)  # fmt: skip
    out = np.empty_like(V)
    for t in range(V.shape[1]):
        out[:, t] = np.bincount(key, weights=pf * V[:, t], minlength=key.max() + 1)[key]
    return out


def _reference_law(V, q, lay, delta=0.0):
    """The node-parallel law: block after block, each node of the block from
    `P(b_i) (E[V | earlier blocks, b_i] + delta) / (E[V | earlier blocks] + delta)`."""
    E = len(q)
    Q = np.ones_like(V)
    done: set[int] = set()
    for b in range(lay.blocks):
        es = lay.edge[lay.start[b] : lay.start[b] + lay.depth[b]]  # (depth, block)
        base = _cond(V, q, done) + delta
        for lane in range(lay.block):
            own = [int(e) for e in es[:, lane] if e < E]
            if not own:
                continue
            pr = np.prod(np.where(MODES[:, own] == 1, q[own], 1 - q[own]), 1)[:, None]
            Q *= pr * (_cond(V, q, done | set(own)) + delta) / base
        done |= {int(e) for e in es.reshape(-1) if e < E}
    return Q


@functools.partial(jax.jit, static_argnames="block")
def _nodes_step(x, H, s, q, kw, block):
    lay = P.node_layout(6, G6.src, G6.dst, block)
    return P.iid_nodes_step(x, H, s, q, G6.weights, G6.src, G6.dst, layout=lay, **kw)


def _nodes(x, H, s, q, block, **kw):
    """The step compiled, as the estimator runs it (op by op, each of its many operations
    would compile on its own), on the layout of `block`; `kw`: the step's array arguments
    (`forced`, `words`, `delta`), traced: one program per block and argument set."""
    with jax.enable_x64(True):
        return _nodes_step(jnp.asarray(x), jnp.asarray(H), s, q, kw, block=block)


@jax.jit
def _edges_lr(x, H, s, q, forced, delta):
    """The edge-by-edge step's log-ratio on `G6` (compiled, delta traced: one program)."""
    return GE.iid_edges_step(x, H, s, q, G6.weights, G6.src, G6.dst, forced=forced,
                             delta=delta)[1]  # fmt: skip


def test_layout_covers_every_edge_once_by_destination():
    for block in (1, 2, 4, 16):
        lay = P.node_layout(6, G6.src, G6.dst, block)
        E = G6.num_edges
        flat = lay.edge.reshape(-1)
        assert sorted(flat[flat < E].tolist()) == list(range(E))
        np.testing.assert_array_equal(flat[lay.pos], np.arange(E))
        np.testing.assert_array_equal(np.sort(lay.perm[:6]), np.arange(6))
        np.testing.assert_array_equal(lay.perm[lay.inv], np.arange(6))
        for b in range(lay.blocks):
            rows = lay.edge[lay.start[b] : lay.start[b] + lay.depth[b]]
            for lane in range(block):
                es = rows[:, lane][rows[:, lane] < E]
                node = lay.perm[b * block + lane]
                # the lane's node's in-edges, in the graph's order, sources by lane
                np.testing.assert_array_equal(es, np.flatnonzero(np.asarray(G6.dst) == node))
                src_l = lay.src[lay.start[b] : lay.start[b] + lay.depth[b], lane][: es.size]
                np.testing.assert_array_equal(lay.perm[src_l], np.asarray(G6.src)[es])


@pytest.mark.parametrize(("block", "delta"), [(1, 0.0), (1, 3.0), (2, 0.0), (16, 3.0)])
def test_nodes_law_over_all_subsets(block, delta):
    """For every one of the 2^11 subsets: Q(b | x) (from the returned log-ratio) is the
    reference law, sums to 1, and the normaliser is E_P[V(W_b x)]; one lane per block: the law
    of the edge-by-edge proposal."""
    q, H, x = step_inputs()
    M = MODES.shape[0]
    V = _values(x, H, 0.6)
    Pb = np.prod(np.where(MODES == 1, q, 1 - q), 1)[:, None]
    lay = P.node_layout(6, G6.src, G6.dst, block)
    forced = jnp.asarray(np.repeat(MODES.T, 3, axis=1), bool)  # (E, M*3), mode-major
    b, lr, u, _ = _nodes(np.tile(x, (1, M)), H, 0.6, q, block, forced=forced, delta=delta)
    np.testing.assert_array_equal(np.asarray(b), np.asarray(forced))
    Q = Pb * np.exp(-np.asarray(lr)).reshape(M, 3)
    np.testing.assert_allclose(Q.sum(0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(Q, _reference_law(V, q, lay, delta), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(u).reshape(M, 3)[0], (Pb * V).sum(0), rtol=1e-12)
    if block == 1:
        np.testing.assert_allclose(Q, Pb * (V + delta) / ((Pb * V).sum(0) + delta), rtol=1e-10)
        with jax.enable_x64(True):
            lr_e = _edges_lr(jnp.asarray(np.tile(x, (1, M))), jnp.asarray(H), 0.6, q, forced,
                             delta)  # fmt: skip
        np.testing.assert_allclose(np.asarray(lr), np.asarray(lr_e), rtol=0, atol=1e-11)


@pytest.mark.parametrize("block", [1, 2])
def test_sampled_bits_ratio_and_next_state(block):
    """A sampled draw: each bit is `word < floor(p 2^32)` with `p` the reference conditional
    probability of that edge given the bits it conditions on, the log-ratio is
    `sum log(P / Qhat)` with the quantised probabilities, and `x_next = W_b x`."""
    q, H, x = step_inputs(seed=2, cols=5)
    E = G6.num_edges
    s = 0.7
    words = np.random.default_rng(7).integers(0, 2**32, size=(E, 5), dtype=np.uint32)
    lay = P.node_layout(6, G6.src, G6.dst, block)
    b, lr, _, xn = _nodes(x, H, s, q, block, words=jnp.asarray(words))
    b = np.asarray(b)
    V = _values(x, H, s)
    for t in range(5):
        m = np.flatnonzero((MODES == b[:, t]).all(1))[0]  # the drawn subset
        want, done = 0.0, set()
        for bk in range(lay.blocks):
            rows = lay.edge[lay.start[bk] : lay.start[bk] + lay.depth[bk]]
            for lane in range(block):
                seen = set(done)
                for e in [int(e) for e in rows[:, lane] if e < E]:
                    g = []
                    for be in (0, 1):  # E[V | the block's earlier bits of this node, b_e]
                        sel = (MODES[:, e] == be) & (MODES[:, sorted(seen)] ==
                                                     MODES[m, sorted(seen)]).all(1)  # fmt: skip
                        g.append(_cond(V[:, t : t + 1], q, seen | {e})[sel][0, 0])
                    on, dlr = quantised_draw(q[e], g[0], g[1], words[e, t])
                    assert on == b[e, t]
                    want += dlr
                    seen.add(e)
            done |= {int(e) for e in rows.reshape(-1) if e < E}
        assert np.asarray(lr)[t] == pytest.approx(want, rel=1e-11, abs=1e-12)
    W = np.eye(6)[None] - s * np.einsum("et,eij->tij", b.astype(float), edge_laplacians_np(G6))
    np.testing.assert_allclose(np.asarray(xn), np.einsum("tij,jt->it", W, x), rtol=1e-13,
                               atol=1e-13)  # fmt: skip


@functools.partial(jax.jit, static_argnames="block")
def _nodes_tri(x, table, s, q, forced, block):
    """`(log_ratio, W_b x)` of the nodes step on `TRI` (float32 products, as the estimator runs
    it): step `k`'s table and step size as arguments, one program for every step."""
    lay = P.node_layout(3, TRI.src, TRI.dst, block)
    _, lr, _, xn = P.iid_nodes_step(x, table, s, q, TRI.weights, TRI.src, TRI.dst, forced=forced,
                                    layout=lay, gemm_dtype=jnp.float32)  # fmt: skip
    return lr, xn


@pytest.mark.parametrize("block", [1, 2])
def test_nodes_weighted_statistics_exactly_unbiased(block, monkeypatch):
    """Every edge sequence of 3 steps through the estimator's step (float32 table as the
    estimator reads it): sum Q L f(x_k) = sum P f(x_k) for d2, X, X^2 and the indicator of
    X > eps, and sum Q L ||d(k)||^2 = m_k (the exact recursion)."""
    monkeypatch.setattr(P, "NODE_BLOCK", block)
    q = np.array([0.3, 0.6, 0.8, 0.45])
    x0 = np.array([1.0, -2.0, 0.5])
    model = jc.IIDModel(TRI, q)
    K = 3
    sched = jc.Schedule([0.7, 1.3])
    tab = guided_tables(model, sched, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, sampler="nodes")
    assert est.table.dtype == np.float32 and est.sampler == "nodes"

    def step(k, x, forced):
        return _nodes_tri(x, est.table[k], tab.step_sizes[k], q, forced, block=block)

    check_iid_exactly_unbiased(TRI, q, tab, x0, step)


# ----------------------------------------------------------------- sampled paths, simulate
def test_nodes_is_the_default_past_the_modes():
    """By destination node on every i.i.d. graph too large to sample by modes, one word per
    edge and path-step; small graphs by modes."""
    for spec in ("er:80:0.06:1", "er:300:0.03:1", "er:40:0.1:1", "cycle:20"):
        model = jc.IIDModel(jc.from_spec(spec), 0.8)
        assert D.model_sampler(model) == "nodes", spec
        assert D.guided_generator(model) == "xoshiro128++"
    assert D.model_sampler(jc.IIDModel(jc.paper4(), 0.8)) == "modes"
    assert {"nodes", "grouped", "edges"} <= set(D.SAMPLERS)
