"""The array layout of the path program (large graphs): the same draws as the written-out
program bit for bit, the same update to rounding, the same statistics, and a program whose size
does not depend on the graph."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _simulate as S
from jaxcons._engine import make_plan, run
from jaxcons._engine.rng import GENERATORS
from jaxcons._engine.rng_xoshiro import UNROLL_WORDS
from jaxcons._kernels import (
    SLOTS_UNROLL,
    consensus_gather,
    consensus_rows,
    in_edge_buckets,
    node_sum,
    step_values,
)
from jaxcons._network import arrays as A
from jaxcons._network.base import pack_bits

T = 64


def _words(rng, g, t=T):
    w = rng.integers(0, 2**32, size=(g, t), dtype=np.uint64).astype(np.uint32)
    w[:, 0] = 0  # the extreme words: never on / past every threshold
    w[:, 1] = 0xFFFFFFFF
    return w


def _rows(w):
    return tuple(jnp.asarray(w[i]) for i in range(w.shape[0]))


# The draw checks run under jax.jit, as the engine runs the draws: op by op, each of the many
# operations of a written-out draw would compile on its own.
def _unstack(w):
    return tuple(w[i] for i in range(w.shape[0]))


def _probs(rng, e):
    q = rng.uniform(0.05, 0.95, e)
    q[rng.random(e) < 0.1] = 1.0  # always on
    return q


@pytest.mark.float64
@pytest.mark.parametrize("group", [1, 2, 4])
@pytest.mark.parametrize("num_edges", [1, 3, 33, 70])
def test_independent_array_draws_are_the_written_out_draws(group, num_edges):
    rng = np.random.default_rng(num_edges * 10 + group)
    q = _probs(rng, num_edges)
    model = jc.IIDModel(
        jc.cycle(num_edges) if num_edges > 1 else jc.Graph(2, [(0, 1)]),
        q,
        draw_group=group if group == 1 else None,
    )
    from jaxcons._network.base import draw_grouped_independent

    g = model.draw_group
    w = _words(rng, model.words_per_step)
    # and the low-level function for every group size, including a shorter last group
    ng = -(-num_edges // group)
    wg = _words(rng, ng)

    @jax.jit  # both in one program
    def both(w, wg):
        model_draws = model.draw_initial_array(w), jnp.stack(model.draw_initial(_unstack(w)))
        low = (
            A.draw_independent(wg, q, group),
            jnp.stack(draw_grouped_independent(_unstack(wg), q, group)),
        )
        return model_draws, low

    for got, ref in both(w, wg):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert g in (1, 2, 4)


@pytest.mark.float64
@pytest.mark.parametrize("group", [1, 2])
@pytest.mark.parametrize("num_edges", [2, 5, 40, 67])
def test_two_state_array_draws_are_the_written_out_draws(group, num_edges):
    from jaxcons._network.base import draw_grouped_two_state

    rng = np.random.default_rng(7 * num_edges + group)
    p_on = rng.uniform(0.1, 0.9, num_edges)
    p_off = rng.uniform(0.1, 0.9, num_edges)
    ng = -(-num_edges // group)

    @jax.jit
    def both(w, prev_bits):
        prev = pack_bits(list(prev_bits))
        ref = jnp.stack(draw_grouped_two_state(_unstack(w), prev, p_on, p_off, group))
        return A.draw_two_state(w, jnp.stack(prev), p_on, p_off, group), ref

    for _ in range(3):
        prev_bits = rng.random((num_edges, T)) < 0.5
        got, ref = both(_words(rng, ng), prev_bits)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


@pytest.mark.float64
def test_markov_model_array_draws_follow_the_model():
    rng = np.random.default_rng(3)
    m = jc.MarkovModel(jc.cycle(45), p=rng.uniform(0.2, 0.6, 45), q=rng.uniform(0.2, 0.8, 45))

    @jax.jit
    def both(w0, w1):
        b0 = m.draw_initial(_unstack(w0))
        first = (m.draw_initial_array(w0), jnp.stack(b0))
        nxt = (m.draw_next_array(w1, jnp.stack(b0)), jnp.stack(m.draw_next(_unstack(w1), b0)))
        return first, nxt

    first, nxt = both(_words(rng, m.words_per_step), _words(rng, m.words_per_step))
    np.testing.assert_array_equal(np.asarray(first[0]), np.asarray(first[1]))
    np.testing.assert_array_equal(np.asarray(nxt[0]), np.asarray(nxt[1]))


def _random_graph(rng, n, p, hub=False):
    mask = (rng.random((n, n)) < p) & ~np.eye(n, dtype=bool)
    if hub:  # node 0 hears everybody: its in-edge list is wider than SLOTS_UNROLL
        mask[0, 1:] = True
    mask[np.arange(1, n), np.arange(n - 1)] = True
    dst, src = np.nonzero(mask)
    perm = rng.permutation(len(src))  # edges in no particular order
    return jc.Graph(n, list(zip(src[perm].tolist(), dst[perm].tolist(), strict=True)))


@pytest.mark.float64
@pytest.mark.parametrize("hub", [False, True])
def test_gather_update_is_the_written_out_update(hub):
    rng = np.random.default_rng(11 + hub)
    g = _random_graph(rng, 40, 0.15, hub=hub)
    if hub:
        assert max(e.shape[1] for e in in_edge_buckets(g).edges if e is not None) > SLOTS_UNROLL
    g = g.with_weights(rng.uniform(0.5, 2.0, g.num_edges))
    x = jnp.asarray(rng.normal(size=(g.n, T)))
    bits = rng.random((g.num_edges, T)) < 0.6
    masks = jnp.stack(pack_bits([jnp.asarray(b) for b in bits]))
    ref = jax.jit(
        lambda x, b: jnp.stack(
            consensus_rows(g, [x[i] for i in range(g.n)], [b[e] for e in range(g.num_edges)], 0.01)
        )
    )(x, jnp.asarray(bits))
    got = jax.jit(lambda x, m: consensus_gather(g, x, m, 0.01))(x, masks)
    # the same additions in the same order; XLA may contract a multiply-add differently
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=0, atol=1e-14)
    # the exact copy: s deg_i = 1 with one in-edge on copies the neighbour exactly
    one = np.zeros((g.num_edges, T), bool)
    first = {}
    for e, (_, i) in enumerate(g.edges):
        first.setdefault(i, e)
    for e in first.values():
        one[e] = True
    gu = g.with_weights(np.ones(g.num_edges))
    m1 = jnp.stack(pack_bits([jnp.asarray(b) for b in one]))
    out = np.asarray(jax.jit(lambda x, m: consensus_gather(gu, x, m, 1.0))(x, m1))
    for i, e in first.items():
        np.testing.assert_array_equal(out[i], np.asarray(x)[g.edges[e][0]])


@pytest.mark.float64
def test_node_sums_do_not_depend_on_the_tile():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 2048))
    ns = jax.jit(node_sum)
    full = np.asarray(ns(jnp.asarray(a)))
    np.testing.assert_allclose(full, a.sum(0), rtol=1e-12)
    for t in (512, 1024):
        part = np.asarray(ns(jnp.asarray(a[:, :t])))
        np.testing.assert_array_equal(part, full[:t])
    v0, v1 = jax.jit(step_values)(jnp.asarray(a), jnp.ones(2048, bool))
    np.testing.assert_array_equal(np.asarray(v0), a.max(0) - a.min(0))
    d2 = ((a - a.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose(np.asarray(v1), d2, rtol=1e-12)


def _run(model, layout, *, rng="xoshiro128++", paths=1024, steps=12, chunk=None, dtype=jnp.float64,
         with_plan=False):  # fmt: skip
    n = model.graph.n
    x0 = np.linspace(-1.0, 2.0, n)
    s = 0.5 / (model.graph.in_degree().max() + 1)
    a = S._check_args(
        model, s, x0, paths=paths, steps=steps, seed=9, estimator="plain", exact="off",
        x_init="fixed", chunk_size=chunk, dtype=dtype, eps=0.0, keep_paths=0,
        checkpoint=None, rng=rng, on_chunk=None, kernel="xla",
    )  # fmt: skip
    est, _, _, a = S._make_estimator(model, a)
    est = dataclasses.replace(est, layout=layout)
    plan = make_plan(est, a.paths, None, a.chunk_size)
    out = run(est, plan, a.key_words, a.rng).result.arrays()
    return (out, plan) if with_plan else out


@pytest.mark.parametrize(("kind", "rng"), [("iid", "xoshiro128++"), ("markov", "threefry2x32-20")])
def test_array_layout_statistics_match_the_written_out_program(kind, rng):
    g = jc.complete(7)  # 42 edges, several in-edges per node, two mask words
    m = jc.IIDModel(g, 0.7) if kind == "iid" else jc.MarkovModel(g, p=0.3, q=0.6)
    arr, rows = _run(m, "arrays", rng=rng, paths=512), _run(m, "rows", rng=rng, paths=512)
    for k in ("n", "n_below"):
        np.testing.assert_array_equal(arr[k], rows[k])
    for k in ("total", "m2", "max_X2", "max_d2"):
        np.testing.assert_allclose(arr[k], rows[k], rtol=1e-10, atol=0)


def test_array_layout_is_invariant_to_the_chunk_size():
    m = jc.IIDModel(jc.cycle(80), 0.6)
    # more paths than one tile: chunks of one tile against the default (all the paths at once)
    a, pa = _run(m, "arrays", paths=9000, chunk=None, dtype=jnp.float32, with_plan=True)
    b, pb = _run(m, "arrays", paths=9000, chunk=pa.tile, dtype=jnp.float32, with_plan=True)
    assert pb.chunk < pa.chunk and pb.chunk < 9000
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_simulate_takes_the_array_layout_past_the_unrolled_size_and_records_it():
    small = jc.IIDModel(jc.cycle(8), 0.5)
    big = jc.IIDModel(jc.cycle(200), 0.5)
    assert S.auto_layout(small) == "rows" and S.auto_layout(big) == "arrays"
    r = jc.simulate(big, 0.5, np.arange(200.0), paths=600, steps=3, progress=False, exact="off")
    assert r.metadata["layout"] == "arrays"
    assert r.metadata["rng"] == "xoshiro128++"
    assert r.metadata["tile"] >= 512


@pytest.mark.parametrize("kernel", ["xla", "auto"])
def test_mc_matches_the_exact_second_moment_on_a_graph_of_a_thousand_edges(kernel):
    """The XLA program's array layout, and whatever `kernel="auto"` runs in its tiles (the
    native kernel where it is built), against the exact recursion."""
    g = jc.from_spec("er:100:0.1:2")
    assert g.num_edges > 900
    m = jc.IIDModel(g, 0.7)
    x0 = np.cos(np.arange(100.0))
    tau = 0.5 / g.in_degree().max()
    r = jc.simulate(
        m,
        tau,
        x0,
        paths=4096,
        steps=15,
        estimator="plain",
        exact="on",
        progress=False,
        dtype=jnp.float64,
        kernel=kernel,
    )
    assert r.metadata["layout"] == "arrays"
    exact = jc.exact_second_moments(m, tau, x0, 15, return_matrices=False).d2
    # step 0: every path at x0, E||d(0)||^2 exact (its standard error 0, or rounding)
    np.testing.assert_allclose(r.mean_d2[0], exact[0], rtol=1e-12)
    z = (r.mean_d2[1:] - exact[1:]) / r.se_d2[1:]
    assert np.all(r.se_d2[1:] > 0)
    assert np.all(np.abs(z) < 4.5), z


def test_xoshiro_and_philox_word_arrays_are_their_words():
    key = jnp.asarray([3, 4], jnp.uint32)
    idx = jnp.arange(16, dtype=jnp.uint32)
    for name in ("xoshiro128++", "philox4x32-10", "threefry2x32-20"):
        gen = GENERATORS[name]
        st = gen.init(key, idx)
        # xoshiro128++: written out up to the bound, a loop past it; odd counts end in half a
        # block of the counter-based generators
        for count in (5, UNROLL_WORDS, UNROLL_WORDS + 1, 37):
            w, st1 = gen.words(st, key, idx, 7, count)
            arr, st2 = gen.word_array(st, key, idx, 7, count)
            np.testing.assert_array_equal(np.asarray(arr), np.asarray(jnp.stack(w)))
            for u, v in zip(
                jax.tree_util.tree_leaves(st1), jax.tree_util.tree_leaves(st2), strict=True
            ):
                np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


@pytest.mark.float64
def test_program_size_does_not_grow_with_the_graph():
    """The compiled step of the array layout has the same number of operations for graphs of
    very different sizes with the same bucket structure."""

    def ops(n):
        m = jc.IIDModel(jc.cycle(n), 0.5)
        x = jnp.zeros((n, 512), jnp.float32)
        masks = jnp.zeros((-(-n // 32), 512), jnp.uint32)
        words = jnp.zeros((m.words_per_step, 512), jnp.uint32)

        def step(x, masks, words):
            nxt = m.draw_next_array(words, masks)
            return consensus_gather(m.graph, x, masks, 0.3), nxt

        return jax.jit(step).lower(x, masks, words).as_text().count("\n")

    assert ops(2000) == ops(200)
