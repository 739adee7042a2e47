"""The per-step kernels of the Monte Carlo simulator: initial states, the consensus update and
the per-path values the statistics are made of.

Everything here is a pure `jax.numpy` function, usable inside `jit`, `vmap`, `lax.scan` and
`shard_map`. Arrays of paths keep the paths on the **minor (last) axis** (`(N, T)` states,
`(E, T)` edge indicators) so that XLA vectorises across paths. The random words come from the
engine's generator (`jaxcons._engine.rng`); edge states are drawn by the models
(`jaxcons._network`) and carried packed in bits (`MASK_BITS` edges per uint32 word).

**Edge draws.** `b_e = w_e < t(q_e)` with the uint32 threshold `t(q) = floor(q 2^32)` computed
from the float64 parameter, so `P(b_e = 1) = t(q) / 2^32` is within `2^-32` of `q`, and `q = 1`
means always on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from ._engine.rng import THREEFRY_ROUNDS, Threefry, seed_key_words, threefry2x32

__all__ = [
    "THREEFRY_ROUNDS",
    "seed_key_words",
    "threefry2x32",
]


def cumsum(x: Array, axis: int = 0, *, reverse: bool = False) -> Array:
    """Running sums of `x` along `axis`, added in index order (from the last entry with
    `reverse=True`): `np.cumsum`'s additions, so the same bits as the host's tables.

    A loop over the axis (`lax.scan`, O(n) additions). `jnp.cumsum` lowers on a CPU to a
    windowed reduction, O(n^2) additions, which XLA's CPU compiler emits as a slow loop: the
    guided samplers draw from cumulative sums over the modes or edges at every step.
    """
    v = jnp.moveaxis(jnp.asarray(x), axis, 0)
    if reverse:
        v = jnp.flip(v, 0)
    if v.shape[0] > 1:

        def add(c, row):
            c = c + row
            return c, c

        _, rest = jax.lax.scan(add, v[0], v[1:])
        v = jnp.concatenate([v[:1], rest], 0)
    if reverse:
        v = jnp.flip(v, 0)
    return jnp.moveaxis(v, 0, axis)


#: Graphs with at most this many edges get a statically unrolled update; larger ones use
#: gather + segment_sum.
UNROLL_MAX_EDGES = 64
#: Edges per uint32 word of the packed edge states.
MASK_BITS = 32


def edge_bits(
    key_words: UInt32[Array, "2"],
    path_index: UInt32[Array, " T"],
    step,
    num_edges: int,
    rounds: int = 20,
) -> UInt32[Array, "E T"]:
    """The generator's words of every edge of every path at one step, stacked: `(E, T)` uint32.

    Entry `[e, t]` is a pure function of `(seed, path_index[t], step, e)`, independent of `T` and
    of how paths are batched (the words the models draw edge `e` from).
    """
    words, _ = Threefry(rounds).words((), key_words, path_index, step, num_edges)
    return jnp.stack(words)


def open_uniform(w0, w1, dtype) -> Array:
    """Uniforms in the open interval (0, 1) from words: 24 bits for float32, 53 for float64."""
    if jnp.dtype(dtype) == jnp.float64:
        hi = (w0 >> jnp.uint32(6)).astype(jnp.float64)  # 26 bits
        lo = (w1 >> jnp.uint32(5)).astype(jnp.float64)  # 27 bits
        return ((hi * 134217728.0 + lo) + 0.5) * (2.0**-53)
    return (((w0 >> jnp.uint32(8)).astype(jnp.float32)) + 0.5) * jnp.float32(2.0**-24)


def initial_states(rng, key_words, path_index, n: int, x_init: str, x0, dtype):
    """Initial states of shape `(n, T)`.

    `x_init="fixed"`: `x0` (shape `(n,)`) for every path; `"normal"`: i.i.d. standard normal
    entries (inverse-CDF of open uniforms); `"uniform"`: i.i.d. uniform entries on (0, 1). The
    words come from `rng.node_words` (the generator of `jaxcons._engine.rng`).
    """
    t = path_index.shape[0]
    if x_init == "fixed":
        return jnp.broadcast_to(jnp.asarray(x0, dtype)[:, None], (n, t))
    w0, w1 = rng.node_words(key_words, path_index, n)
    u = open_uniform(w0, w1, dtype)
    if x_init == "uniform":
        return u.astype(dtype)
    from jax.scipy.special import ndtri

    return ndtri(u).astype(dtype)


def on_thresholds(prob: Float[Array, "..."]) -> tuple[UInt32[Array, "..."], Bool[Array, "..."]]:
    """`(t, always)` with `t = floor(prob 2^32)` (uint32) and `always = prob >= 1`.

    `b = (w < t) | always` is then on with probability `t / 2^32` (within `2^-32` of `prob`, and
    exactly 1 for `prob = 1`). `prob` is used in its own dtype (float32 `prob` is exact in the
    product since `2^32` is a power of two).
    """
    prob = jnp.asarray(prob)
    always = prob >= 1
    scaled = jnp.floor(jnp.clip(prob, 0, 1) * jnp.asarray(4294967296.0, prob.dtype))
    scaled = jnp.where(always, 0, scaled)
    return scaled.astype(jnp.uint32), always


def consensus_step(
    graph, x: Float[Array, "N T"], b: Bool[Array, "E T"], s, *, unroll: bool
) -> Float[Array, "N T"]:
    """One step `x <- W x`, `W = I - s L(k)`, in the exact-copy form.

    `x_i <- (1 - s deg_i(k)) x_i + s sum_{e=(j,i)} b_e a_e x_j` with `deg_i(k) = sum b_e a_e`:
    when `s deg_i = 1` and one in-edge is on, node `i` copies its neighbour exactly, so
    finite-time consensus is exact in floating point.

    **Arguments:** `graph` (a `Graph`; edges static, weights a leaf), `x` shape `(N, T)`, `b`
    shape `(E, T)` bool, `s` the step size (scalar), `unroll` (below). **Returns:** shape
    `(N, T)`, `x`'s dtype.

    O(|E|) per path: a statically unrolled loop over the edges (`unroll=True`; the callers
    choose it for graphs with at most `UNROLL_MAX_EDGES` edges, before tracing, so that the
    choice is part of the estimator's static fields), else gather + `segment_sum`, whose
    program does not grow with the graph. Non-finite states propagate.
    """
    if unroll:
        rows = consensus_rows(
            graph, [x[i] for i in range(graph.n)], [b[e] for e in range(graph.num_edges)], s
        )
        return jnp.stack(rows)
    order = in_edge_order(graph)
    return consensus_sorted(graph, x, b[order], s)


def in_edge_order(graph) -> np.ndarray:
    """Shape `(E,)`: the edges sorted by destination node, stably (each node's in-edges in
    their own order, the order in which `consensus_rows` adds them)."""
    return np.argsort(np.asarray(graph.dst), kind="stable")


def consensus_sorted(graph, x: Float[Array, "N T"], b_sorted: Bool[Array, "E T"], s):
    """`consensus_step` by gather and sorted segment sums, with the edge indicators given in
    `in_edge_order(graph)` (row `r` is edge `in_edge_order(graph)[r]`): the array layout's
    update, whose program does not grow with the graph. Each node adds its in-edges in edge
    order, as `consensus_rows` does."""
    dtype = x.dtype
    order = in_edge_order(graph)
    s = jnp.asarray(s, dtype)
    a = jnp.asarray(graph.weights, dtype)[order]
    src = np.asarray(graph.src)[order]
    dst = np.asarray(graph.dst)[order]
    be = jnp.where(b_sorted, a[:, None], jnp.zeros((), dtype))
    deg = jax.ops.segment_sum(be, dst, num_segments=graph.n, indices_are_sorted=True)
    acc = jax.ops.segment_sum(be * x[src], dst, num_segments=graph.n, indices_are_sorted=True)
    return (1 - s * deg) * x + s * acc


def consensus_rows(graph, rows, b_rows, s) -> tuple:
    """`consensus_step` on a state held as one `(T,)` array per node (`rows`, length `N`) with
    edge indicators `b_rows` (length `E`, each `(T,)` bool): returns the `N` new rows, with the
    same arithmetic as `consensus_step` (which stacks them). Statically unrolled over the edges;
    meant for graphs with at most `UNROLL_MAX_EDGES` edges. Keeping the rows apart lets XLA's
    CPU backend compute each node in its own vectorised loop (a stacked `(N, T)` result becomes
    one concatenation, an extra pass over the state)."""
    dtype = rows[0].dtype
    s = jnp.asarray(s, dtype)
    a = jnp.asarray(graph.weights, dtype)
    into: list[list[int]] = [[] for _ in range(graph.n)]
    for e, (_, i) in enumerate(graph.edges):
        into[i].append(e)
    out = []
    for i in range(graph.n):
        if not into[i]:
            out.append(rows[i])
            continue
        deg = None
        acc = None
        for e in into[i]:
            j = graph.edges[e][0]
            be = jnp.where(b_rows[e], a[e], jnp.zeros((), dtype))
            deg = be if deg is None else deg + be
            term = be * rows[j]
            acc = term if acc is None else acc + term
        out.append((1 - s * deg) * rows[i] + s * acc)
    return tuple(out)


# ------------------------------------------------------------------------- packed edge states
def mask_rows(masks, num_edges: int) -> list:
    """The edge indicators as `E` arrays of shape `(T,)` bool, from the packed edge states."""
    return [
        ((masks[e // MASK_BITS] >> jnp.uint32(e % MASK_BITS)) & jnp.uint32(1)).astype(bool)
        for e in range(num_edges)
    ]


def unpack_masks(masks, num_edges: int) -> Bool[Array, "E T"]:
    """`b` of shape `(E, T)` bool from the packed edge states (a tuple of rows, or one
    `(ceil(E / 32), T)` array in the array layout)."""
    if not isinstance(masks, (tuple, list)):
        return unpack_edges(masks, np.arange(num_edges))
    return jnp.stack(mask_rows(masks, num_edges))


def unpack_edges(masks, edges: np.ndarray) -> Bool[Array, "R T"]:
    """The indicators of the edges `edges` (shape `(R,)` int, static), in that order, from the
    packed `(ceil(E / 32), T)` edge states: one gather of rows and a shift."""
    edges = np.asarray(edges)
    word = jnp.asarray(masks)[edges // MASK_BITS]
    shift = jnp.asarray((edges % MASK_BITS)[:, None], jnp.uint32)
    return ((word >> shift) & jnp.uint32(1)).astype(bool)


#: Up to this many nodes, sums over the node axis are written out row by row; beyond, a fixed
#: pairwise tree over whole arrays (a program of size O(log N)). Either order is a function of
#: the node count only: XLA may order its own reduction over a major axis by the tile's shape.
ROWS_UNROLL_NODES = 64


def node_sum(a: Float[Array, "N ..."]) -> Float[Array, "..."]:
    """`a.sum(axis=0)` in an order fixed by `N` alone: written out row by row for
    `N <= ROWS_UNROLL_NODES`, else a pairwise tree (the rows padded with zeros to a power of
    two, then halved: `a[:h] + a[h:]`)."""
    n = a.shape[0]
    if n <= ROWS_UNROLL_NODES:
        out = a[0]
        for i in range(1, n):
            out = out + a[i]
        return out
    m = 1 << (n - 1).bit_length()
    if m > n:
        a = jnp.concatenate([a, jnp.zeros((m - n,) + a.shape[1:], a.dtype)])
    while a.shape[0] > 1:
        h = a.shape[0] // 2
        a = a[:h] + a[h:]
    return a[0]


# ------------------------------------------------------------------------------- statistics
def step_values(x: Float[Array, "N T"], valid: Bool[Array, " T"]):
    """The per-path values the statistics are made of: `(v0, v1)`, each shape `(T,)`.

    `x` is the state `(N, T)` or a sequence of its `N` rows (`consensus_rows`).

    `v0 = X = max_i x_i - min_i x_i` in `x`'s dtype where the path is used, `-1` elsewhere;
    `v1 = ||d||^2 = sum_i (x_i - mean(x))^2` evaluated in float64 (exact two-pass from the
    state's values; exactly 0 where `X = 0`), `0` where the path is not used. A path is used
    where `valid` and its state and squares are finite: for float32 states that is
    `isfinite(X)` (a NaN or infinite entry makes `X` non-finite, and `X^2`, `||d||^2` of
    finite float32 values cannot overflow float64);
    for float64 states `X^2` and `||d||^2` are checked too. Needs float64 enabled (the
    simulator runs its kernels inside `jax.enable_x64(True)`).
    """
    if not isinstance(x, (tuple, list)) and x.shape[0] > ROWS_UNROLL_NODES:
        return _step_values_tree(x, valid)
    rows = list(x) if isinstance(x, (tuple, list)) else [x[i] for i in range(x.shape[0])]
    n = len(rows)
    dtype = rows[0].dtype
    hi, lo = rows[0], rows[0]
    for r in rows[1:]:
        hi, lo = jnp.maximum(hi, r), jnp.minimum(lo, r)
    big_x = hi - lo
    rf = [r.astype(jnp.float64) for r in rows]
    tot = rf[0]
    for r in rf[1:]:
        tot = tot + r
    mean = tot * (1.0 / n) if n & (n - 1) == 0 else tot / n  # exact scaling for powers of two
    d2 = (rf[0] - mean) ** 2
    for r in rf[1:]:
        d2 = d2 + (r - mean) ** 2
    d2 = jnp.where(big_x == 0, 0.0, d2)  # equal entries: d = 0 (their rounded mean need not be)
    use = jnp.isfinite(big_x) & valid
    if dtype == jnp.float64:
        use = use & jnp.isfinite(big_x * big_x) & jnp.isfinite(d2)
    return jnp.where(use, big_x, jnp.asarray(-1, dtype)), jnp.where(use, d2, 0.0)


def _step_values_tree(x: Float[Array, "N T"], valid: Bool[Array, " T"]):
    """`step_values` of a large state held as one array: the same values, with the sums over
    the nodes taken by `node_sum`'s tree (so the last bit of `||d||^2` may differ from the
    written-out sum; the maximum and minimum are exact either way)."""
    n = x.shape[0]
    dtype = x.dtype
    big_x = jnp.max(x, axis=0) - jnp.min(x, axis=0)
    rf = x.astype(jnp.float64)
    tot = node_sum(rf)
    mean = tot * (1.0 / n) if n & (n - 1) == 0 else tot / n
    d2 = node_sum((rf - mean[None]) ** 2)
    d2 = jnp.where(big_x == 0, 0.0, d2)
    use = jnp.isfinite(big_x) & valid
    if dtype == jnp.float64:
        use = use & jnp.isfinite(big_x * big_x) & jnp.isfinite(d2)
    return jnp.where(use, big_x, jnp.asarray(-1, dtype)), jnp.where(use, d2, 0.0)


# ------------------------------------------------------------------ the array layout's update
class InEdgeBuckets:
    """The in-edges of every node, grouped for a gather-only update (no scatter).

    Nodes are grouped by in-degree into buckets of width `D = 1, 2, 4, ...` (a node of
    in-degree `d` goes to the bucket with `D = 2^ceil(log2 d)`, so padding at most doubles the
    work); bucket `j` holds `nodes[j]` (shape `(n_j,)`) and `edges[j]` (shape `(n_j, D_j)`,
    each node's in-edges in edge order, padded with `-1`). Nodes without in-edges keep their
    value. `inverse` puts the concatenated buckets back in node order.

    Static NumPy arrays of the graph's structure, computed once per graph (`in_edge_buckets`).
    """

    def __init__(self, graph):
        n = graph.n
        dst = np.asarray(graph.dst, np.int64)
        order = np.argsort(dst, kind="stable")
        deg = np.bincount(dst, minlength=n)
        start = np.concatenate([[0], np.cumsum(deg)[:-1]])
        width = np.where(deg > 0, 1 << np.ceil(np.log2(np.maximum(deg, 1))).astype(np.int64), 0)
        self.nodes, self.edges = [], []
        for w in np.unique(width):
            nodes = np.nonzero(width == w)[0]
            if w == 0:
                self.nodes.append(nodes)
                self.edges.append(None)
                continue
            slot = np.arange(w)[None, :]
            pos = start[nodes][:, None] + slot
            real = slot < deg[nodes][:, None]
            self.nodes.append(nodes)
            self.edges.append(np.where(real, order[np.where(real, pos, 0)], -1))
        self.inverse = np.argsort(np.concatenate(self.nodes), kind="stable")


_BUCKETS: dict = {}


def in_edge_buckets(graph) -> InEdgeBuckets:
    """`InEdgeBuckets` of `graph`, cached by its structure."""
    key = (graph.n, graph.edge_array)  # hashed once per graph (the structure's own hash)
    got = _BUCKETS.get(key)
    if got is None:
        if len(_BUCKETS) > 16:
            _BUCKETS.clear()
        got = _BUCKETS[key] = InEdgeBuckets(graph)
    return got


#: Buckets at most this wide add their in-edge slots in written-out code; wider ones (hubs) in a
#: loop over the slots, so that the program does not grow with the largest in-degree.
SLOTS_UNROLL = 16


def consensus_gather(graph, x: Float[Array, "N T"], masks, s) -> Float[Array, "N T"]:
    """`consensus_step` in the array layout: `x` shape `(N, T)`, `masks` the packed
    `(ceil(E / 32), T)` uint32 edge states.

    Gathers only, no scatter (`InEdgeBuckets`): for every bucket of nodes, slot `d` of each
    node's in-edge list contributes the row gathers of its edge bit, weight and source state,
    added slot by slot, i.e. in each node's edge order, as `consensus_rows` adds them (the same
    arithmetic; XLA may contract multiply-adds differently). Every slot is one elementwise
    expression over `(n_j, T)` that XLA fuses with its gathers into one loop, with no
    `(E, T)` intermediate. The program grows with the number of buckets (at most
    `log2(largest in-degree) + 1`) and `SLOTS_UNROLL`, not with the graph."""
    dtype = x.dtype
    bk = in_edge_buckets(graph)
    s = jnp.asarray(s, dtype)
    a = jnp.asarray(graph.weights, dtype)
    masks = jnp.asarray(masks)
    src = np.asarray(graph.src, np.int32)

    def slot(ed, real, xs, deg, acc):
        # ed: (n,) edge ids (padding: any id, with real False); xs: the sources' states
        w = masks[ed // MASK_BITS]
        on = ((w >> (ed % MASK_BITS).astype(jnp.uint32)[:, None]) & jnp.uint32(1)) != 0
        if real is not None:
            on = on & real[:, None]
        ae = a[ed][:, None]
        be = jnp.where(on, ae, jnp.zeros((), dtype))
        term = jnp.where(on, ae * xs, jnp.zeros((), dtype))
        return (be, term) if deg is None else (deg + be, acc + term)

    parts = []
    for nodes, edges in zip(bk.nodes, bk.edges, strict=True):
        xi = x[nodes]
        if edges is None:
            parts.append(xi)
            continue
        full = int((edges >= 0).all(axis=0).sum())  # slots every node of the bucket has
        e = np.maximum(edges, 0).astype(np.int32)
        width = e.shape[1]
        deg = acc = None
        for d in range(min(width, SLOTS_UNROLL)):
            real = None if d < full else jnp.asarray(edges[:, d] >= 0)
            ed = jnp.asarray(e[:, d])
            deg, acc = slot(ed, real, x[src[e[:, d]]], deg, acc)
        if width > SLOTS_UNROLL:
            tab = jnp.asarray(e.T[SLOTS_UNROLL:])  # (slots, n)
            ok = jnp.asarray((edges >= 0).T[SLOTS_UNROLL:])
            srcs = jnp.asarray(src)

            def body(d, carry, tab=tab, ok=ok, srcs=srcs):
                ed = tab[d]
                return slot(ed, ok[d], x[srcs[ed]], *carry)

            deg, acc = jax.lax.fori_loop(0, width - SLOTS_UNROLL, body, (deg, acc))
        parts.append((1 - s * deg) * xi + s * acc)
    out = jnp.concatenate(parts) if len(parts) > 1 else parts[0]
    return out[bk.inverse]
