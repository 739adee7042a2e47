"""Grouped edge draws: several edges from one random word, against the exact mode laws."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _kernels as K
from jaxcons._network.base import (
    GROUP_MIN_MODE_PROB,
    choose_group,
    mode_thresholds,
    pack_bits,
    top_mode,
)


def _exact_mode_probs(on):
    """Brute force: `P(mode m)` with bit `i` of `m` the state of edge `i`."""
    s = len(on)
    out = []
    for m in range(1 << s):
        p = 1.0
        for i in range(s):
            p *= on[i] if (m >> i) & 1 else 1.0 - on[i]
        out.append(p)
    return np.array(out)


def _mode_of(word, thr):
    return int(np.sum(np.uint64(word) >= thr.astype(np.uint64)))


@pytest.mark.parametrize(
    "on",
    [
        [0.5, 0.5],
        [0.3, 0.9],
        [0.25, 0.5, 0.75, 0.125],
        [1.0, 0.4],
        [0.6, 1.0, 0.7, 1.0],
        [0.3],
        [0.0, 0.0],
        [0.0, 0.7],
        [0.4, 0.0, 1.0],
    ],
)
def test_mode_thresholds_are_exact_to_2_pow_32(on):
    """The words giving mode `m` are exactly `[T_{m-1}, T_m)`; their share is within `2^-32` of
    `P(m)`, exactly 0 for modes of probability 0, and the boundary words land where they must."""
    with jax.enable_x64(True):
        thr = np.asarray(mode_thresholds(jnp.asarray(on, jnp.float64)), np.uint64)
        top = int(top_mode(jnp.asarray(on, jnp.float64)))
    exact = _exact_mode_probs(on)
    assert top == np.flatnonzero(exact > 0).max()
    # the words of mode m (count capped at the top mode): [T_{m-1}, T_m), the top mode's up to 2^32
    edges = np.concatenate([[0], thr[:top], [2**32]]).astype(np.float64)
    share = np.zeros(len(exact))
    share[: top + 1] = np.diff(edges) / 2.0**32
    assert np.all(np.abs(share - exact) <= 2.0**-32)
    assert np.all(share[exact == 0] == 0)
    for m in range(top + 1):
        lo, hi = int(edges[m]), int(edges[m + 1])
        if hi > lo:
            assert min(_mode_of(lo, thr), top) == m and min(_mode_of(hi - 1, thr), top) == m


def _draw_modes(model, words, prev=None):
    with jax.enable_x64(True):
        masks = model.draw_initial(words) if prev is None else model.draw_next(words, prev)
        return np.asarray(masks[0]) & ((1 << model.graph.num_edges) - 1)


def _words(n, count, seed=3, step=1):
    idx = jnp.arange(n, dtype=jnp.uint32)
    return tuple(K.edge_bits(K.seed_key_words(seed), idx, step, count))


@pytest.mark.parametrize("group", [2, 4])
def test_iid_grouped_draws_follow_the_product_law(group):
    """Mode frequencies of 2^19 grouped draws against the exact product law (every mode)."""
    q = [0.5, 0.3, 0.8, 0.65]
    m = jc.IIDModel(jc.paper4(), q, draw_group=group)
    assert m.words_per_step == 4 // group
    n = 1 << 19
    modes = _draw_modes(m, _words(n, m.words_per_step))
    freq = np.bincount(modes, minlength=16) / n
    exact = _exact_mode_probs(q)
    z = (freq - exact) / np.sqrt(exact * (1 - exact) / n)
    assert np.max(np.abs(z)) < 5, z


def test_iid_grouped_draw_with_a_sure_edge_never_turns_it_off():
    m = jc.IIDModel(jc.paper4(), [1.0, 0.5, 1.0, 0.3], draw_group=4)
    modes = _draw_modes(m, (jnp.array([0, 1, 2**31, 2**32 - 1], jnp.uint32),))
    assert np.all(modes & 0b0101 == 0b0101)
    modes = _draw_modes(m, _words(1 << 16, 1))
    assert np.all(modes & 0b0101 == 0b0101)


@pytest.mark.parametrize("init", ["off", "on", [0.0, 1.0, 0.0, 0.3]])
def test_markov_initial_pairs_with_sure_states(init):
    """Initial laws with probabilities 0 and 1 (modes of probability 0 at both ends of the
    order): no word, the extreme ones included, draws an impossible mode."""
    m = jc.MarkovModel(jc.paper4(), p=0.6, q=0.9, init=init, draw_group=2)
    on = np.asarray(m.initial_on_prob())
    words = jnp.array([0, 1, 2**31, 2**32 - 2, 2**32 - 1], jnp.uint32)
    modes = _draw_modes(m, (words, words))
    bits = (modes[:, None] >> np.arange(4)) & 1
    assert np.all(bits[:, on == 1.0] == 1) and np.all(bits[:, on == 0.0] == 0)
    rand = _draw_modes(m, _words(1 << 16, 2))
    bits = (rand[:, None] >> np.arange(4)) & 1
    assert np.all(bits[:, on == 1.0] == 1) and np.all(bits[:, on == 0.0] == 0)
    if 0 < on[3] < 1:
        assert abs(bits[:, 3].mean() - on[3]) < 5 * np.sqrt(on[3] * (1 - on[3]) / (1 << 16))


def test_markov_grouped_draws_follow_each_rows_law():
    """Next pair modes given every previous pair mode, against the product of the chains'
    transition probabilities (brute force over the 4 previous modes of each pair)."""
    p, q = np.array([0.6, 0.2, 0.4, 0.7]), np.array([0.9, 0.5, 0.3, 0.8])
    m = jc.MarkovModel(jc.paper4(), p=p, q=q, draw_group=2)
    assert m.words_per_step == 2
    n = 1 << 18
    words = _words(n, 2)
    for prev in itertools.product([False, True], repeat=4):
        prev_mask = pack_bits([jnp.full(n, b) for b in prev])
        modes = _draw_modes(m, words, prev_mask)
        on = np.where(prev, 1.0 - p, q)
        for pair in (0, 1):
            got = np.bincount((modes >> (2 * pair)) & 3, minlength=4) / n
            exact = _exact_mode_probs(on[2 * pair : 2 * pair + 2])
            z = (got - exact) / np.sqrt(exact * (1 - exact) / n)
            assert np.max(np.abs(z)) < 5, (prev, pair, z)


def test_markov_grouped_thresholds_are_the_rows_thresholds():
    """Exactness per row: the thresholds selected for previous mode `r` are `mode_thresholds`
    of that row's on-probabilities, so boundary words give the same modes as the row's law."""
    p, q = np.array([0.6, 0.2, 0.4, 0.7]), np.array([0.9, 0.5, 0.3, 0.8])
    m = jc.MarkovModel(jc.paper4(), p=p, q=q, draw_group=2)
    for prev in itertools.product([False, True], repeat=4):
        on = np.where(prev, 1.0 - p, q)
        with jax.enable_x64(True):
            t0 = np.asarray(mode_thresholds(jnp.asarray(on[:2])), np.int64)
        ws = np.clip(np.concatenate([t0 - 1, t0]), 0, 2**32 - 1).astype(np.uint32)
        prev_mask = pack_bits([jnp.full(ws.size, b) for b in prev])
        modes = _draw_modes(m, (jnp.asarray(ws), jnp.asarray(ws)), prev_mask) & 3
        want = [_mode_of(w, t0.astype(np.uint64)) for w in ws]
        assert modes.tolist() == want


def test_group_choice():
    g4 = jc.paper4()
    assert jc.IIDModel(g4, 0.5).draw_group == 2  # one Threefry block for four edges
    assert jc.IIDModel(jc.from_spec("cycle:32"), 0.6).draw_group == 4
    assert jc.MarkovModel(g4, p=0.6, q=0.9).draw_group == 2
    # a mode below 2^-16: the exact one-word-per-edge draw
    assert jc.IIDModel(g4, 0.001).draw_group == 1
    assert jc.MarkovModel(g4, p=0.6, q=0.002).draw_group == 1
    # zero-probability modes are fine (edges that are always on)
    assert jc.IIDModel(g4, [1.0, 1.0, 0.5, 0.5]).draw_group == 2
    assert choose_group(np.full((1, 4), 0.5), 4, markov=False, allowed=(1,)) == 1
    assert (0.5**16) >= GROUP_MIN_MODE_PROB


def test_draw_group_is_validated_and_recorded():
    with pytest.raises(jc.ModelError, match="draw_group must be None .* 1, 2, 4, got 3"):
        jc.IIDModel(jc.paper4(), 0.5, draw_group=3)
    with pytest.raises(jc.ModelError, match="draw_group must be None .* 1, 2, got 4"):
        jc.MarkovModel(jc.paper4(), p=0.6, q=0.9, draw_group=4)
    m = jc.IIDModel(jc.paper4(), 0.5, draw_group=1)
    assert m.describe()["draw_group"] == 1 and m.words_per_step == 4


@pytest.mark.parametrize("group", [1, 2, 4])
def test_simulation_with_each_group_matches_the_exact_moments(group):
    """Plain Monte Carlo of E||d(k)||^2 with each draw layout within 5 standard errors of the
    exact second moments, at every step where most paths are still active."""
    m = jc.IIDModel(jc.paper4(), 0.5, draw_group=group)
    x0 = [5.0, 2.0, 1.0, 1.0]
    r = jc.simulate(
        m, 1.0, x0, paths=20_000, steps=12, seed=11, progress=False, estimator="plain", exact="off"
    )
    exact = np.asarray(jc.exact_second_moments(m, 1.0, x0, 12).d2)
    np.testing.assert_allclose(r.mean_d2[0], exact[0], rtol=1e-6)  # x(0) is fixed: se = 0
    use = (r.frac_below_eps < 0.75) & (np.arange(13) > 0)
    z = (r.mean_d2 - exact)[use] / r.se_d2[use]
    assert use.sum() >= 5 and np.max(np.abs(z)) < 5, z


def test_groups_pack_across_mask_words():
    """E = 42 edges in groups of 4: the groups straddle no 32-bit word of the carry, and every
    edge keeps its own on-probability (per-edge q), the 11th group being a pair."""
    g = jc.cycle(42)
    q = np.linspace(0.3, 0.8, 42)
    m = jc.IIDModel(g, q, draw_group=4)
    assert m.words_per_step == 11
    n = 1 << 16
    with jax.enable_x64(True):
        masks = m.draw_initial(_words(n, 11))
        bits = np.asarray(K.unpack_masks(masks, 42))
    assert len(masks) == 2
    freq = bits.mean(axis=1)
    z = (freq - q) / np.sqrt(q * (1 - q) / n)
    assert np.max(np.abs(z)) < 5, z
    # edges 0 and 1 share a group: their co-occurrence is the product law
    co = (bits[0] & bits[1]).mean()
    assert abs(co - q[0] * q[1]) < 5 * np.sqrt(q[0] * q[1] / n)


def _group_ok_reference(on_probs, num_edges, group):
    """Every product of one factor per edge of each group, one at a time (the definition)."""
    on = np.atleast_2d(np.asarray(on_probs, np.float64))
    for e0 in range(0, num_edges, group):
        edges = range(e0, min(e0 + group, num_edges))
        factors = [np.unique(np.concatenate([on[:, e], 1.0 - on[:, e]])) for e in edges]
        for pick in itertools.product(*factors):
            if 0.0 < float(np.prod(pick)) < GROUP_MIN_MODE_PROB:
                return False
    return True


def test_group_check_against_its_definition():
    """The vectorised `group_ok` (groups of one size at once) decides as the product-by-product
    definition, on random rows (1 to 3), edge counts (partial last groups) and probabilities near
    the bound, at 0 and at 1."""
    from jaxcons._network.base import group_ok

    rng = np.random.default_rng(11)
    special = [0.0, 1.0, 0.5, 2.0**-8, 1 - 2.0**-8, 2.0**-9, 2.0**-16, 0.01, 0.99]
    seen = set()
    for _ in range(400):
        E, R = int(rng.integers(1, 12)), int(rng.integers(1, 4))
        kind = int(rng.integers(0, 3))
        if kind == 0:
            p = rng.uniform(0, 1, (R, E))
        elif kind == 1:
            p = rng.choice(special, (R, E))
        else:
            p = 10.0 ** -rng.uniform(0, 6, (R, E))
        for g in (2, 4):
            want = _group_ok_reference(p, E, g)
            assert group_ok(p, E, g) == want, (p, E, g)
            seen.add(want)
    assert seen == {True, False}
