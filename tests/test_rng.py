"""The engine's generators: known answers, invariances, and statistical tests.

Statistical tests (every generator): 3.4e7 words per generator, 1.3e8 for the two defaults
(xoshiro128++ for plain runs, Threefry-2x32-20 elsewhere; bit tests over 5e5 and 8.4e6 words),
drawn as the engine draws them
(per path, per step, `count` words) and tallied inside the compiled program, each test a
binomial or chi-square statistic with a stated threshold. Thresholds are two-sided p-values of
about 1e-6 per test (|z| < 5, or the
chi-square upper quantile at 1e-6), so a correct generator fails one of the tests here with
probability below 1e-4; the draws are seeded, so a pass is reproducible.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxcons._engine import rng as R
from jaxcons._engine import rng_philox as PH
from jaxcons._engine import rng_xoshiro as X

P_FAIL = 1e-6
Z_MAX = 5.0  # two-sided p = 5.7e-7


def _ref_xoshiro128pp(s, n):
    """xoshiro128++ transliterated from the authors' reference C code (prng.di.unimi.it)."""
    m = 0xFFFFFFFF
    s = list(s)

    def rotl(x, k):
        return ((x << k) | (x >> (32 - k))) & m

    out = []
    for _ in range(n):
        out.append((rotl((s[0] + s[3]) & m, 7) + s[0]) & m)
        t = (s[1] << 9) & m
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 11)
    return out


def test_xoshiro_known_answer():
    # first output from (1, 2, 3, 4) by hand: rotl(1 + 4, 7) + 1 = 641
    assert _ref_xoshiro128pp((1, 2, 3, 4), 1) == [641]
    states = [(1, 2, 3, 4), (0xFFFFFFFF, 0, 0x12345678, 0x9ABCDEF0), (0, 0, 0, 1)]
    ref = np.array([_ref_xoshiro128pp(s, 100) for s in states], np.uint32).T  # (100, 3)
    st = tuple(jnp.asarray([s[i] for s in states], jnp.uint32) for i in range(4))
    got = []
    for _ in range(100):
        w, st = X.xoshiro128pp_next(st)
        got.append(np.asarray(w))
    np.testing.assert_array_equal(np.array(got), ref)


# Random123 tests/kat_vectors, "philox4x32 10": counter (4 words), key (2 words) -> 4 words
PHILOX_KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    (
        (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
        (0xA4093822, 0x299F31D0),
        (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1),
    ),
]


@pytest.mark.parametrize("ctr,key,out", PHILOX_KAT)
def test_philox_known_answer(ctr, key, out):
    y = PH.philox4x32(*(jnp.uint32(v) for v in key), *(jnp.uint32(v) for v in ctr))
    assert tuple(int(v) for v in y) == out


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _draw_program(gen, steps, count, key, idx):
    # one program per generator, shape and word count: calls that differ only in the seed or
    # the first path share it
    st = gen.init(key, idx)

    def body(st, k):
        w, st = gen.words(st, key, idx, k, count)
        return st, jnp.stack(w)

    return jax.lax.scan(body, st, jnp.arange(steps, dtype=jnp.uint32))[1]


def _draw(gen, paths, steps, count, seed=(0, 7), start=0):
    """Words of paths `start..start+paths-1`, steps `0..steps-1`: shape `(steps, count, paths)`."""
    key = jnp.asarray(seed, jnp.uint32)
    idx = jnp.arange(start, start + paths, dtype=jnp.uint32)
    return np.asarray(_draw_program(gen, steps, count, key, idx))


GENS = [R.Threefry(20), R.Threefry(13), X.Xoshiro128pp(), PH.Philox4x32()]
IDS = [g.name for g in GENS]


@pytest.mark.parametrize("gen", GENS, ids=IDS)
def test_words_depend_only_on_path_and_step(gen):
    """The words of a path do not depend on which other paths share its tile."""
    whole = _draw(gen, 64, 5, 3)
    part = _draw(gen, 16, 5, 3, start=32)
    np.testing.assert_array_equal(part, whole[:, :, 32:48])
    other_seed = _draw(gen, 64, 5, 3, seed=(0, 8))
    assert np.mean(other_seed == whole) < 0.01


@pytest.mark.parametrize("rounds", [20, 13])
@pytest.mark.parametrize("count", [1, 2, 3, 8, 33])
def test_threefry_words_are_the_block_function(rounds, count):
    """Word `2m + j` of step `k` for path `p` is `threefry(K_k, (p, m))[j]` with the step key
    `K_k = threefry(key, (k, 0))`, for every word count, as separate words and as one array."""
    gen = R.Threefry(rounds)
    key = jnp.array([0x243F6A88, 0x85A308D3], jnp.uint32)
    idx = jnp.arange(7, dtype=jnp.uint32) * jnp.uint32(977) + jnp.uint32(3)
    for step in (0, 5):
        got, _ = gen.words(gen.init(key, idx), key, idx, jnp.uint32(step), count)
        arr, _ = gen.word_array(gen.init(key, idx), key, idx, jnp.uint32(step), count)
        assert len(got) == count and arr.shape == (count, idx.shape[0])
        np.testing.assert_array_equal(np.asarray(arr), np.stack([np.asarray(g) for g in got]))
        k0, k1 = (int(v) for v in R.threefry2x32(key[0], key[1], step, 0, rounds))
        for w in range(count):
            want = R.threefry2x32(k0, k1, idx, w // 2, rounds)[w % 2]
            np.testing.assert_array_equal(np.asarray(got[w]), np.asarray(want))


@pytest.mark.parametrize("gen", GENS, ids=IDS)
@pytest.mark.parametrize("count", [0, 1, 5])
def test_word_array_stacks_the_words(gen, count):
    key = jnp.array([3, 9], jnp.uint32)
    idx = jnp.arange(5, dtype=jnp.uint32)
    st = gen.init(key, idx)
    got, st1 = gen.words(st, key, idx, jnp.uint32(2), count)
    arr, st2 = gen.word_array(st, key, idx, jnp.uint32(2), count)
    assert arr.shape == (count, 5) and arr.dtype == jnp.uint32
    want = np.stack([np.asarray(g) for g in got]) if count else np.zeros((0, 5), np.uint32)
    np.testing.assert_array_equal(np.asarray(arr), want)
    for a, b in zip(jax.tree_util.tree_leaves(st1), jax.tree_util.tree_leaves(st2), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


#: Thresholds of the Bernoulli-frequency and pair tests.
QS = (0.5, 0.9, 0.1, 0.01, 2.0**-12)
PAIR_QS = (0.5, 0.1)
#: Tallied draws: 2^16 paths x 128 steps x 4 words = 2^25 = 3.4e7 words per generator, and
#: 4x as many steps (2^27 = 1.3e8 words) for the generators `rng="auto"` picks.
T_PATHS, T_STEPS, T_COUNT = 1 << 16, 128, 4
DEFAULT_GENS = ("xoshiro128++", "threefry2x32-20")


def _tallies(gen, steps=T_STEPS):
    """One pass over `2^16 steps 4` words, as the engine draws them, reduced inside the compiled
    program (nothing that large is materialised): counts of `w < t(q)`, of both events
    for pairs of words (next word of a path, same word at the next step, next path), and the
    sums of products of the centred uniforms `w / 2^32 - 1/2` of those pairs."""
    key = jnp.asarray([0, 7], jnp.uint32)
    idx = jnp.arange(T_PATHS, dtype=jnp.uint32)
    thr = jnp.asarray([int(q * 2**32) for q in QS], jnp.uint32)[:, None, None]
    pthr = jnp.asarray([int(q * 2**32) for q in PAIR_QS], jnp.uint32)[:, None, None]

    def u(w):
        return (w >> jnp.uint32(8)).astype(jnp.float32) * jnp.float32(2.0**-24) - 0.5

    def pair_stats(a, b):
        ea, eb = a[None] < pthr, b[None] < pthr
        both = jnp.sum(ea & eb, axis=(1, 2), dtype=jnp.int32)
        one_a = jnp.sum(ea, axis=(1, 2), dtype=jnp.int32)
        one_b = jnp.sum(eb, axis=(1, 2), dtype=jnp.int32)
        return jnp.concatenate([both, one_a, one_b]), jnp.sum(u(a) * u(b))

    @jax.jit
    def f(key, idx):
        st = gen.init(key, idx)
        w0, st = gen.words(st, key, idx, jnp.uint32(0), T_COUNT)

        def body(carry, k):
            st, prev = carry
            w, st = gen.words(st, key, idx, k, T_COUNT)
            ws = jnp.stack(w)  # (count, T)
            pv = jnp.stack(prev)
            freq = jnp.sum(ws[None] < thr, axis=(1, 2), dtype=jnp.int32)
            pw = pair_stats(ws[:-1], ws[1:])
            ps = pair_stats(pv, ws)
            pp = pair_stats(ws[:, :-1], ws[:, 1:])
            cnt = jnp.stack([pw[0], ps[0], pp[0]])
            prod = jnp.stack([pw[1], ps[1], pp[1]])
            return (st, w), (freq, cnt, prod)

        _, outs = jax.lax.scan(body, (st, w0), jnp.arange(1, steps + 1, dtype=jnp.uint32))
        return outs

    freq, cnt, prod = (np.asarray(v) for v in f(key, idx))
    n = T_PATHS * steps * T_COUNT
    npairs = {
        "next word": T_PATHS * steps * (T_COUNT - 1),
        "next step": n,
        "next path": (T_PATHS - 1) * steps * T_COUNT,
    }
    return {
        "n": n,
        "freq": freq.astype(np.int64).sum(0),
        "pairs": {
            name: (cnt[:, i].astype(np.int64).sum(0), float(prod[:, i].astype(np.float64).sum()), m)
            for i, (name, m) in enumerate(npairs.items())
        },
    }


@pytest.fixture(scope="module", params=GENS, ids=IDS)
def tallies(request):
    gen = request.param
    return _tallies(gen, 4 * T_STEPS if gen.name in DEFAULT_GENS else T_STEPS)


def _binom_z(k, n, p):
    return (k - n * p) / np.sqrt(n * p * (1 - p))


def test_bernoulli_frequencies(tallies):
    """`w < floor(q 2^32)` is on with probability `floor(q 2^32) / 2^32`: binomial z-tests over
    3.4e7 draws (1.3e8 for the default generators) for each q."""
    n = tallies["n"]
    for q, k in zip(QS, tallies["freq"], strict=True):
        z = _binom_z(int(k), n, int(q * 2**32) / 2**32)
        assert abs(z) < Z_MAX, (q, z)


def test_pair_correlations(tallies):
    """Events `w < t(q)` of consecutive words of a path, of the same word at consecutive steps
    and of neighbouring paths are independent (chi-square, 1 dof, of each 2x2 table), and the
    centred uniforms of those pairs are uncorrelated (z of the sample correlation, |z| < 5)."""
    lim = stats.chi2.isf(P_FAIL, 1)
    for name, (c, sprod, m) in tallies["pairs"].items():
        nq = len(PAIR_QS)
        for i, q in enumerate(PAIR_QS):
            both, a, b = int(c[i]), int(c[nq + i]), int(c[2 * nq + i])
            obs = np.array([both, a - both, b - both, m - a - b + both], float)
            pa, pb = a / m, b / m
            exp = m * np.array([pa * pb, pa * (1 - pb), (1 - pa) * pb, (1 - pa) * (1 - pb)])
            chi2 = float(np.sum((obs - exp) ** 2 / exp))
            assert chi2 < lim, (name, q, chi2)
        z = sprod / m * 12.0 * np.sqrt(m)  # var(u) = 1/12: correlation * sqrt(m)
        assert abs(z) < Z_MAX, (name, z)


@pytest.mark.parametrize("gen", GENS, ids=IDS)
def test_bits(gen):
    """Over 2^19 words (2^23 for the default generators): each of the 32 bit positions is 1
    with probability 1/2 (chi-square, 32 dof), and pairs of bit positions are independent (for
    each of the 496 pairs the sum of products of the +-1 bits is `sqrt(n)` N(0, 1); Bonferroni
    over the pairs)."""
    chunks = 16 if gen.name in DEFAULT_GENS else 1
    words = _draw(gen, chunks << 14, 8, 4).ravel()
    ones = np.zeros(32)
    gram = np.zeros((32, 32))
    for w in np.split(words, chunks):  # 2^19 words at a time
        # column j: bit j (little-endian bytes, each unpacked lowest bit first)
        octets = w.astype("<u4").view(np.uint8).reshape(-1, 4)
        bits = np.unpackbits(octets, axis=1, bitorder="little").astype(np.float32)
        ones += bits.sum(0, dtype=np.float64)
        s = 2 * bits - 1
        gram += (s.T @ s).astype(np.float64)  # exact: integers below 2^24
    chi2 = float(np.sum(_binom_z(ones, words.size, 0.5) ** 2))
    assert chi2 < stats.chi2.isf(P_FAIL, 32), chi2
    z = gram[np.triu_indices(32, 1)] / np.sqrt(words.size)
    zmax = stats.norm.isf(P_FAIL / 2 / len(z))
    assert np.max(np.abs(z)) < zmax, (np.max(np.abs(z)), zmax)


def test_xoshiro_seeding():
    """Distinct paths and seeds start from distinct, non-zero states; the seeding key is
    separate from the step keys (a path's first words differ from Threefry's words)."""
    key = jnp.asarray([0, 1], jnp.uint32)
    idx = jnp.arange(4096, dtype=jnp.uint32)
    # compiled as the engine runs it (op by op, each operation would compile on its own)
    st = np.stack([np.asarray(v) for v in jax.jit(X.xoshiro_seed)(key, idx)])
    assert np.all(st.any(axis=0))
    assert len({tuple(c) for c in st.T}) == 4096
    xw = _draw(X.Xoshiro128pp(), 256, 1, 2)
    tw = _draw(R.Threefry(20), 256, 1, 2)
    assert np.mean(xw == tw) < 0.01


def _plain_run(gen, paths, chunk_size=None, steps=6, model=None):
    """The plain estimator on paper4 (Markov p=0.3, q=0.6, tau=0.9) through the engine."""
    import jaxcons as jc
    from jaxcons._engine import core
    from jaxcons._estimators.plain import PlainEstimator

    m = model if model is not None else jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    est = PlainEstimator(
        model=m,
        x0=jnp.asarray([5.0, 2, 1, 1], jnp.float32),
        step_sizes=jnp.full(steps, 0.9, jnp.float32),
        x_init="fixed",
        dtype=jnp.float32,
        eps=1e-6,
    )
    plan = core.make_plan(est, paths, devices=jax.devices()[:1], chunk_size=chunk_size)
    return core.run(est, plan, np.array([0, 3], np.uint32), gen).result, plan


def test_engine_chunk_invariance():
    """Through the engine, the statistics of the per-path xoshiro128++ streams do not depend on
    the chunk, bitwise: each path runs its steps in order on one device. (Counter-based
    generators are invariant by construction, as the engine's own tests check for Threefry.)"""
    gen = X.Xoshiro128pp()
    # the paths of the run against the exact moments below: its default-chunk program serves both
    a, pa = _plain_run(gen, 20000)
    b, pb = _plain_run(gen, 20000, chunk_size=4096)
    assert pa.chunk != pb.chunk
    for k, v in a.arrays().items():
        np.testing.assert_array_equal(v, b.arrays()[k], err_msg=k)


@pytest.mark.parametrize("gen", [X.Xoshiro128pp(), PH.Philox4x32()], ids=lambda g: g.name)
def test_engine_answer_against_exact(gen):
    """E||d(k)||^2 from 20000 paths is within 5 standard errors of the exact value."""
    import jaxcons as jc

    m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    acc, _ = _plain_run(gen, 20000, model=m)
    r = jc.SimulationResult.from_moments(acc, 20000, {})
    ex = np.asarray(jc.exact_second_moments(m, 0.9, [5.0, 2, 1, 1], 6).d2)
    z = (r.mean_d2[1:] - ex[1:]) / r.se_d2[1:]
    assert np.max(np.abs(z)) < Z_MAX, z


def test_simulate_records_the_generator():
    """`simulate(rng=...)` resolves the registered alternatives and records which one ran."""
    import jaxcons as jc

    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=600, steps=3, progress=False, estimator="plain", exact="off")
    a = jc.simulate(m, 1.0, [5.0, 2, 1, 1], rng="xoshiro128++", **kw)
    assert a.metadata["rng"] == "xoshiro128++"
    assert "one stream per path" in a.metadata["prng"]
    b = jc.simulate(m, 1.0, [5.0, 2, 1, 1], rng="threefry2x32-20", **kw)
    assert b.metadata["rng"] == "threefry2x32-20"
    assert not np.array_equal(a.mean_d2, b.mean_d2)  # other words, other sample


def test_the_default_generator_follows_the_estimator_and_the_model():
    """`rng="auto"`: xoshiro128++ for plain runs of IID/Markov models, the same whichever
    kernel runs them (so a seed gives the same paths with or without the native kernel);
    Threefry-2x32-20 for the guided estimator and for models without array draws. The default
    run is the run with the resolved name, bit for bit."""
    import jaxcons as jc
    from jaxcons._simulate import auto_generator

    x0 = [5.0, 2, 1, 1]
    kw = dict(paths=600, steps=3, progress=False, exact="off")
    iid, mk = jc.IIDModel(jc.paper4(), 0.5), jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    for m in (iid, mk):
        for kernel in ("xla", "auto"):
            r = jc.simulate(m, 1.0, x0, estimator="plain", kernel=kernel, **kw)
            assert r.metadata["rng"] == "xoshiro128++", (m, kernel)
            named = jc.simulate(
                m, 1.0, x0, estimator="plain", kernel=kernel, rng="xoshiro128++", **kw
            )
            np.testing.assert_array_equal(r.mean_d2, named.mean_d2)
    g = jc.simulate(iid, 1.0, x0, estimator="guided", **{**kw, "exact": "auto"})
    assert g.metadata["rng"] == "threefry2x32-20"
    assert auto_generator(iid, "guided") == "threefry2x32-20"
    # either side of the written-out program's 64 edges: xoshiro128++ (the native kernel and
    # the array layout past it draw the same words); another model: Threefry
    from node_failure_model import NodeFailureModel

    edges = [(i, (i + 1) % 65) for i in range(65)]
    assert auto_generator(jc.IIDModel(jc.Graph(65, edges[:64]), 0.5), "plain") == "xoshiro128++"
    assert auto_generator(jc.IIDModel(jc.Graph(65, edges), 0.5), "plain") == "xoshiro128++"
    assert auto_generator(jc.MarkovModel(jc.Graph(65, edges), 0.3, 0.5), "plain") == "xoshiro128++"
    assert auto_generator(NodeFailureModel(jc.Graph(65, edges), 0.5), "plain") == "threefry2x32-20"
    # the statistical tests above draw the most words from the generators the default picks
    assert {r.metadata["rng"], g.metadata["rng"]} == set(DEFAULT_GENS)
