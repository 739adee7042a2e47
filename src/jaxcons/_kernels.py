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
    graph, x: Float[Array, "N T"], b: Bool[Array, "E T"], s, unroll: bool | None = None
) -> Float[Array, "N T"]:
    """One step `x <- W x`, `W = I - s L(k)`, in the exact-copy form.

    `x_i <- (1 - s deg_i(k)) x_i + s sum_{e=(j,i)} b_e a_e x_j` with `deg_i(k) = sum b_e a_e`:
    when `s deg_i = 1` and one in-edge is on, node `i` copies its neighbour exactly, so
    finite-time consensus is exact in floating point.

    **Arguments:** `graph` (a `Graph`; edges static, weights a leaf), `x` shape `(N, T)`, `b`
    shape `(E, T)` bool, `s` the step size (scalar), `unroll` (below). **Returns:** shape
    `(N, T)`, `x`'s dtype.

    O(|E|) per path: a statically unrolled loop over the edges (`unroll=True`; the default for
    graphs with at most `UNROLL_MAX_EDGES` edges), else gather + `segment_sum`, whose program
    does not grow with the graph. Non-finite states propagate.
    """
    dtype = x.dtype
    if unroll is None:
        unroll = graph.num_edges <= UNROLL_MAX_EDGES
    if unroll:
        rows = consensus_rows(
            graph, [x[i] for i in range(graph.n)], [b[e] for e in range(graph.num_edges)], s
        )
        return jnp.stack(rows)
    s = jnp.asarray(s, dtype)
    a = jnp.asarray(graph.weights, dtype)
    src = np.asarray(graph.src)
    dst = np.asarray(graph.dst)
    be = jnp.where(b, a[:, None], jnp.zeros((), dtype))
    deg = jax.ops.segment_sum(be, dst, num_segments=graph.n)
    acc = jax.ops.segment_sum(be * x[src], dst, num_segments=graph.n)
    return (1 - s * deg) * x + s * acc


def consensus_rows(graph, rows, b_rows, s) -> tuple:
    """`consensus_step` on a state held as one `(T,)` array per node (`rows`, length `N`) with
    edge indicators `b_rows` (length `E`, each `(T,)` bool): returns the `N` new rows, with the
    same arithmetic as `consensus_step` (which stacks them). Statically unrolled over the edges;
    meant for graphs with at most `UNROLL_MAX_EDGES` edges. Keeping the rows apart lets XLA's
    CPU backend compute each node in its own vectorised loop (a stacked `(N, T)` result becomes
    one concatenation, several times slower)."""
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
    """`b` of shape `(E, T)` bool from the packed edge states."""
    return jnp.stack(mask_rows(masks, num_edges))


# ------------------------------------------------------------------------------- statistics
def step_values(x: Float[Array, "N T"], valid: Bool[Array, " T"]):
    """The per-path values the statistics are made of: `(v0, v1)`, each shape `(T,)`.

    `x` is the state `(N, T)` or a sequence of its `N` rows (`consensus_rows`).

    `v0 = X = max_i x_i - min_i x_i` in `x`'s dtype where the path is used, `-1` elsewhere;
    `v1 = ||d||^2 = sum_i (x_i - mean(x))^2` evaluated in float64 (exact two-pass from the
    state's values), `0` where the path is not used. A path is used where `valid` and its state
    and squares are finite: for float32 states that is `isfinite(X)` (a NaN or infinite entry
    makes `X` non-finite, and `X^2`, `||d||^2` of finite float32 values cannot overflow float64);
    for float64 states `X^2` and `||d||^2` are checked too. Needs float64 enabled (the
    simulator runs its kernels inside `jax.enable_x64(True)`).
    """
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
    use = jnp.isfinite(big_x) & valid
    if dtype == jnp.float64:
        use = use & jnp.isfinite(big_x * big_x) & jnp.isfinite(d2)
    return jnp.where(use, big_x, jnp.asarray(-1, dtype)), jnp.where(use, d2, 0.0)
