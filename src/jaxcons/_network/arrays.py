"""Edge draws on whole arrays: the large-graph layout of the models' draws.

The written-out draws of `jaxcons._network.base` build one small expression per edge group, so
the compiled step grows with the edge count. Here the same draws act on arrays whose leading
axis runs over the groups: the step's words are one `(G, T)` uint32 array (`G` words per path),
the thresholds a `(G, 2^g - 1)` table, and the packed edge states one `(W, T)` array
(`W = ceil(E / 32)`) instead of a tuple of `W` rows. The program has the same size for every
edge count.

Every function here returns exactly what its written-out counterpart returns, bit for bit: the
same thresholds (the same float64 arithmetic per group: `_mode_cum` for a full group, and for a
shorter last group its own table padded with thresholds no word reaches), the same mode counts
(comparisons are exact), the same packing. The tests compare the two on random parameters.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, UInt32

from .._kernels import MASK_BITS, on_thresholds

_NEVER = np.uint32(0xFFFFFFFF)  # a threshold only the word 2^32 - 1 reaches (then capped)


def _mode_cum_rows(on):
    """`_mode_cum` for every row of `on` (shape `(G, s)` float64): shape `(G, 2^s - 1)`."""
    s = on.shape[-1]
    bits = ((np.arange(1 << s)[:, None] >> np.arange(s)[None, :]) & 1).astype(bool)
    probs = jnp.prod(jnp.where(bits[None], on[:, None, :], 1.0 - on[:, None, :]), axis=-1)
    return jnp.cumsum(probs, axis=-1)[:, :-1]


def _tables_from_cum(cum):
    thr = jnp.floor(jnp.clip(cum, 0.0, 1.0) * 4294967296.0).clip(0, 4294967295.0)
    return thr.astype(jnp.uint32), jnp.sum(cum < 1.0, axis=-1).astype(jnp.uint32)


def group_tables(prob, group: int) -> tuple[UInt32[Array, "G J"], UInt32[Array, " G"]]:
    """`(thresholds, top)` of the grouped draw of independent edges with on-probabilities
    `prob` (shape `(E,)` float64), `group` (2 or 4) consecutive edges per word: row `i` holds
    the `2^group - 1` thresholds of group `i` (`jaxcons._network.base.mode_thresholds`) and
    `top[i]` its largest possible mode. A shorter last group has its own thresholds, padded
    with `2^32 - 1`, and its own cap."""
    prob = jnp.asarray(prob, jnp.float64)
    e = prob.shape[0]
    full = e // group
    thr_parts, top_parts = [], []
    if full:
        t, top = _tables_from_cum(_mode_cum_rows(prob[: full * group].reshape(full, group)))
        thr_parts.append(t)
        top_parts.append(top)
    rem = e - full * group
    if rem:
        t, top = _tables_from_cum(_mode_cum_rows(prob[full * group :][None, :]))
        pad = jnp.full((1, (1 << group) - (1 << rem)), _NEVER, jnp.uint32)
        thr_parts.append(jnp.concatenate([t, pad], axis=1))
        top_parts.append(top)
    return jnp.concatenate(thr_parts), jnp.concatenate(top_parts)


def count_modes(words, thr, top):
    """The drawn modes `min(#{j : w >= thr[:, j]}, top)`, shape `(G, T)` uint32, for words of
    shape `(G, T)` and a `(G, J)` threshold table."""
    m = None
    for j in range(thr.shape[1]):
        c = (words >= thr[:, j : j + 1]).astype(jnp.uint32)
        m = c if m is None else m + c
    return jnp.minimum(m, top[:, None])


def pack_modes(modes, group: int) -> UInt32[Array, "W T"]:
    """Pack `(G, T)` modes of `group` bits each (group `i` at bit `i * group`) into `(W, T)`."""
    per = MASK_BITS // group
    g, t = modes.shape
    w = -(-g // per)
    m = jnp.concatenate([modes, jnp.zeros((w * per - g, t), jnp.uint32)]).reshape(w, per, t)
    out = m[:, 0]
    for i in range(1, per):
        out = out | (m[:, i] << jnp.uint32(i * group))
    return out


def unpack(masks, num_edges: int) -> Bool[Array, "E T"]:
    """The edge indicators `(E, T)` bool from the packed `(W, T)` edge states."""
    e = np.arange(num_edges)
    word = jnp.asarray(masks)[e // MASK_BITS]
    return ((word >> jnp.asarray((e % MASK_BITS)[:, None], jnp.uint32)) & jnp.uint32(1)).astype(
        bool
    )


def group_of(masks, num_groups: int, group: int):
    """The previous mode of each group, `(G, T)` uint32, from the packed `(W, T)` states."""
    first = np.arange(num_groups) * group
    word = jnp.asarray(masks)[first // MASK_BITS]
    shift = jnp.asarray((first % MASK_BITS)[:, None], jnp.uint32)
    return (word >> shift) & jnp.uint32((1 << group) - 1)


def draw_independent(words, prob, group: int) -> UInt32[Array, "W T"]:
    """`draw_grouped_independent` on arrays: `words` shape `(ceil(E / group), T)`, `prob`
    shape `(E,)`; returns the packed `(W, T)` edge states."""
    prob = jnp.asarray(prob, jnp.float64)
    if group == 1:
        thr, always = on_thresholds(prob)
        bits = (words < thr[:, None]) | always[:, None]
        return pack_modes(bits.astype(jnp.uint32), 1)
    thr, top = group_tables(prob, group)
    return pack_modes(count_modes(words, thr, top), group)


def draw_two_state(words, prev, prob_on, prob_off, group: int) -> UInt32[Array, "W T"]:
    """`draw_grouped_two_state` on arrays: the next packed states given the previous packed
    `(W, T)` states `prev` (edge `e` on with `prob_on[e]` if it was on, else `prob_off[e]`)."""
    p_on = jnp.asarray(prob_on, jnp.float64)
    p_off = jnp.asarray(prob_off, jnp.float64)
    e = p_on.shape[0]
    if group == 1:
        t_on, a_on = on_thresholds(p_on)
        t_off, a_off = on_thresholds(p_off)
        on = unpack(prev, e)
        thr = jnp.where(on, t_on[:, None], t_off[:, None])
        bits = (words < thr) | jnp.where(on, a_on[:, None], a_off[:, None])
        return pack_modes(bits.astype(jnp.uint32), 1)
    ng = words.shape[0]
    r = group_of(prev, ng, group)
    rows = []  # the tables of every previous mode of a group: bit i = edge e0 + i was on
    for prev_mode in range(1 << group):
        was_on = np.array([(prev_mode >> j) & 1 for j in range(group)], bool)
        sel = np.tile(was_on, ng)[:e]
        rows.append(group_tables(jnp.where(sel, p_on, p_off), group))
    m = None
    for j in range((1 << group) - 1):
        t = rows[0][0][:, j : j + 1]
        for prev_mode in range(1, 1 << group):
            t = jnp.where(r == jnp.uint32(prev_mode), rows[prev_mode][0][:, j : j + 1], t)
        c = (words >= t).astype(jnp.uint32)
        m = c if m is None else m + c
    # a chain's every mode has positive probability (MarkovModel: p, q in (0, 1)), so the
    # written-out draw never caps; the last group's padded thresholds are never reached but by
    # the word 2^32 - 1, which the cap of its own table (all modes possible) undoes
    top = rows[0][1]
    return pack_modes(jnp.minimum(m, top[:, None]), group)
