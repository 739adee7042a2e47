"""The counter-based generator, the edge draws and the consensus update against references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import subgraphs

import jaxcons as jc
from jaxcons import _kernels as K
from jaxcons._engine.rng import Threefry
from jaxcons._estimators.plain import plain_block_statistics
from jaxcons._network.base import pack_bits, unpack_bit


# The checks run compiled, as the engine runs them (op by op, each operation would compile on
# its own).
def _draw(model, words, prev):
    """Unpacked `(E, T)` bool edge states drawn by `model` from stacked `(E, T)` words."""

    def draw(words, prev):
        w = tuple(words)
        masks = model.draw_initial(w) if prev is None else model.draw_next(w, prev)
        return masks, K.unpack_masks(masks, model.graph.num_edges)

    with jax.enable_x64(True):
        masks, b = jax.jit(draw)(words, prev)
        return masks, np.asarray(b)


#: `K.edge_bits` compiled (the edge count and rounds static)
_edge_bits = jax.jit(K.edge_bits, static_argnums=(3, 4))


# Random123 kat_vectors: (rounds, ctr0, ctr1, key0, key1) -> (out0, out1)
KAT = [
    (13, 0x00000000, 0x00000000, 0x00000000, 0x00000000, 0x9D1C5EC6, 0x8BD50731),
    (13, 0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0xFD36D048, 0x2D17272C),
    (13, 0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344, 0xBA3E4725, 0xF27D669E),
    (20, 0x00000000, 0x00000000, 0x00000000, 0x00000000, 0x6B200159, 0x99BA4EFE),
    (20, 0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0x1CB996FC, 0xBB002BE7),
    (20, 0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344, 0xC4923A9C, 0x483DF7A0),
]


@pytest.mark.parametrize("rounds,c0,c1,k0,k1,o0,o1", KAT)
def test_threefry_known_answers(rounds, c0, c1, k0, k1, o0, o1):
    y = K.threefry2x32(np.uint32(k0), np.uint32(k1), np.uint32(c0), np.uint32(c1), rounds)
    assert (int(y[0]), int(y[1])) == (o0, o1)


def test_threefry_matches_jax():
    from jax.extend.random import threefry_2x32

    rng = np.random.default_rng(1)
    key = rng.integers(0, 2**32, 2, dtype=np.uint32)
    x = rng.integers(0, 2**32, 64, dtype=np.uint32)
    ref = np.asarray(threefry_2x32(jnp.asarray(key), jnp.asarray(x)))
    y0, y1 = jax.jit(K.threefry2x32)(key[0], key[1], x[:32], x[32:])
    assert np.array_equal(np.concatenate([np.asarray(y0), np.asarray(y1)]), ref)


def test_threefry_rejects_rounds():
    with pytest.raises(jc.InputError, match="rounds must be one of"):
        K.threefry2x32(0, 0, 0, 0, rounds=12)


def test_edge_bits_independent_of_batching():
    kw = K.seed_key_words(123)
    idx = jnp.arange(1000, dtype=jnp.uint32)
    step = np.uint32(7)
    full = np.asarray(_edge_bits(kw, idx, step, 5))
    part = np.asarray(_edge_bits(kw, idx[np.array([3, 999, 500])], step, 5))
    assert full.shape == (5, 1000)
    assert np.array_equal(full[:, [3, 999, 500]], part)
    assert not np.array_equal(full, np.asarray(_edge_bits(kw, idx, step + 1, 5)))  # step matters
    assert not np.array_equal(full, np.asarray(_edge_bits(K.seed_key_words(124), idx, step, 5)))


@pytest.mark.parametrize("q", [0.3, 0.9999])
def test_edge_frequency_binomial(q):
    """Empirical on-frequency of each edge within 4.5 binomial standard errors of q."""
    model = jc.IIDModel(jc.paper4(), q)
    n = 200_000
    idx = jnp.arange(n, dtype=jnp.uint32)
    _, b = _draw(model, _edge_bits(K.seed_key_words(5), idx, 3, 4), None)
    freq = b.mean(axis=1)
    z = (freq - q) / np.sqrt(q * (1 - q) / n)
    assert np.all(np.abs(z) < 4.5), z
    # the four edges are independent: pairwise co-occurrence matches q^2
    co = (b[0] & b[1]).mean()
    assert abs(co - q * q) < 4.5 * np.sqrt(q * q * (1 - q * q) / n)


def test_thresholds_honour_q_exactly():
    thr, always = jax.jit(K.on_thresholds)(jnp.array([0.0, 0.25, 0.5, 1.0], jnp.float32))
    assert np.asarray(thr).tolist()[:3] == [0, 2**30, 2**31]
    assert np.asarray(always).tolist() == [False, False, False, True]
    m = jc.IIDModel(jc.Graph(5, [(0, 1), (1, 2), (2, 3), (3, 4)]), [1e-300, 0.25, 0.5, 1.0])
    words = jnp.array([[0, 2**30 - 1, 2**30, 2**32 - 1]] * 4, jnp.uint32)
    _, b = _draw(m, words, None)
    assert b.tolist() == [[False] * 4, [True, True, False, False], [True] * 3 + [False], [True] * 4]


def test_float64_thresholds():
    """q is used in float64: 0.3 gives floor(0.3 * 2^32), not that of float32(0.3)."""
    m = jc.IIDModel(jc.Graph(2, [(0, 1)]), 0.3)
    assert m.q.dtype == np.float64
    t = int(np.floor(0.3 * 2**32))
    assert t != int(np.floor(np.float64(np.float32(0.3)) * 2**32))
    _, b = _draw(m, jnp.array([[t - 1, t]], jnp.uint32), None)
    assert b.tolist() == [[True, False]]


def test_markov_draws_use_previous_state():
    m = jc.MarkovModel(jc.paper4(), p=0.2, q=0.7)
    n = 100_000
    words = _edge_bits(K.seed_key_words(0), jnp.arange(n, dtype=jnp.uint32), 1, 4)
    ones, zeros = np.ones(n, bool), np.zeros(n, bool)
    pack = jax.jit(lambda b: pack_bits([b] * 4))
    on = _draw(m, words, pack(ones))[1].mean(1)
    off = _draw(m, words, pack(zeros))[1].mean(1)
    se = np.sqrt(0.25 / n)
    assert np.all(np.abs(on - 0.8) < 4.5 * se) and np.all(np.abs(off - 0.7) < 4.5 * se)


def test_pack_bits_roundtrip():
    rng = np.random.default_rng(2)
    bits = rng.random((70, 33)) < 0.5
    masks = pack_bits([jnp.asarray(b) for b in bits])
    assert len(masks) == 3 and masks[0].dtype == jnp.uint32
    back = np.stack([np.asarray(unpack_bit(masks, e)) for e in range(70)])
    assert np.array_equal(back, bits)
    assert np.array_equal(np.asarray(K.unpack_masks(masks, 70)), bits)


def _dense_step(graph, x, b, s):
    w = np.asarray(graph.weights, np.float64)
    out = np.empty_like(x)
    for t in range(x.shape[1]):
        lap = np.zeros((graph.n, graph.n))
        for e, (j, i) in enumerate(graph.edges):
            if b[e, t]:
                lap[i, i] += w[e]
                lap[i, j] -= w[e]
        out[:, t] = (np.eye(graph.n) - s * lap) @ x[:, t]
    return out


@pytest.mark.parametrize(
    "graph",
    [jc.paper4(), jc.Graph(3, [(0, 1), (2, 1), (1, 2)], [0.5, 2.0, 1.5]), jc.complete(9)],
    ids=["paper4", "weighted3", "complete9"],
)
@pytest.mark.float64
@pytest.mark.parametrize("unroll", [True, False])
def test_consensus_step_matches_dense_matrix(graph, unroll):
    """Unrolled and gather/segment_sum updates equal W x, whichever form `unroll` asks for
    (complete:9 has 72 edges, past the size the callers unroll)."""
    rng = np.random.default_rng(0)
    t = 16
    x = rng.normal(size=(graph.n, t))
    b = rng.random((graph.num_edges, t)) < 0.5
    step = jax.jit(lambda x, b: K.consensus_step(graph, x, b, 0.37, unroll=unroll))
    got = step(x, b)
    want = _dense_step(graph, x, b, 0.37)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12)


def test_consensus_step_exact_copy():
    """tau = 1 on paper4: a node with one in-edge on copies its neighbour exactly."""
    g = jc.paper4()
    x = jnp.array([[0.1], [0.7], [1.3], [2.9]], jnp.float32)
    b = jnp.array([[True], [False], [False], [True]])
    steps = jax.jit(lambda x, b: [K.consensus_step(g, x, b, 1.0, unroll=u) for u in (True, False)])
    for y in steps(x, b):
        y = np.asarray(y)
        assert y[1, 0] == np.float32(0.1) and y[3, 0] == np.float32(1.3)
        assert y[0, 0] == np.float32(0.1) and y[2, 0] == np.float32(1.3)


def test_subgraph_helper_sanity():
    assert subgraphs(4).shape == (16, 4)


def test_block_statistics_reference():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 1024))
    x[:, 5] = np.inf
    valid = np.arange(1024) < 1000
    with jax.enable_x64(True):
        st = plain_block_statistics(jnp.asarray(x), jnp.asarray(valid), 0.5, 512)
    with np.errstate(invalid="ignore"):
        big_x = x.max(0) - x.min(0)
        d2 = ((x - x.mean(0)) ** 2).sum(0)
    use = np.isfinite(x).all(0) & valid
    assert all(v.shape == (2,) for v in st.values())
    for blk in range(2):
        sl = slice(512 * blk, 512 * (blk + 1))
        u = use[sl]
        xs, ds = big_x[sl][u], d2[sl][u]
        assert st["n_finite"][blk] == u.sum()
        assert st["n_below"][blk] == (u & (big_x[sl] <= 0.5)).sum()
        np.testing.assert_allclose(st["sum_X"][blk], xs.sum(), rtol=1e-12)
        np.testing.assert_allclose(st["sum_X2"][blk], (xs**2).sum(), rtol=1e-12)
        np.testing.assert_allclose(st["sum_X4"][blk], (xs**4).sum(), rtol=1e-12)
        np.testing.assert_allclose(st["sum_d2"][blk], ds.sum(), rtol=1e-12)
        np.testing.assert_allclose(st["sum_d4"][blk], (ds**2).sum(), rtol=1e-12)
        np.testing.assert_allclose(st["max_X2"][blk], (xs**2).max(), rtol=1e-12)
        np.testing.assert_allclose(st["max_d2"][blk], ds.max(), rtol=1e-12)


def test_block_counts_beyond_1023():
    """The combined count column is exact beyond 1023: a block of 2048 paths, all below eps,
    counts 2048 of each."""
    x = np.zeros((3, 2048))
    with jax.enable_x64(True):
        st = plain_block_statistics(jnp.asarray(x), jnp.ones(2048, bool), 0.5, 2048)
    assert st["n_finite"].tolist() == [2048.0] and st["n_below"].tolist() == [2048.0]


@pytest.mark.parametrize(
    "graph", [jc.paper4(), jc.complete(7)], ids=["paper4", "complete7-42edges"]
)
def test_words_match_threefry_layout(graph):
    """Word `e` of path `p` at step `k` is half `e % 2` of `threefry(K_k, (p, e // 2))`."""
    kw = K.seed_key_words(9)
    idx = jnp.arange(77, dtype=jnp.uint32) * 3
    e = graph.num_edges
    words, state = Threefry().words((), kw, idx, 5, e)
    assert state == () and len(words) == e
    k0, k1 = K.threefry2x32(kw[0], kw[1], 5, 0)
    for m in range(0, e, 7):
        y = K.threefry2x32(k0, k1, idx, m // 2)
        assert np.array_equal(np.asarray(words[m]), np.asarray(y[m % 2]))


def test_step_values_against_float64_reference():
    """`step_values` on float32 and float64 states: X in the state dtype, ||d||^2 in float64,
    unused paths (invalid, non-finite, float32 range overflow of X) flagged."""
    rng = np.random.default_rng(4)
    x = (rng.normal(size=(5, 64)) * 10.0 ** rng.integers(-8, 8, 64)).astype(np.float32)
    x[2, 3] = np.nan
    x[:, 7] = [3e38, -3e38, 0, 0, 0]  # X overflows float32
    valid = np.arange(64) < 60
    with jax.enable_x64(True):
        step_values = jax.jit(K.step_values)
        v0, v1 = (np.asarray(v) for v in step_values(x, valid))
        w0, w1 = (np.asarray(v) for v in step_values(x.astype(np.float64), valid))
    xf = x.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        big_x = x.max(0) - x.min(0)
        d2 = ((xf - xf.mean(0)) ** 2).sum(0)
    use = np.isfinite(big_x) & valid
    assert v0.dtype == np.float32 and v1.dtype == np.float64
    assert np.array_equal(v0 >= 0, use) and not use[3] and not use[7] and not use[61]
    np.testing.assert_array_equal(v0[use], big_x[use])
    np.testing.assert_allclose(v1[use], d2[use], rtol=1e-13)
    assert np.all(v1[~use] == 0)
    # float64 states: the same values where float32 was fine, and X is now finite at path 7
    assert (w0[7] > 0) and np.all((w0 >= 0) == (use | (np.arange(64) == 7)))
    np.testing.assert_allclose(w1[use], d2[use], rtol=1e-13)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_cumsum_is_numpys_cumsum_bit_for_bit(dtype):
    """The samplers' running sums add in `np.cumsum`'s order (the host's draw tables are
    computed with it): the same bits, along any axis, reversed too, on signed zeros, infinities
    and NaNs, compiled."""
    rng = np.random.default_rng(5)
    f = jax.jit(K.cumsum, static_argnames=("axis", "reverse"))
    with jax.enable_x64(dtype == np.float64):
        for shape in [(1,), (2,), (16, 33), (3, 100, 5)]:
            x = (rng.standard_normal(shape) * 10.0 ** rng.integers(-8, 8, shape)).astype(dtype)
            x.flat[0] = -0.0
            if x.size > 4:
                x.flat[[1, 2, 3]] = [np.inf, -np.inf, np.nan]
            for axis in range(-1, len(shape)):
                for reverse in (False, True):
                    with np.errstate(invalid="ignore"):  # inf + -inf
                        want = np.flip(np.cumsum(np.flip(x, axis), axis), axis) if reverse else (
                            np.cumsum(x, axis))  # fmt: skip
                    got = np.asarray(f(x, axis=axis, reverse=reverse))
                    assert got.dtype == x.dtype
                    np.testing.assert_array_equal(got, want)
                    assert np.array_equal(np.signbit(got), np.signbit(want))
