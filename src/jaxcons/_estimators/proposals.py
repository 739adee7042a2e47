"""The grouped i.i.d. proposal: the edge-by-edge sampler with `H y` kept per node block.

`iid_edges_step` (in `guided`) draws the edges one after the other and keeps `g = H y` exact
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

TWO32 = 4294967296.0
#: Most nodes per block of the grouped proposal (the inner dimension of its matrix products;
#: larger blocks make the products faster and the per-node corrections `H[i, blk] Delta`
#: dearer). The nodes are cut into `ceil(N / GROUP_BLOCK)` blocks of equal size.
GROUP_BLOCK = 64


def _quantize(p):
    """`(threshold, actual probability)` of a Bernoulli(`p`) draw by `w < floor(p 2^32)`."""
    thr = jnp.floor(jnp.clip(p, 0.0, 1.0) * TWO32)
    return thr, thr * (1.0 / TWO32)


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

    The arguments and returns are those of `guided.iid_edges_step` (`b` shape `(E, T)` in the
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
    x = x.astype(f64)
    x = x - jnp.mean(x, 0, keepdims=True)  # H 1 = 0: centred states keep g's rounding relative
    s = jnp.asarray(s, f64)
    q = jnp.asarray(q, f64)
    q = q[:, None] if q.ndim == 1 else q  # (E, 1), or (E, T): per-path probabilities
    src, dst = np.asarray(src), np.asarray(dst)
    dx = jnp.asarray(a, f64)[:, None] * (x[dst] - x[src])  # (E, T)
    Hd = jnp.asarray(H)
    hd = jnp.diagonal(Hd).astype(f64)[dst]  # (E,)
    var = q * (1.0 - q) * (hd * (s * s))[:, None] * dx * dx  # (E, T)
    y = x - s * jax.ops.segment_sum(q * dx, dst, num_segments=N)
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
            g1 = jnp.maximum(yHy + 2.0 * al1 * hyi + al1 * al1 * hii + te, 0.0) + delta
            g0 = jnp.maximum(yHy + 2.0 * al0 * hyi + al0 * al0 * hii + te, 0.0) + delta
            n1 = qe * g1
            z = n1 + (1.0 - qe) * g0
            p1 = jnp.where(z > 0, n1 / jnp.where(z > 0, z, 1.0), qe)
            if sample:
                thr, pa = _quantize(p1)
                b = pick.astype(f64) < thr
            else:
                b, pa = pick, p1
            # one materialised (2, T) array for the draw: else XLA recomputes the draw's chain
            # (a division and a compare) in every fusion that reads it
            both = jax.lax.optimization_barrier(jnp.stack([b.astype(f64), pa]))
            b, pa = both[0] > 0.5, both[1]
            pq = jnp.where(b, pa, 1.0 - pa)
            pp = jnp.where(b, qe, 1.0 - qe)
            # the ratio of one node's edges as a product (each factor is in
            # [min(q, 1 - q), 2^32], a node's product far inside float64's range): one log per
            # node instead of two per edge
            ratio = ratio * (pp / pq)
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
