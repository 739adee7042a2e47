"""Draw tables: the uint32 thresholds the edge draws compare random words against.

A model whose edges are independent given the previous step (`IIDModel`, `MarkovModel`) draws
group `i` of `g = draw_group` consecutive edges from one word by comparing the word with the
group's cumulative mode thresholds (`jaxcons._network.base.mode_thresholds`). Those thresholds
depend on the parameters only, so they are computed once, on the host, and handed to the
compiled programs (the engine's XLA program and the native kernel) as arrays: the program then
holds the comparisons and none of the float64 arithmetic that makes the thresholds (which would
be one small kernel per group and law for XLA to compile).

**Layout** (shared by the XLA draws and the native kernel): uint32, shape `(G, R, 2^g)`, one
row per law of a group: `R = 1` for independent edges (`table0`, the initial law, and the
i.i.d. law), `R = 2^g` for two-state chains (row `r`: the law given previous group mode `r`,
bit `j` = edge `e0 + j` was on). Row entries: for `g = 1`, `(floor(q 2^32), [q >= 1])`
(`jaxcons._kernels.on_thresholds`); for `g > 1`, the group's `2^s - 1` thresholds (`s` its own
size, smaller for the last group) padded with `2^32 - 1` to `2^g - 1` entries, then the cap of
the mode count (`top_mode` for independent laws, `2^s - 1` for chains, none of whose modes has
probability 0).

`traced_tables` computes them with `jnp` (traced parameters give traced tables: the models'
`draw_initial` / `draw_next`); `host_tables` with NumPy, the same float64 operations in the same
order (products over a group's edges left to right, then the running sum), hence the same bits
(tested). `draw_rows` / `draw_array` draw from a table in the written-out and the array layout,
exactly as the models' own draws do.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, UInt32

from .._kernels import MASK_BITS, on_thresholds
from . import arrays
from .base import (
    _count_at_least,
    _place,
    _select_by_bits,
    draw_groups,
    mode_thresholds,
    pack_bits,
    top_mode,
    unpack_bit,
)

_TWO32 = 4294967296.0


def _rows_for(p_on, p_off, e0: int, s: int, group: int, xp):
    """The `2^g` rows of on-probabilities of a chain group (previous mode `r`, bit `j` = edge
    `e0 + j` was on: `p_on` where it was, else `p_off`)."""
    out = []
    for r in range(1 << group):
        was_on = np.array([(r >> j) & 1 for j in range(s)], bool)
        out.append(xp.where(was_on, p_on[e0 : e0 + s], p_off[e0 : e0 + s]))
    return out


# ----------------------------------------------------------------------------- traced (jnp)
def _traced_table(num_edges: int, group: int, prob_rows, caps_top: bool):
    slots = 1 << group
    groups = []
    for e0, s in draw_groups(num_edges, group):
        rows = []
        for prob in prob_rows(e0, s):
            if group == 1:
                t, always = on_thresholds(prob)
                rows.append(jnp.stack([t[0], always[0].astype(jnp.uint32)]))
            else:
                thr = mode_thresholds(prob)
                pad = jnp.full((slots - 1 - thr.shape[0],), 0xFFFFFFFF, jnp.uint32)
                cap = top_mode(prob) if caps_top else jnp.uint32((1 << s) - 1)
                rows.append(jnp.concatenate([thr, pad, jnp.reshape(cap, (1,))]))
        groups.append(jnp.stack(rows))
    return jnp.stack(groups)


def traced_independent_table(prob, group: int) -> UInt32[Array, "G 1 S"]:
    """The table of independent edges with on-probabilities `prob` (shape `(E,)`), in `jnp`."""
    prob = jnp.asarray(prob, jnp.float64)
    return _traced_table(prob.shape[0], group, lambda e0, s: [prob[e0 : e0 + s]], True)


def traced_chain_table(p_on, p_off, group: int) -> UInt32[Array, "G R S"]:
    """The table of two-state chains (edge `e` on with `p_on[e]` if it was on, else
    `p_off[e]`), one row per previous group mode, in `jnp`."""
    p_on = jnp.asarray(p_on, jnp.float64)
    p_off = jnp.asarray(p_off, jnp.float64)
    return _traced_table(
        p_on.shape[0], group, lambda e0, s: _rows_for(p_on, p_off, e0, s, group, jnp), False
    )


# ------------------------------------------------------------------------------ host (NumPy)
def _host_entries(prob, group: int, caps_top: bool) -> list:
    slots = 1 << group
    if group == 1:
        q = prob[0]
        always = q >= 1
        t = 0.0 if always else np.floor(min(max(q, 0.0), 1.0) * _TWO32)
        return [np.uint32(t), np.uint32(always)]
    s = prob.shape[0]
    probs = []
    for mode in range(1 << s):
        pm = None
        for i in range(s):
            f = prob[i] if (mode >> i) & 1 else 1.0 - prob[i]
            pm = f if pm is None else pm * f
        probs.append(pm)
    cum = np.cumsum(np.asarray(probs, np.float64))[:-1]
    thr = np.clip(np.floor(np.clip(cum, 0.0, 1.0) * _TWO32), 0, 4294967295.0)
    cap = np.sum(cum < 1.0) if caps_top else (1 << s) - 1
    return list(thr.astype(np.uint32)) + [0xFFFFFFFF] * (slots - 1 - thr.shape[0]) + [cap]


def host_independent_table(prob, group: int) -> np.ndarray:
    """`traced_independent_table` computed in NumPy on the host: the same bits."""
    prob = np.asarray(prob, np.float64)
    return np.array(
        [
            [_host_entries(prob[e0 : e0 + s], group, True)]
            for e0, s in draw_groups(prob.shape[0], group)
        ],
        np.uint32,
    )


def host_chain_table(p_on, p_off, group: int) -> np.ndarray:
    """`traced_chain_table` computed in NumPy on the host: the same bits."""
    p_on = np.asarray(p_on, np.float64)
    p_off = np.asarray(p_off, np.float64)
    return np.array(
        [
            [_host_entries(row, group, False) for row in _rows_for(p_on, p_off, e0, s, group, np)]
            for e0, s in draw_groups(p_on.shape[0], group)
        ],
        np.uint32,
    )


# ------------------------------------------------------------------------- drawing from them
def draw_rows(words, prev, table, group: int, num_edges: int) -> tuple:
    """The packed edge states (the written-out layout: a tuple of `ceil(E / 32)` uint32 `(T,)`
    words) drawn from `words` (one `(T,)` word per group) with `table` (shape `(G, R, 2^g)`):
    independent edges for `R = 1` (`prev` unused), else two-state chains given the packed
    previous states `prev`. The bits of `draw_grouped_independent` / `draw_grouped_two_state`
    with the thresholds those compute from the probabilities."""
    chain = table.shape[1] > 1
    groups = draw_groups(num_edges, group)
    if group == 1:
        bits = []
        for e, w in enumerate(words[: len(groups)]):
            if chain:
                on = unpack_bit(prev, e)
                t = jnp.where(on, table[e, 1, 0], table[e, 0, 0])
                a = jnp.where(on, table[e, 1, 1], table[e, 0, 1]) != 0
            else:
                t, a = table[e, 0, 0], table[e, 0, 1] != 0
            bits.append((w < t) | a)
        return pack_bits(bits)
    out = []
    for i, (e0, s) in enumerate(groups):
        k = (1 << s) - 1  # the group's own thresholds (the others are padding)
        if chain:
            r = (prev[e0 // MASK_BITS] >> jnp.uint32(e0 % MASK_BITS)) & jnp.uint32(k)
            thr = [
                _select_by_bits(r, s, [table[i, row, j] for row in range(k + 1)]) for j in range(k)
            ]
            out.append((e0, _count_at_least(words[i], thr)))  # no mode of a chain is impossible
        else:
            m = _count_at_least(words[i], [table[i, 0, j] for j in range(k)])
            out.append((e0, jnp.minimum(m, table[i, 0, -1])))
    return _place(out)


def draw_array(words, prev, table, group: int, num_edges: int) -> UInt32[Array, "W T"]:
    """`draw_rows` in the array layout (`jaxcons._network.arrays`): `words` one `(G, T)`
    array, `prev` and the result packed `(ceil(E / 32), T)` arrays; the same bits."""
    table = jnp.asarray(table)
    chain = table.shape[1] > 1
    if group == 1:
        if chain:
            on = arrays.unpack(prev, num_edges)
            thr = jnp.where(on, table[:, 1, 0:1], table[:, 0, 0:1])
            always = jnp.where(on, table[:, 1, 1:2], table[:, 0, 1:2]) != 0
        else:
            thr, always = table[:, 0, 0:1], table[:, 0, 1:2] != 0
        return arrays.pack_modes(((words < thr) | always).astype(jnp.uint32), 1)
    if not chain:
        modes = arrays.count_modes(words, table[:, 0, :-1], table[:, 0, -1])
        return arrays.pack_modes(modes, group)
    r = arrays.group_of(prev, words.shape[0], group)
    m = None
    for j in range((1 << group) - 1):
        t = table[:, 0, j : j + 1]
        for row in range(1, 1 << group):
            t = jnp.where(r == jnp.uint32(row), table[:, row, j : j + 1], t)
        c = (words >= t).astype(jnp.uint32)
        m = c if m is None else m + c
    # the last group's padded thresholds are reached only by the word 2^32 - 1, which its cap
    # (every one of its own modes possible) undoes
    return arrays.pack_modes(jnp.minimum(m, table[:, 0, -1:]), group)


class TableDraws:
    """A model's draws from its `tables` (`(table0, table)`, the model's `draw_tables()`): a
    stand-in for the model where an estimator draws (`TileContext.draw_edges(draws, ...)`),
    with the model's `words_per_step` and the bits of its `draw_initial` / `draw_next` (and
    their array forms)."""

    def __init__(self, model, tables):
        self.tables = tables
        self.words_per_step = model.words_per_step
        self._group = model.draw_group
        self._edges = model.num_edges

    def draw_initial(self, words) -> tuple:
        return draw_rows(words, None, self.tables[0], self._group, self._edges)

    def draw_next(self, words, prev) -> tuple:
        return draw_rows(words, prev, self.tables[1], self._group, self._edges)

    def draw_initial_array(self, words):
        return draw_array(words, None, self.tables[0], self._group, self._edges)

    def draw_next_array(self, words, prev):
        return draw_array(words, prev, self.tables[1], self._group, self._edges)
