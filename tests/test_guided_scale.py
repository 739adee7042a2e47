"""The grouped i.i.d. proposal (`proposals.iid_grouped_step`) against the truth.

Truth first: its law `Q(b | x)` against `P(b) V(W_b x) / E_P[V]` enumerated over all `2^|E|`
edge subsets (it sums to 1), and against the edge-by-edge proposal (the same law, edge for
edge); the log-ratio a sampled path carries against the proposal's quantised probabilities
recomputed in NumPy; exact unbiasedness of every weighted statistic as a sum over all edge
sequences; and through `simulate`, for the grouped and the nodes (by destination node)
samplers: agreement with the exact moments and bitwise invariance to the chunk size and the
device count.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from guided_cases import (
    G6,
    TRI,
    W,
    all_modes,
    check_iid_exactly_unbiased,
    er20,
    quantised_draw,
    sim,
    small_tiles,
    step_inputs,
    two_device_runs,
)
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_dispatch as D
from jaxcons._estimators import guided_edges as GE
from jaxcons._estimators import guided_harness as GH
from jaxcons._estimators import guided_simulate as GS
from jaxcons._estimators import proposals as P
from jaxcons._estimators.tables import guided_tables

LAYOUTS = [P.GROUP_BLOCK, 1, 2, 4]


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


# The step checks below run under jax.jit, as the estimator runs its steps: op by op, each of
# a step's many operations would compile on its own.
@pytest.mark.parametrize("block", LAYOUTS)
@pytest.mark.parametrize("gemm", ["float64", "float32"])
def test_grouped_law_is_prior_times_value_over_all_subsets(block, gemm):
    """For every one of the 2^11 edge subsets b: Q(b | x) = P(b) V(W_b x) / E_P[V(W_b x)] (the
    normaliser returned is E_P[V]); the law sums to 1; with float32 matrix products Q is still
    a law (each edge drawn from a Bernoulli) and close to the exact one."""
    q, H, x = step_inputs()
    E = G6.num_edges
    modes = all_modes(E)
    M = modes.shape[0]
    Pb = np.prod(np.where(modes == 1, q, 1 - q), 1)
    y = np.einsum("mij,jt->mit", np.stack([W(G6, b, 0.6) for b in modes]), x)
    V = np.einsum("mit,ij,mjt->mt", y, H, y)  # (M, 3)
    u_true = np.einsum("m,mt->t", Pb, V)
    lay = P.group_layout(G6.n, G6.dst, block)
    with jax.enable_x64(True):
        forced = jnp.asarray(np.repeat(modes.T, 3, axis=1), bool)  # (E, M*3), mode-major
        xs = jnp.asarray(np.tile(x, (1, M)))
        b, lr, u = jax.jit(lambda xs, H, forced: P.iid_grouped_step(
            xs, H, 0.6, q, G6.weights, G6.src, G6.dst, forced=forced, layout=lay,
            gemm_dtype=jnp.dtype(gemm)))(xs, jnp.asarray(H), forced)  # fmt: skip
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
    q, H, x = step_inputs(seed=4, cols=2)
    modes = all_modes(G6.num_edges)
    M = modes.shape[0]
    with jax.enable_x64(True):
        forced = jnp.asarray(np.repeat(modes.T, 2, axis=1), bool)
        xs = jnp.asarray(np.tile(x, (1, M)))
        lay = P.group_layout(6, G6.dst, 2)

        @jax.jit
        def both(xs, H, forced, delta):
            _, lr_e, u_e = GE.iid_edges_step(xs, H, 0.8, q, G6.weights, G6.src, G6.dst,
                                            forced=forced, delta=delta)  # fmt: skip
            _, lr_g, u_g = P.iid_grouped_step(xs, H, 0.8, q, G6.weights, G6.src, G6.dst,
                                              forced=forced, delta=delta, layout=lay)  # fmt: skip
            return lr_e, u_e, lr_g, u_g

        for delta in (0.0, 3.0):
            lr_e, u_e, lr_g, u_g = both(xs, jnp.asarray(H), forced, delta)
            np.testing.assert_allclose(np.exp(-np.asarray(lr_g)), np.exp(-np.asarray(lr_e)),
                                       rtol=1e-11)  # fmt: skip
            np.testing.assert_allclose(np.asarray(u_g), np.asarray(u_e), rtol=1e-12)


def test_sampled_ratio_uses_the_quantised_probabilities():
    """A sampled draw: the bits are `word < floor(p 2^32)` edge after edge in the layout's
    order, and the log-ratio is `sum log(P / Qhat)` with `Qhat` the quantised probabilities
    actually used, recomputed here in NumPy from the exact conditional law."""
    q, H, x = step_inputs(seed=2, cols=5)
    E = G6.num_edges
    s = 0.7
    words = np.random.default_rng(7).integers(0, 2**32, size=(E, 5), dtype=np.uint32)
    lay = P.group_layout(6, G6.dst, 2)
    with jax.enable_x64(True):  # compiled (op by op, each operation would compile on its own)
        b, lr, _ = jax.jit(lambda x, H, words: P.iid_grouped_step(
            x, H, s, q, G6.weights, G6.src, G6.dst, words=words, layout=lay))(
            jnp.asarray(x), jnp.asarray(H), jnp.asarray(words))  # fmt: skip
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
            on, dlr = quantised_draw(q[e], g[0], g[1], words[e, t])
            assert on == b[e, t]
            want += dlr
            fixed[e] = on
        assert np.asarray(lr)[t] == pytest.approx(want, rel=1e-11, abs=1e-12)


# ------------------------------------------------------------- exact unbiasedness (no MC)


@functools.partial(jax.jit, static_argnames="block")
def _grouped_tri_lr(x, table, s, q, forced, block):
    """The log-ratio of the grouped step on `TRI` (float32 products, as the estimator runs it):
    step `k`'s table and step size as arguments, one program for every step and schedule."""
    lay = P.group_layout(3, TRI.dst, block)
    return P.iid_grouped_step(x, table, s, q, TRI.weights, TRI.src, TRI.dst, forced=forced,
                              layout=lay, gemm_dtype=jnp.float32)[1]  # fmt: skip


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

    def step(k, x, forced):
        return _grouped_tri_lr(x, est.table[k], tab.step_sizes[k], q, forced, block=block), None

    check_iid_exactly_unbiased(TRI, q, tab, x0, step)


# ----------------------------------------------------------------- sampled paths, simulate
def test_sampled_tile_ratio_matches_the_exact_proposal():
    """A tile of sampled paths (float32 table): each step's bits take x_k to x_{k+1}, and the
    log-ratio each path carries is that of its own draws under the exact float64 proposal
    (the edge-by-edge one), to the float32 table's rounding and the quantisation."""
    from jaxcons._engine.rng import Threefry, seed_key_words

    g = er20()
    model = jc.IIDModel(g, 0.7)
    x0 = np.arange(20.0)
    K = 8
    tab = guided_tables(model, 0.25, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0, dtype=jnp.float64, sampler="grouped")
    obs, lw, xs, _ = GH.run_tile(est, 3, 256)
    assert np.all(np.isfinite(lw))
    rng = Threefry(20)
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(3), jnp.uint32)
        idx = jnp.arange(256, dtype=jnp.uint32)
        acc = np.zeros(256)

        # one compiled program per proposal for all steps (eager, each step costs more)
        @jax.jit
        def grouped(x, H, s, k):
            words, _ = rng.word_array(None, key, idx, k, g.num_edges)
            return P.iid_grouped_step(x, H, s, est.q, est.a, g.src, g.dst, words=words,
                                      gemm_dtype=jnp.float32)[0]  # fmt: skip

        @jax.jit
        def edges(x, H, s, b):
            return GE.iid_edges_step(x, H, s, est.q, est.a, g.src, g.dst, forced=b)[1]

        for k in range(K):
            x = jnp.asarray(xs[k])
            s_k = jnp.float64(tab.step_sizes[k])
            b = grouped(x, jnp.asarray(est.table[k]), s_k, jnp.uint32(k))
            W = np.eye(20)[None] - tab.step_sizes[k] * np.einsum(
                "et,eij->tij", np.asarray(b, float), edge_laplacians_np(g)
            )
            np.testing.assert_allclose(xs[k + 1], np.einsum("tij,jt->it", W, xs[k]), rtol=1e-12,
                                       atol=1e-9)  # fmt: skip
            lr = edges(x, jnp.asarray(tab.H[k + 1]), s_k, b)
            acc += np.asarray(lr)
            np.testing.assert_allclose(lw[k + 1], acc, rtol=0, atol=1e-4)


@pytest.mark.parametrize("sampler", ["grouped", "nodes"])
def test_simulate_by_destination_agrees_with_exact_and_is_chunk_invariant(sampler, monkeypatch):
    monkeypatch.setattr(D, "default_sampler", lambda *a: sampler)
    model = jc.IIDModel(er20(), 0.7)
    small_tiles(monkeypatch, model)  # chunks of one and of three tiles
    name = {"grouped": "iid_grouped_step", "nodes": "iid_nodes_step"}[sampler]
    seen = []
    real = getattr(P, name)

    def spy(*a, **k):
        seen.append(True)
        return real(*a, **k)

    monkeypatch.setattr(P, name, spy)
    one = jax.devices()[:1]
    a = sim(model, devices=one)
    assert seen, f"the {sampler} sampler did not run"
    assert a.metadata["layout"].startswith(f"guided-{sampler} ")
    b = sim(model, devices=one, chunk_size=1024)
    assert a.metadata["tile"] == 1024 and a.metadata["chunk_size"] != b.metadata["chunk_size"]
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "ess"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    ref = jc.exact_second_moments(model, 0.25, np.arange(20.0), 25).d2
    np.testing.assert_allclose(a.exact_d2, ref, rtol=1e-12)
    assert np.all(np.abs(a.z_d2) < 4.5)


@pytest.mark.parametrize("sampler", ["grouped", "nodes"])
def test_simulate_by_destination_resumes_to_the_uninterrupted_result(sampler, monkeypatch,
                                                                     tmp_path):  # fmt: skip
    """A checkpointed run stopped after one chunk and resumed (in other chunks) gives the bits
    of the uninterrupted run."""
    monkeypatch.setattr(D, "default_sampler", lambda *a: sampler)
    model = jc.IIDModel(er20(), 0.7)
    monkeypatch.setattr(D, "GROUPED_TILE_ENTRIES", 1024 * model.graph.num_edges)
    monkeypatch.setattr(D, "NODES_TILE_ENTRIES", 1024 * model.graph.n)
    one = jax.devices()[:1]
    ref = sim(model, devices=one, chunk_size=1024)
    ck = tmp_path / "run.ckpt"
    calls = []

    def stop_after_one(done, total):
        calls.append(done)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sim(model, devices=one, chunk_size=1024, checkpoint=ck, on_chunk=stop_after_one)
    assert ck.exists() and calls == [1024]
    # the default chunk (three tiles; the program of the chunk-invariance test above)
    resumed = sim(model, devices=one, checkpoint=ck)
    assert resumed.metadata["layout"].startswith(f"guided-{sampler} ")
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "ess"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(resumed, name))


@pytest.fixture(scope="module")
def two_device_results():
    """Both samplers' two-device runs, from one subprocess."""
    return two_device_runs(["grouped", "nodes"])


@pytest.mark.parametrize("sampler", ["grouped", "nodes"])
def test_simulate_by_destination_device_count_invariance(sampler, monkeypatch, two_device_results):
    """1 versus 2 host devices (subprocess): the same bits. (The one-device run is the program
    of the chunk-invariance test above.)"""
    mean_d2, se_d2, devices, layout = two_device_results[sampler]
    assert devices == 2 and layout.startswith(f"guided-{sampler} ")
    monkeypatch.setattr(D, "default_sampler", lambda *a: sampler)
    model = jc.IIDModel(er20(), 0.7)
    small_tiles(monkeypatch, model)
    one = sim(model, devices=jax.devices()[:1])
    assert one.metadata["tile"] == 1024
    assert one.metadata["layout"] == layout
    assert mean_d2 == one.mean_d2.tolist() and se_d2 == one.se_d2.tolist()


@pytest.mark.parametrize("sampler", ["grouped", "nodes"])
def test_by_destination_tile_bound_depends_on_the_graph_only(sampler):
    """The tile bound: at most `GROUPED_TILE_ENTRIES` edge-path entries (grouped) or
    `NODES_TILE_ENTRIES` node-path entries (nodes) per tile, a power of two."""
    g = er20()
    model = jc.IIDModel(g, 0.7)
    tab = guided_tables(model, 0.25, 3, x0=np.arange(20.0))
    est = G.GuidedEstimator.build(model, tab, x0=np.arange(20.0), sampler=sampler)
    lo, hi = est.tile_bounds()
    size, entries = {"grouped": (g.num_edges, D.GROUPED_TILE_ENTRIES),
                     "nodes": (g.n, D.NODES_TILE_ENTRIES)}[sampler]  # fmt: skip
    assert hi * size <= max(entries, lo * size)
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
        answers.append(GS.guided_feasible(model, steps, keep=0, x_init="fixed", x0=x0))
        big = GS.guided_feasible(model, 40 * steps, keep=0, x_init="fixed", x0=x0)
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

    model = jc.IIDModel(er20(), 0.7)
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


def _tile_case(sampler):
    """An estimator with the tail diagnostic and a tile of `2 BLOCK` paths, the last 100
    padding: `(est, ctx)`."""
    from jaxcons._engine.rng import Threefry, seed_key_words
    from jaxcons._estimators.base import BLOCK, TileContext
    from jaxcons._tail import with_tail

    g = er20() if sampler == "nodes" else TRI
    model = jc.IIDModel(g, 0.7)
    x0 = np.arange(float(g.n))
    tab = guided_tables(model, 0.25, 6, x0=x0)
    est = with_tail(G.GuidedEstimator.build(model, tab, x0=x0, sampler=sampler), 100_000)
    assert est.columns_after and est.tail_lanes > 0
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(5), jnp.uint32)
        idx = jnp.arange(2 * BLOCK, dtype=jnp.uint32)
        ctx = TileContext(key, idx, idx < 2 * BLOCK - 100, Threefry(20))
    return est, ctx


@pytest.mark.parametrize("sampler", ["nodes", "modes"])
def test_columns_after_the_steps_are_the_scans_bit_for_bit(sampler):
    """The block columns of every step evaluated once after the steps (`fused_blocks`, the
    default) against the engine's scan, which reduces each step's columns inside its loop:
    the same bits, the tail diagnostic's lane maxima included, with padding paths in the
    tile."""
    import dataclasses

    from jaxcons._engine.core import tile_outputs
    from jaxcons._estimators.base import BLOCK

    est, ctx = _tile_case(sampler)
    old = dataclasses.replace(est, columns_after=False)
    with jax.enable_x64(True):
        run = jax.jit(lambda e: tile_outputs(e, ctx))
        (a, ta), (b, tb) = run(est), run(old)
    assert a.shape == b.shape == (len(G.GUIDED_COLUMNS), 7, 2) and ta.shape == tb.shape
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(ta), np.asarray(tb))
    np.testing.assert_array_equal(np.asarray(a)[0], [[BLOCK, BLOCK - 100]] * 7)  # "n"
