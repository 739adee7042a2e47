"""The grouped i.i.d. proposal: the edge-by-edge sampler with `H y` kept per node block.

`iid_edges_step` (in `guided_edges`) draws the edges one after the other and keeps `g = H y` exact
with one rank-one update per edge: `O(|E| N)` per path-step. Every edge `e = (j, i)` changes only
`y_i`, so with the edges ordered by destination (`GroupLayout`):

- the change of `y' H y` from edge `e` into `i` is `2 alpha g_i + alpha^2 H_ii`, which needs only
  `g_i`;
- the nodes are cut into blocks of `B`; at the start of a block `g` is exact; inside it, node
  `i`'s current `g_i` is its block-start value plus `H[i, blk] Delta` (`Delta`: the changes of
  `y` already drawn in this block, a `B`-vector per path), and during `i`'s own edges only the
  term `Delta_i H_ii` moves;
- after the block, `g += H[:, blk] Delta`: one `(N, B) x (B, T)` matrix product.

A step then costs `O(N^2 + N B + |E|)` per path, the `N^2` as matrix products over the paths.
The drawn law is the same as edge by edge (`Q(b | x) ∝ P(b) V_{k+1}(W_b x)`, for any order of
the edges: each edge is drawn from its exact conditional given those before it), and the
likelihood ratio uses the proposal's actual quantised probabilities, whatever the precision of
`g` (`gemm_dtype`): the estimator is unbiased for any `H`, only its variance depends on them.

The edges run as one loop per block (one edge per iteration: unrolled, XLA fuses the chain of
draws and recomputes it edge after edge), padded to the most edges into one block.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from .guided_draw import bit_ratio, draw_bit, edge_setup

#: Most nodes per block of the grouped proposal (the inner dimension of its matrix products;
#: larger blocks make the products faster and the per-node corrections `H[i, blk] Delta`
#: dearer). The nodes are cut into `ceil(N / GROUP_BLOCK)` blocks of equal size.
GROUP_BLOCK = 64


@dataclasses.dataclass(frozen=True)
class GroupLayout:
    """The static layout of the grouped proposal (host NumPy; built by `group_layout`).

    - `n`: nodes; `block`: nodes per block `B`; `blocks`: `nb`, with `nb B >= n` (the padded
      nodes have no edges); `width`: positions per block `P` (the most edges into one block).
    - `edge`: shape `(nb, P)` int, the edge (index in the graph's order) at each position, by
      destination and in the graph's order within a node; `E` for padding (padding has
      `q = 0` and no change: it draws "off" with probability 1 and contributes nothing).
    - `local`: shape `(nb, P)` int, the position's destination within its block.
    - `first`: shape `(nb, P)` bool, whether the position is its node's first edge (where
      `g_i` is read).
    - `pos`: shape `(E,)`, the flat position of each edge in `edge` (to put the bits back in
      the graph's order).
    """

    n: int
    block: int
    blocks: int
    width: int
    edge: np.ndarray
    local: np.ndarray
    first: np.ndarray
    pos: np.ndarray

    @property
    def padded_nodes(self) -> int:
        return self.blocks * self.block

    @property
    def positions(self) -> int:
        return self.blocks * self.width


@functools.lru_cache(maxsize=16)
def _layout_cached(n: int, dst: tuple, block: int) -> GroupLayout:
    d = np.asarray(dst, np.int64)
    E = d.shape[0]
    nb = max(1, math.ceil(n / max(1, int(block))))
    B = math.ceil(n / nb)  # blocks as even as possible (each padded to the fullest one)
    order = np.argsort(d, kind="stable")  # edges by destination, graph order within a node
    ds = d[order]
    bk = ds // B
    per_block = np.bincount(bk, minlength=nb)
    P = max(1, int(per_block.max()) if E else 1)
    start = np.concatenate([[0], np.cumsum(per_block)])
    col = np.arange(E) - start[bk]
    edge = np.full((nb, P), E, np.int64)
    local = np.zeros((nb, P), np.int64)
    first = np.zeros((nb, P), bool)
    edge[bk, col] = order
    local[bk, col] = ds % B
    first[bk, col] = np.concatenate([[True], ds[1:] != ds[:-1]]) if E else []
    pos = np.empty(E, np.int64)
    pos[order] = bk * P + col
    return GroupLayout(n, B, nb, P, edge, local, first, pos)


def group_layout(n: int, dst, block: int | None = None) -> GroupLayout:
    """The `GroupLayout` of a graph with `n` nodes and edge destinations `dst`, `block` nodes
    per block (default `GROUP_BLOCK`; cached)."""
    block = GROUP_BLOCK if block is None else block
    return _layout_cached(int(n), tuple(int(v) for v in dst), int(block))


def iid_grouped_step(
    x: Float[Array, "N T"],
    H: Float[Array, "N N"],
    s,
    q: Float[Array, " E"] | Float[Array, "E T"],
    a: Float[Array, " E"],
    src: np.ndarray,
    dst: np.ndarray,
    words: UInt32[Array, "E T"] | None = None,
    forced: Bool[Array, "E T"] | None = None,
    delta=0.0,
    layout: GroupLayout | None = None,
    gemm_dtype=jnp.float64,
) -> tuple[Bool[Array, "E T"], Float[Array, " T"], Float[Array, " T"]]:
    """Draw the edge bits of one i.i.d. step from the guided proposal, grouped by destination.

    The arguments and returns are those of `guided_edges.iid_edges_step` (`b` shape `(E, T)` in the
    graph's edge order, `log_ratio = log P(b) - log Q(b | x)`, `u = E_P[V_{k+1}(W_b x)]`), plus
    `q` may also have shape `(E, T)`: each path's own on-probabilities (independent edges
    given the path, as a Markov step given the current edge states), plus
    `layout` (default `group_layout(N, dst)`) and `gemm_dtype`, the dtype of `g = H y` and its
    matrix products (float32 is twice as fast; the bits' probabilities and the likelihood ratio
    stay float64 and exact for the probabilities actually used).
    """
    N, T = x.shape
    E = int(len(src))
    lay = group_layout(N, dst) if layout is None else layout
    B, nb = lay.block, lay.blocks
    Np = lay.padded_nodes
    f64 = jnp.float64
    # q: (E, 1), or (E, T): per-path probabilities
    _, _, q, dx, _, var, y = edge_setup(x, H, s, q, a, src, dst)
    s = jnp.asarray(s, f64)
    Hd = jnp.asarray(H)
    Hg = jnp.pad(Hd.astype(gemm_dtype), ((0, Np - N), (0, Np - N)))
    yp = jnp.pad(y, ((0, Np - N), (0, 0)))
    g = jnp.dot(Hg, yp.astype(gemm_dtype), precision="highest")  # (Np, T)
    yHy = jnp.sum(yp * g.astype(f64), 0)
    u0 = yHy + jnp.sum(var, 0)
    if E == 0:
        return jnp.zeros((0, T), bool), jnp.zeros(T, f64), u0
    sample = forced is None
    # the padded layout: one extra "edge" E with q = 0, no change, no variance
    P = lay.width
    eidx = jnp.asarray(lay.edge)  # (nb, P)
    qp = jnp.concatenate([q, jnp.zeros((1, q.shape[1]), f64)])[eidx]  # (nb, P, 1 or T)
    dxp = jnp.concatenate([dx, jnp.zeros((1, T), f64)])[eidx]  # (nb, P, T)
    varp = jnp.concatenate([var, jnp.zeros((1, T), f64)])[eidx]
    # the variance of the edges after each position: within its block, then the later blocks
    within = jnp.flip(jnp.cumsum(jnp.flip(varp, 1), 1), 1) - varp
    bsum = jnp.sum(varp, 1)  # (nb, T)
    later = jnp.flip(jnp.cumsum(jnp.flip(bsum, 0), 0), 0) - bsum
    tail = within + later[:, None, :]
    if sample:
        picks = jnp.concatenate([words, jnp.zeros((1, T), words.dtype)])[eidx]
    else:
        picks = jnp.concatenate([forced, jnp.zeros((1, T), bool)])[eidx]
    loc = jnp.asarray(lay.local, jnp.int32)  # (nb, P)
    fst = jnp.asarray(lay.first)
    blk = jnp.arange(nb, dtype=jnp.int32) * B

    def block(carry, xs):
        g, yHy, logr = carry
        j0, lj, fj, qj, dj, tj, pj = xs
        gb = jax.lax.dynamic_slice_in_dim(g, j0, B, 0).astype(f64)  # (B, T)
        Hcol = jax.lax.dynamic_slice_in_dim(Hg, j0, B, 1)  # (Np, B)
        Hbb = jax.lax.dynamic_slice_in_dim(Hcol, j0, B, 0).astype(f64)  # (B, B)

        def edge(c, xe):  # one edge (a loop: the carried values are materialised per edge)
            yHy, hyi, logr, ratio, Dl = c
            li, fe, qe, de, te, pick = xe
            hii = Hbb[li, li]

            def read(_):  # at a node's first edge: g_i now (its block-start value plus the
                # block's drawn changes), and the node before's likelihood ratio into the log
                hrow = jax.lax.dynamic_index_in_dim(Hbb, li, 0, keepdims=False)
                gi = jax.lax.dynamic_index_in_dim(gb, li, 0, keepdims=False)
                gi = gi + jnp.dot(hrow, Dl, precision="highest")
                return gi, logr + jnp.log(ratio), jnp.ones_like(ratio)

            hyi, logr, ratio = jax.lax.cond(fe, read, lambda _: (hyi, logr, ratio), None)
            al1 = s * (qe - 1.0) * de
            al0 = s * qe * de
            v1 = yHy + 2.0 * al1 * hyi + al1 * al1 * hii + te
            v0 = yHy + 2.0 * al0 * hyi + al0 * al0 * hii + te
            b, pa = draw_bit(qe, v1, v0, pick, sample, delta, materialise=True)
            # the ratio of one node's edges as a product (a node's product far inside
            # float64's range): one log per node instead of one per edge
            ratio = ratio * bit_ratio(b, pa, qe)
            al = jnp.where(b, al1, al0)
            yHy = yHy + 2.0 * al * hyi + al * al * hii
            row = jax.lax.dynamic_index_in_dim(Dl, li, 0, keepdims=False)
            Dl = jax.lax.dynamic_update_index_in_dim(Dl, row + al, li, 0)  # one row, in place
            return (yHy, hyi + al * hii, logr, ratio, Dl), b

        ones = jnp.ones(T, f64)
        c0 = (yHy, jnp.zeros(T, f64), logr, ones, jnp.zeros((B, T), f64))
        (yHy, _, logr, ratio, Dl), bj = jax.lax.scan(edge, c0, (lj, fj, qj, dj, tj, pj))
        logr = logr + jnp.log(ratio)
        g = g + jnp.dot(Hcol, Dl.astype(gemm_dtype), precision="highest")
        return (g, yHy, logr), bj

    init = (g, yHy, jnp.zeros(T, f64))
    xs = (blk, loc, fst, qp, dxp, tail, picks)
    (_, _, logr), bits = jax.lax.scan(block, init, xs)  # bits: (nb, P, T)
    b = bits.reshape(nb * P, T)[jnp.asarray(lay.pos)]
    return b, logr, u0


# ------------------------------------------------------------------ nodes drawn side by side
#: Nodes per lane block of `iid_nodes_step`: the nodes of a block draw their in-edges side by
#: side, each from its own conditional law given the block's start. 1: every edge from its
#: exact conditional (the law of the other samplers). On CPU (er:80) wider blocks ran no
#: faster per edge, once the per-edge values are formed in the loop, and cost variance.
NODE_BLOCK = 1


@dataclasses.dataclass(frozen=True)
class NodeLayout:
    """The static layout of the node-parallel proposal (host NumPy; built by `node_layout`).

    The nodes, ordered by in-degree (most first, ties by index), fill lanes of `block`; the
    first `blocks` blocks hold every node with in-edges (the others have none and never move).

    - `n`: nodes; `perm`: shape `(Np,)`, `Np = ceil(n / block) block`, the node of each lane
      (`n` for padding); `inv`: shape `(n,)`, the lane of each node;
    - `start`, `depth`: shape `(blocks,)`, each block's first row and number of rows (the most
      in-edges of one of its lanes: the block's sequential draws);
    - `edge`: shape `(rows, block)`, `rows = sum(depth)`: the edge drawn at each (row, lane),
      a node's in-edges in the graph's order; `E` for padding (weight 0, `q = 0`: "off" with
      probability 1, no change, no contribution);
    - `src`: shape `(rows, block)`, the lane of each edge's source (`Np - 1`, any lane, for
      padding); `pos`: shape `(E,)`, the flat position of each edge in `edge`.
    """

    n: int
    block: int
    blocks: int
    perm: np.ndarray
    inv: np.ndarray
    start: np.ndarray
    depth: np.ndarray
    edge: np.ndarray
    src: np.ndarray
    pos: np.ndarray

    @property
    def padded_nodes(self) -> int:
        return int(self.perm.shape[0])

    @property
    def rows(self) -> int:
        return int(self.edge.shape[0])


@functools.lru_cache(maxsize=16)
def _node_layout_cached(n: int, src: tuple, dst: tuple, block: int) -> NodeLayout:
    d = np.asarray(dst, np.int64)
    sr = np.asarray(src, np.int64)
    E = d.shape[0]
    deg = np.bincount(d, minlength=n)
    nodes = np.argsort(-deg, kind="stable")  # most in-edges first
    B = max(1, int(block))
    Np = math.ceil(n / B) * B
    perm = np.full(Np, n, np.int64)
    perm[:n] = nodes
    inv = np.empty(n, np.int64)
    inv[nodes] = np.arange(n)
    nb = max(1, math.ceil(int(np.count_nonzero(deg)) / B))
    depth = np.concatenate([deg, [0]])[perm[: nb * B]].reshape(nb, B).max(1)
    start = np.concatenate([[0], np.cumsum(depth)[:-1]]).astype(np.int64)
    R = max(1, int(depth.sum()))
    edge = np.full((R, B), E, np.int64)
    srcl = np.full((R, B), Np - 1, np.int64)
    pos = np.empty(E, np.int64)
    seen = np.zeros(n, np.int64)
    for e in range(E):  # a node's in-edges in the graph's order, one row each
        lane = inv[d[e]]
        row = start[lane // B] + seen[d[e]]
        seen[d[e]] += 1
        edge[row, lane % B] = e
        srcl[row, lane % B] = inv[sr[e]]
        pos[e] = row * B + lane % B
    return NodeLayout(n, B, nb, perm, inv, start, depth.astype(np.int64), edge, srcl, pos)


def node_layout(n: int, src, dst, block: int | None = None) -> NodeLayout:
    """The `NodeLayout` of a graph with `n` nodes and edges `src -> dst`, `block` lanes per
    block (default `NODE_BLOCK`; cached)."""
    block = NODE_BLOCK if block is None else block
    return _node_layout_cached(
        int(n), tuple(int(v) for v in src), tuple(int(v) for v in dst), int(block)
    )


def iid_nodes_step(
    x: Float[Array, "N T"],
    H: Float[Array, "N N"],
    s,
    q: Float[Array, " E"],
    a: Float[Array, " E"],
    src: np.ndarray,
    dst: np.ndarray,
    words: UInt32[Array, "E T"] | None = None,
    forced: Bool[Array, "E T"] | None = None,
    delta=0.0,
    layout: NodeLayout | None = None,
    gemm_dtype=jnp.float64,
    bits: bool = True,
):
    """Draw the edge bits of one i.i.d. step, the nodes of a block side by side.

    The arguments are those of `iid_grouped_step` (`q` shape `(E,)` only; `layout` a
    `NodeLayout`; `bits=False`: `b` is not assembled, `None`). The proposal: block after block
    (`node_layout`), each node `i` of the block draws its in-edges one after the other from
    the law `Q_i(b_i) ∝ P(b_i) (E[V_{k+1} | b_i] + delta)`, the conditional expectation given
    node `i`'s own bits only (the other nodes of the block and the later blocks still random:
    `E[V | b_i] = y' H y + 2 D_i g_i + D_i^2 H_ii + the variance of the edges not drawn`, `D_i`
    the change of `y_i`, `g = H y` at the block's start). Given the block's start its nodes
    are independent, so they draw side by side (the sequential draws of a step: the sum of the
    blocks' depths instead of `|E|`); after the block `y' H y` and `g` take its changes
    exactly. With one lane per block it is the law of `iid_grouped_step` (each edge from its
    exact conditional); with more it is another law, and the likelihood ratio is that of the
    law actually drawn (its quantised probabilities): the estimator is unbiased either way.

    The per-edge values are formed row by row inside the loop from `(N, T)` arrays (no padded
    per-block copies of the edges' arrays).

    **Returns:** `(b, log_ratio, u, x_next)`: `b`, `log_ratio`, `u` as `iid_grouped_step`;
    `x_next` shape `(N, T)` float64, `W_b x` (the drawn graph's update of `x`).
    """
    N, T = x.shape
    E = int(len(src))
    lay = node_layout(N, src, dst) if layout is None else layout
    B, nb = lay.block, lay.blocks
    f64 = jnp.float64
    xc, mean, _, _, _, var, y = edge_setup(x, H, s, q, a, src, dst)
    var = jnp.sum(var, 0)  # (T,): the variance of E[V] over all the bits
    s = jnp.asarray(s, f64)
    q = jnp.asarray(q, f64)
    a = jnp.asarray(a, f64)
    perm, inv = np.asarray(lay.perm), np.asarray(lay.inv)
    Hd = jnp.asarray(H)
    # the nodes already in lane order (a graph relabelled by it): no permutation
    ordered = perm.shape[0] == N and np.array_equal(perm, np.arange(N))
    pmask = (perm < N)[:, None]
    if ordered:
        xl, yl, Hp = xc, y, Hd.astype(gemm_dtype)
    else:  # lane order; padding lanes: zero rows and columns
        pidx = np.where(perm < N, perm, 0)
        xl = jnp.where(pmask, xc[pidx], 0.0)  # (Np, T)
        yl = jnp.where(pmask, y[pidx], 0.0)
        Hp = jnp.where(pmask & pmask.T, Hd.astype(gemm_dtype)[pidx][:, pidx], 0)  # (Np, Np)
    g = jnp.dot(Hp, yl.astype(gemm_dtype), precision="highest")  # (Np, T)
    yHy = jnp.sum(yl * g.astype(f64), 0)
    u0 = yHy + var
    if E == 0:
        return (jnp.zeros((0, T), bool) if bits else None), jnp.zeros(T, f64), u0, x
    sample = forced is None
    picks = words if sample else forced
    if np.any(lay.edge >= E):  # padding positions read row E: nothing drawn there
        picks = jnp.concatenate([picks, jnp.zeros((1, T), picks.dtype)])  # (E + 1, T)
    qx = jnp.concatenate([q, jnp.zeros(1, f64)])
    ax = jnp.concatenate([a, jnp.zeros(1, f64)])
    hl = jnp.diagonal(Hp).astype(f64)  # (Np,); padding lanes: 0
    edge = jnp.asarray(lay.edge, jnp.int32)  # (R, B)
    srcl = jnp.asarray(lay.src, jnp.int32)
    R = lay.rows
    xs = (jnp.asarray(lay.start[:nb] * 0 + np.arange(nb) * B, jnp.int32),
          jnp.asarray(lay.start, jnp.int32), jnp.asarray(lay.depth, jnp.int32))  # fmt: skip

    def block(carry, xb):
        yl, g, yHy, rest, logr, bt = carry
        j0, r0, dep = xb
        gi = jax.lax.dynamic_slice_in_dim(g, j0, B, 0).astype(f64)  # (B, T) at the start
        xi = jax.lax.dynamic_slice_in_dim(xl, j0, B, 0)  # the lanes' own states
        hii = jax.lax.dynamic_slice_in_dim(hl, j0, B, 0)[:, None]  # (B, 1)
        base = (yHy + rest)[None, :]  # y' H y and the variance of every edge not drawn

        def row(r, c):
            D, own, ratio, bt = c  # (B, T): change of y_i, variance of i's drawn, ratio
            er = jax.lax.dynamic_index_in_dim(edge, r, 0, keepdims=False)  # (B,)
            sr = jax.lax.dynamic_index_in_dim(srcl, r, 0, keepdims=False)
            qe, ae = qx[er][:, None], ax[er][:, None]
            de = ae * (xi - xl[sr])  # (B, T)
            own = own + qe * (1.0 - qe) * (s * s) * hii * de * de
            D1 = D + s * (qe - 1.0) * de
            D0 = D + s * qe * de
            lvl = base - own
            v1 = lvl + D1 * (2.0 * gi + D1 * hii)
            v0 = lvl + D0 * (2.0 * gi + D0 * hii)
            b, pa = draw_bit(qe, v1, v0, picks[er], sample, delta, materialise=True)
            ratio = ratio * bit_ratio(b, pa, qe)  # a node's edges as one product: one log
            D = jnp.where(b, D1, D0)
            if bits:
                bt = jax.lax.dynamic_update_index_in_dim(bt, b, r, 0)
            return D, own, ratio, bt

        zero = jnp.zeros((B, T), f64)
        c0 = (zero, zero, jnp.ones((B, T), f64), bt)
        # a loop over the block's own rows: the shallower blocks stop early
        D, own, ratio, bt = jax.lax.fori_loop(r0, r0 + dep, row, c0)
        logr = logr + jnp.sum(jnp.log(ratio), 0)
        Hcol = jax.lax.dynamic_slice_in_dim(Hp, j0, B, 1)  # (Np, B)
        Hbb = jax.lax.dynamic_slice_in_dim(Hcol, j0, B, 0).astype(f64)  # (B, B)
        HD = jnp.sum(Hbb[:, :, None] * D[None, :, :], 1)  # elementwise (B is small)
        yHy = yHy + jnp.sum(D * (2.0 * gi + HD), 0)
        if B == 1:  # an outer product: one fused multiply-add over `g` (a library call for
            # a product with an inner dimension of 1 costs more than the arithmetic)
            g = g + Hcol * D.astype(gemm_dtype)
        else:
            g = g + jnp.dot(Hcol, D.astype(gemm_dtype), precision="highest")
        rest = rest - jnp.sum(own, 0)
        yi = jax.lax.dynamic_slice_in_dim(yl, j0, B, 0)
        yl = jax.lax.dynamic_update_slice_in_dim(yl, yi + D, j0, 0)  # y + D = W_b x there
        return (yl, g, yHy, rest, logr, bt), None

    bt0 = jnp.zeros((R, B, T) if bits else (1, 1, 1), bool)
    init = (yl, g, yHy, var, jnp.zeros(T, f64), bt0)
    (xn, _, _, _, logr, bt), _ = jax.lax.scan(block, init, xs)
    if not ordered:
        xn = jnp.where(pmask, xn, xl)[inv]
    xn = xn + mean
    b = bt.reshape(R * B, T)[jnp.asarray(lay.pos)] if bits else None
    return b, logr, u0, xn
