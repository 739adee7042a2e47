"""A lock-step Numba kernel for general graphs (CSR), the peer of jaxcons' array layout.

Written the way a performance-minded user writes a CPU Monte Carlo kernel for a graph too large
to unroll:

- the in-edges of every node in CSR form (`indptr`, source node, on-threshold per edge);
- a block of `LANES` paths advances in lock-step: the state is a `(N, LANES)` float32 array and
  every inner loop runs over the lanes, so LLVM vectorises it;
- one xoshiro128++ stream per path (the 32-bit generator, state seeded by splitmix64 from
  `(seed, path)` as the throughput benchmark's peers do), one 32-bit output per edge and step
  compared with `floor(q 2^32)`;
- the exact-copy update `x_i <- (1 - tau deg_i) x_i + tau sum_{on j->i} x_j` (unit weights),
  node by node, then per lane `X = max - min` and `||d||^2` (two passes over the nodes in
  float64) and, per step, the same statistics as jaxcons (finite count, sums of `X`, `X^2`,
  `X^4`, `||d||^2`, `||d||^4`, largest `X^2` and `||d||^2`);
- `prange` over blocks, each block's statistics kept apart and summed in block order, so the
  numbers do not depend on the thread count.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .yardstick import LO32, S32, seed_path

U32 = np.uint32
#: Paths per block (advanced in lock-step).
LANES = 64
#: Statistics per step.
COLUMNS = ("n_finite", "sum_X", "sum_X2", "sum_X4", "sum_d2", "sum_d4", "max_X2", "max_d2")


def csr(graph, q):
    """`(indptr, src, thr)` of `graph`'s in-edges by destination, `thr = floor(q 2^32)`."""
    dst = np.asarray(graph.dst, np.int64)
    src = np.asarray(graph.src, np.int64)
    order = np.argsort(dst, kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(dst, minlength=graph.n))])
    qe = np.broadcast_to(np.asarray(q, np.float64), (graph.num_edges,))[order]
    thr = np.minimum(np.floor(qe * 2.0**32), 2.0**32 - 1).astype(np.uint32)
    return indptr.astype(np.int64), src[order].astype(np.int64), thr


@njit(fastmath={"reassoc", "contract", "nsz", "arcp", "afn"})
def _block(indptr, src, thr, x0, tau, steps, seed, first, out):
    n = x0.shape[0]
    x = np.empty((n, LANES), np.float32)
    xn = np.empty((n, LANES), np.float32)
    deg = np.empty(LANES, np.float32)
    acc = np.empty(LANES, np.float32)
    s0 = np.empty(LANES, np.uint32)
    s1 = np.empty(LANES, np.uint32)
    s2 = np.empty(LANES, np.uint32)
    s3 = np.empty(LANES, np.uint32)
    for lane in range(LANES):
        h0, h1, _, _ = seed_path(seed, first + lane)
        s0[lane] = np.uint32(h0 & LO32)
        s1[lane] = np.uint32(h0 >> S32)
        s2[lane] = np.uint32(h1 & LO32)
        s3[lane] = np.uint32(h1 >> S32)
    for i in range(n):
        for lane in range(LANES):
            x[i, lane] = x0[i]
    hi = np.empty(LANES, np.float32)
    lo = np.empty(LANES, np.float32)
    mean = np.empty(LANES, np.float64)
    d2 = np.empty(LANES, np.float64)
    t = np.float32(tau)
    for k in range(steps + 1):
        # statistics of state k
        for lane in range(LANES):
            hi[lane] = x[0, lane]
            lo[lane] = x[0, lane]
            mean[lane] = 0.0
        for i in range(n):
            for lane in range(LANES):
                v = x[i, lane]
                hi[lane] = max(hi[lane], v)
                lo[lane] = min(lo[lane], v)
                mean[lane] += v
        for lane in range(LANES):
            mean[lane] /= n
            d2[lane] = 0.0
        for i in range(n):
            for lane in range(LANES):
                r = x[i, lane] - mean[lane]
                d2[lane] += r * r
        for lane in range(LANES):
            big = np.float64(hi[lane] - lo[lane])
            if np.isfinite(big) and np.isfinite(d2[lane]):
                x2 = big * big
                out[k, 0] += 1.0
                out[k, 1] += big
                out[k, 2] += x2
                out[k, 3] += x2 * x2
                out[k, 4] += d2[lane]
                out[k, 5] += d2[lane] * d2[lane]
                out[k, 6] = max(out[k, 6], x2)
                out[k, 7] = max(out[k, 7], d2[lane])
        if k == steps:
            break
        # the step: every node's in-edges, one generator word per edge and lane
        for i in range(n):
            for lane in range(LANES):
                deg[lane] = 0.0
                acc[lane] = 0.0
            for e in range(indptr[i], indptr[i + 1]):
                j = src[e]
                th = thr[e]
                for lane in range(LANES):
                    a, b, c, d = s0[lane], s1[lane], s2[lane], s3[lane]
                    # every operation cast back to uint32 (Numba widens integer arithmetic)
                    ad = U32(a + d)
                    w = U32(U32(U32(ad << U32(7)) | U32(ad >> U32(25))) + a)
                    tt = U32(b << U32(9))
                    c = U32(c ^ a)
                    d = U32(d ^ b)
                    b = U32(b ^ c)
                    a = U32(a ^ d)
                    c = U32(c ^ tt)
                    d = U32(U32(d << U32(11)) | U32(d >> U32(21)))
                    s0[lane], s1[lane], s2[lane], s3[lane] = a, b, c, d
                    on = np.float32(1.0) if w < th else np.float32(0.0)
                    deg[lane] += on
                    acc[lane] += on * x[j, lane]
            for lane in range(LANES):
                xn[i, lane] = (np.float32(1.0) - t * deg[lane]) * x[i, lane] + t * acc[lane]
        x, xn = xn, x


@njit(parallel=True)
def _run(indptr, src, thr, x0, tau, steps, seed, blocks):
    out = np.zeros((blocks, steps + 1, 8))
    for blk in prange(blocks):
        _block(indptr, src, thr, x0, tau, steps, seed, blk * LANES, out[blk])
    total = np.zeros((steps + 1, 8))
    for blk in range(blocks):  # block order: independent of the thread count
        for k in range(steps + 1):
            for c in range(6):
                total[k, c] += out[blk, k, c]
            for c in range(6, 8):
                total[k, c] = max(total[k, c], out[blk, k, c])
    return total


def simulate(graph, q, x0, tau: float, *, paths: int, steps: int, seed: int = 0) -> dict:
    """The per-step statistics of `paths` paths (rounded up to whole blocks of `LANES`)."""
    indptr, src, thr = csr(graph, q)
    blocks = -(-paths // LANES)
    tot = _run(indptr, src, thr, np.asarray(x0, np.float32), float(tau), int(steps),
               np.uint64(seed), blocks)  # fmt: skip
    n = tot[:, 0]
    return {"paths": blocks * LANES, "mean_X2": tot[:, 2] / n, "mean_d2": tot[:, 4] / n}
