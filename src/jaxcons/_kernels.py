"""Counter-based randomness and the per-step kernels of the Monte Carlo simulator.

Everything here is a pure `jax.numpy` function, usable inside `jit`, `vmap`, `lax.scan` and
`shard_map`. Arrays of paths keep the paths on the **minor (last) axis** (`(N, T)` states,
`(E, T)` edge indicators) so that XLA vectorises across paths.

**Randomness.** The generator is Threefry-2x32 with 20 rounds (Salmon, Moraes, Dror, Shaw,
"Parallel random numbers: as easy as 1, 2, 3", SC 2011; the Random123 library; JAX's default
generator). It is counter based: every word is a pure function of `(seed, global path index,
step, edge)`, so results do not depend on chunk sizes, tile sizes or the number of devices.
Threefry-2x32-20 passes TestU01's BigCrush with a wide margin (13 rounds is the fewest that pass;
20 is the recommended default), see the paper above, Table 2. The implementation here is our own
`jnp` code (faster on CPU than binding `jax.extend.random.threefry2x32_p`, which lowers to a
slower loop there); the tests check it against the Random123 known-answer vectors and against
`jax.extend.random.threefry_2x32`. `rounds=13` is available as a measured, documented option
(faster, still BigCrush-clean per the paper, smaller safety margin); the default is 20.

Domain separation of the counters (all words uint32):

- step key `K_k = threefry(key, (k, 0))`;
- edge words for path `p`, step `k`, edge pair `m`: `threefry(K_k, (p, m)) = (w_{2m}, w_{2m+1})`;
- initial-state key `K_init = threefry(key, (2^32 - 1, 1))`, node words
  `threefry(K_init, (p, i))`.

**Edge draws.** `b_e = w_e < t(q_e)` with the uint32 threshold `t(q) = floor(q 2^32)`, so
`P(b_e = 1) = t(q) / 2^32` is within `2^-32` of `q` (finer than float32 resolution), and `q = 1`
means always on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from ._errors import InputError

#: Threefry-2x32 rotation constants (Random123 `threefry.h`, `R_32x2_*`).
THREEFRY_ROTATIONS = (13, 15, 26, 6, 17, 29, 16, 24)
#: Threefry key-schedule parity constant.
THREEFRY_PARITY = 0x1BD11BDA
#: Rounds supported by `threefry2x32`: 20 (default, JAX's and Random123's) or 13.
THREEFRY_ROUNDS = (13, 20)
#: Graphs with at most this many edges get a statically unrolled update; larger ones use
#: gather + segment_sum.
UNROLL_MAX_EDGES = 64


def _rotl(x, r: int):
    return (x << jnp.uint32(r)) | (x >> jnp.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1, rounds: int = 20):
    """The Threefry-2x32 block function (Random123), elementwise over broadcast uint32 arrays.

    **Arguments:** `k0, k1` the two key words, `x0, x1` the two counter words (uint32 arrays,
    broadcast together); `rounds` 20 (default) or 13.

    **Returns:** the pair `(y0, y1)` of uint32 arrays of the broadcast shape.

    >>> import jax.numpy as jnp
    >>> y = threefry2x32(jnp.uint32(0x13198a2e), jnp.uint32(0x03707344),
    ...                  jnp.uint32(0x243f6a88), jnp.uint32(0x85a308d3))
    >>> [hex(int(v)) for v in y]
    ['0xc4923a9c', '0x483df7a0']
    """
    if rounds not in THREEFRY_ROUNDS:
        raise InputError(f"rounds must be one of {THREEFRY_ROUNDS}, got {rounds!r}")
    k0 = jnp.asarray(k0, jnp.uint32)
    k1 = jnp.asarray(k1, jnp.uint32)
    x0 = jnp.asarray(x0, jnp.uint32)
    x1 = jnp.asarray(x1, jnp.uint32)
    k2 = k0 ^ k1 ^ jnp.uint32(THREEFRY_PARITY)
    ks = (k0, k1, k2)
    x0 = x0 + k0
    x1 = x1 + k1
    for r in range(rounds):
        x0 = x0 + x1
        x1 = _rotl(x1, THREEFRY_ROTATIONS[r % 8])
        x1 = x1 ^ x0
        if r % 4 == 3:  # key injection after every 4 rounds
            s = (r + 1) // 4
            x0 = x0 + ks[s % 3]
            x1 = x1 + ks[(s + 1) % 3] + jnp.uint32(s)
    return x0, x1


def seed_key_words(seed) -> np.ndarray:
    """The key `(hi, lo)` (uint32, shape `(2,)`) of a seed in `[0, 2^64)`, as `PRNGKey` does."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed must be an integer in [0, 2^64), got {seed!r}")
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise InputError(f"seed must be an integer in [0, 2^64), got {seed}")
    return np.array([seed >> 32, seed & 0xFFFFFFFF], dtype=np.uint32)


def step_key(key_words: UInt32[Array, "2"], step, rounds: int = 20):
    """The key `K_k = threefry(key, (k, 0))` of step `k` (a pair of uint32 scalars)."""
    kw = jnp.asarray(key_words, jnp.uint32)
    return threefry2x32(kw[0], kw[1], jnp.asarray(step, jnp.uint32), jnp.uint32(0), rounds)


def edge_bits(
    key_words: UInt32[Array, "2"],
    path_index: UInt32[Array, " T"],
    step,
    num_edges: int,
    rounds: int = 20,
) -> UInt32[Array, "E T"]:
    """Random uint32 words for every edge of every path at one step.

    **Arguments:**

    - `key_words`: shape `(2,)` uint32, the run's key (`seed_key_words(seed)`).
    - `path_index`: shape `(T,)` uint32, the **global** indices of the paths.
    - `step`: the step `k` (scalar, may be traced).
    - `num_edges`: `E` (static).
    - `rounds`: Threefry rounds, 20 (default) or 13.

    **Returns:** shape `(E, T)` uint32; entry `[e, t]` is a pure function of
    `(seed, path_index[t], step, e)`, independent of `T` and of how paths are batched.
    """
    k0, k1 = step_key(key_words, step, rounds)
    m = (num_edges + 1) // 2
    p = jnp.asarray(path_index, jnp.uint32)
    ctr0 = jnp.broadcast_to(p[None, :], (m, p.shape[0]))
    ctr1 = jnp.broadcast_to(jnp.arange(m, dtype=jnp.uint32)[:, None], (m, p.shape[0]))
    y0, y1 = threefry2x32(k0, k1, ctr0, ctr1, rounds)
    words = jnp.stack([y0, y1], axis=1).reshape(2 * m, p.shape[0])  # rows 2m, 2m+1 interleaved
    return words[:num_edges]


def init_bits(key_words, path_index, n: int, rounds: int = 20):
    """Two uint32 words per node and path for random initial states: `(w0, w1)`, each `(n, T)`."""
    kw = jnp.asarray(key_words, jnp.uint32)
    k0, k1 = threefry2x32(kw[0], kw[1], jnp.uint32(0xFFFFFFFF), jnp.uint32(1), rounds)
    p = jnp.asarray(path_index, jnp.uint32)
    ctr0 = jnp.broadcast_to(p[None, :], (n, p.shape[0]))
    ctr1 = jnp.broadcast_to(jnp.arange(n, dtype=jnp.uint32)[:, None], (n, p.shape[0]))
    return threefry2x32(k0, k1, ctr0, ctr1, rounds)


def open_uniform(w0, w1, dtype) -> Array:
    """Uniforms in the open interval (0, 1) from words: 24 bits for float32, 53 for float64."""
    if jnp.dtype(dtype) == jnp.float64:
        hi = (w0 >> jnp.uint32(6)).astype(jnp.float64)  # 26 bits
        lo = (w1 >> jnp.uint32(5)).astype(jnp.float64)  # 27 bits
        return ((hi * 134217728.0 + lo) + 0.5) * (2.0**-53)
    return (((w0 >> jnp.uint32(8)).astype(jnp.float32)) + 0.5) * jnp.float32(2.0**-24)


def initial_states(key_words, path_index, n: int, init: str, x0, dtype, rounds: int = 20):
    """Initial states of shape `(n, T)`.

    `init="fixed"`: `x0` (shape `(n,)`) for every path; `"normal"`: i.i.d. standard normal entries
    (inverse-CDF of open uniforms); `"uniform"`: i.i.d. uniform entries on (0, 1).
    """
    t = path_index.shape[0]
    if init == "fixed":
        return jnp.broadcast_to(jnp.asarray(x0, dtype)[:, None], (n, t))
    w0, w1 = init_bits(key_words, path_index, n, rounds)
    u = open_uniform(w0, w1, dtype)
    if init == "uniform":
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


def _draw(words, thr, always):
    return (words < thr) | always


def draw_edges(model, words: UInt32[Array, "E T"], b_prev: Bool[Array, "E T"] | None):
    """Edge indicators `b(k)`, shape `(E, T)` bool, from the words of `edge_bits`.

    `b_prev=None` draws `b(0)` with `model.initial_on_prob()`; otherwise `b(k)` is drawn with
    `model.next_on_prob(b_prev)` (Markov; for i.i.d. models this is `q` whatever `b_prev`). The
    on/off probabilities are evaluated edge-wise once (`next_on_prob` of all-on and all-off edge
    vectors, valid for both models, whose chains are independent across edges) and the threshold
    is selected per path, so the i.i.d. and the memoryless Markov model (`1 - p = q` exactly in the
    dtype) compare the same words with the same thresholds: bitwise the same draws.
    """
    e = words.shape[0]
    if b_prev is None:
        thr, always = on_thresholds(model.initial_on_prob())
        return _draw(words, thr[:, None], always[:, None])
    if model.kind == "iid":
        thr, always = on_thresholds(model.stationary_on_prob())
        return _draw(words, thr[:, None], always[:, None])
    t_on, a_on = on_thresholds(model.next_on_prob(jnp.ones((e,), bool)))
    t_off, a_off = on_thresholds(model.next_on_prob(jnp.zeros((e,), bool)))
    thr = jnp.where(b_prev, t_on[:, None], t_off[:, None])
    always = jnp.where(b_prev, a_on[:, None], a_off[:, None])
    return _draw(words, thr, always)


def consensus_step(graph, x: Float[Array, "N T"], b: Bool[Array, "E T"], s) -> Float[Array, "N T"]:
    """One step `x <- W x`, `W = I - s L(k)`, in the exact-copy form (MATH.md, almost-sure part).

    `x_i <- (1 - s deg_i(k)) x_i + s sum_{e=(j,i)} b_e a_e x_j` with `deg_i(k) = sum b_e a_e`:
    when `s deg_i = 1` and one in-edge is on, node `i` copies its neighbour exactly, so
    finite-time consensus is exact in floating point.

    **Arguments:** `graph` (a `Graph`; edges static, weights a leaf), `x` shape `(N, T)`, `b`
    shape `(E, T)` bool, `s` the step size (scalar). **Returns:** shape `(N, T)`, `x`'s dtype.

    O(|E|) per path: a statically unrolled loop over the edges for graphs with at most
    `UNROLL_MAX_EDGES` edges, gather + `segment_sum` for larger ones. Non-finite states propagate.
    """
    dtype = x.dtype
    if graph.num_edges <= UNROLL_MAX_EDGES:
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


# ------------------------------------------------------------------------------ edge masks
#: Edges per uint32 mask word of `edge_masks`.
MASK_BITS = 32


def edge_masks(
    model, key_words, path_index: UInt32[Array, " T"], step, prev=None, rounds: int = 20
) -> tuple[UInt32[Array, " T"], ...]:
    """The edge indicators `b(k)` of every path packed in bits: `ceil(E / 32)` uint32 words.

    Bit `e % 32` of word `e // 32` is `b_e(k)`, bitwise equal to
    `draw_edges(model, edge_bits(key_words, path_index, step, E, rounds), b_prev)[e]` (the same
    counters, words and thresholds), where `b_prev` is unpacked from `prev` (`None` draws
    `b(0)`; for i.i.d. models `prev` is ignored). Packing matters for speed on XLA's CPU
    backend, whose fusions have one output each: every Threefry block is evaluated once, in
    one vectorised loop, and the update reads one word per path instead of recomputing the
    generator for every node it feeds.
    """
    e = model.graph.num_edges
    k0, k1 = step_key(key_words, step, rounds)
    p = jnp.asarray(path_index, jnp.uint32)
    if prev is None:
        thr, always = on_thresholds(model.initial_on_prob())
        sel = None
    elif model.kind == "iid":
        thr, always = on_thresholds(model.stationary_on_prob())
        sel = None
    else:
        t_on, a_on = on_thresholds(model.next_on_prob(jnp.ones((e,), bool)))
        t_off, a_off = on_thresholds(model.next_on_prob(jnp.zeros((e,), bool)))
        sel = (t_on, a_on, t_off, a_off)
    words = []
    for g in range(-(-e // MASK_BITS)):
        mask = None
        for m in range(g * MASK_BITS // 2, min((g + 1) * MASK_BITS // 2, (e + 1) // 2)):
            y0, y1 = threefry2x32(k0, k1, p, jnp.uint32(m), rounds)
            for j, w in enumerate((y0, y1)):
                ei = 2 * m + j
                if ei >= e:
                    break
                sh = jnp.uint32(ei % MASK_BITS)
                if sel is None:
                    b = (w < thr[ei]) | always[ei]
                else:
                    on = ((prev[g] >> sh) & jnp.uint32(1)).astype(bool)
                    t_on, a_on, t_off, a_off = sel
                    b = (w < jnp.where(on, t_on[ei], t_off[ei])) | jnp.where(
                        on, a_on[ei], a_off[ei]
                    )
                bit = b.astype(jnp.uint32) << sh
                mask = bit if mask is None else mask | bit
        words.append(mask)
    return tuple(words)


def mask_rows(masks, num_edges: int) -> list:
    """The edge indicators as `E` arrays of shape `(T,)` bool, from the words of `edge_masks`."""
    return [
        ((masks[e // MASK_BITS] >> jnp.uint32(e % MASK_BITS)) & jnp.uint32(1)).astype(bool)
        for e in range(num_edges)
    ]


def unpack_masks(masks, num_edges: int) -> Bool[Array, "E T"]:
    """`b` of shape `(E, T)` bool from the words of `edge_masks`."""
    return jnp.stack(mask_rows(masks, num_edges))


# ------------------------------------------------------------------------------- statistics
#: Columns of the per-block statistics produced by `block_statistics` / `finish_partials`.
BLOCK_COLUMNS = (
    "n_finite",  # paths with finite state (and finite squares) in the block
    "n_below",  # paths with X <= eps
    "sum_X",
    "sumsq_X",  # sums over the block's finite paths of X and X^2
    "sum_X2",
    "sumsq_X2",  # of X^2 and X^4
    "sum_d2",
    "sumsq_d2",  # of ||d||^2 and ||d||^4
    "max_X2",
    "max_d2",  # largest finite values
)
#: Lanes of the partial sums (`block_partials`): each block of paths is summed as `LANES`
#: interleaved pairwise trees, joined by a fixed pairwise tree at the end.
LANES = 4
#: `n_below` is packed with `n_finite` in one count column: `n_finite + COUNT_PACK * n_below`.
COUNT_PACK = 1024.0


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


def _pair_tree(v, axis: int, op):
    """Reduce `axis` (a power of two) by a fixed pairwise tree of slices (no reassociation)."""
    while v.shape[axis] > 1:
        h = v.shape[axis] // 2
        a = jax.lax.slice_in_dim(v, 0, h, axis=axis)
        b = jax.lax.slice_in_dim(v, h, 2 * h, axis=axis)
        v = op(a, b)
    return jax.lax.squeeze(v, (axis,))


def block_partials(v0, v1, eps, block: int, lanes: int = LANES):
    """Per-block partial statistics of one step: 8 arrays of shape `(T // block, lanes)` float64.

    Paths `t = b * block + j * lanes + l` of block `b` go to lane `l`; each lane is reduced by
    a fixed pairwise tree over `j`, so every number depends only on the block's own paths, never
    on `T`, the tile, the chunk or the device (XLA does not reassociate floating-point sums).
    Returns `(count, sum X, sum X^2, sum X^4, sum d2, sum d2^2, max v0, max d2)` with
    `count = n_used + COUNT_PACK * n_below`; `finish_partials` joins the lanes.
    """
    t = v0.shape[0]
    sh = (t // block, block // lanes, lanes)
    a = v0.reshape(sh)
    d = v1.reshape(sh)
    used = a >= 0
    xf = jnp.maximum(a, 0).astype(jnp.float64)
    x2 = xf * xf
    below = used & (a.astype(jnp.float64) <= eps)
    cnt = jnp.where(used, 1.0, 0.0) + jnp.where(below, COUNT_PACK, 0.0)
    add, mx = jnp.add, jnp.maximum
    return (
        _pair_tree(cnt, 1, add),
        _pair_tree(xf, 1, add),
        _pair_tree(x2, 1, add),
        _pair_tree(x2 * x2, 1, add),
        _pair_tree(d, 1, add),
        _pair_tree(d * d, 1, add),
        _pair_tree(a, 1, mx).astype(jnp.float64),
        _pair_tree(d, 1, mx),
    )


def finish_partials(parts) -> Float[Array, "*S nb 10"]:
    """Join the lanes of `block_partials` (each `(..., nb, lanes)`) by a fixed pairwise tree and
    lay the result out as `BLOCK_COLUMNS`: shape `(..., nb, 10)` float64."""
    ops = (jnp.add,) * 6 + (jnp.maximum,) * 2
    cnt, sx, sx2, sx4, sd, sd2, mx, md = [
        _pair_tree(p, p.ndim - 1, op) for p, op in zip(parts, ops, strict=True)
    ]
    n_below = jnp.floor(cnt / COUNT_PACK)
    n_used = cnt - COUNT_PACK * n_below
    mx = jnp.maximum(mx, 0.0)
    return jnp.stack([n_used, n_below, sx, sx2, sx2, sx4, sd, sd2, mx * mx, md], axis=-1)


def block_statistics(x: Float[Array, "N T"], valid: Bool[Array, " T"], eps, block: int):
    """Per-block statistics of one step: shape `(T // block, len(BLOCK_COLUMNS))` float64.

    The reference composition of `step_values`, `block_partials` and `finish_partials` (the
    simulator runs the same functions, spread over its scan; see `jaxcons._simulate`).
    """
    v0, v1 = step_values(x, valid)
    return finish_partials(block_partials(v0, v1, eps, block))
