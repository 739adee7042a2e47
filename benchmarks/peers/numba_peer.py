"""A lock-step Numba kernel computing every statistic `jaxcons.simulate` reports.

Written the way a performance-minded user writes a CPU Monte Carlo kernel:

- paths advance in lock-step in blocks of `LANES` lanes, the state held as a struct of arrays
  `x[N, LANES]` (float32, like jaxcons' default), so every inner loop runs over lanes and LLVM
  vectorises it;
- one xoshiro256++ stream per path, seeded by splitmix64 from `(seed, path index)`: a path's
  numbers do not depend on the block size or the thread count; one 64-bit output gives two edge
  draws (its high and low 32-bit halves compared with `floor(q 2^32)`, exact to `2^-32` as in
  jaxcons);
- the update is fused per destination node in jaxcons' exact-copy form
  `x_i <- (1 - tau deg_i) x_i + tau sum_{on j->i} x_j` (unit edge weights), and the running
  max/min of the new state and the sums for `||d||^2` (shifted by `x_0`, in the state dtype:
  relative error at most `2 N` units of the state's roundoff) are taken in the same pass;
- per step, in float64: the count of finite paths, the count with `X <= eps`, the sums of `X`,
  `X^2`, `X^4`, `||d||^2`, `||d||^4`, and the largest `X^2` and `||d||^2` (non-finite paths
  excluded, as jaxcons does), reduced over the block's lanes in vectorised loops: the per-lane
  values first, then the sums (reassociated, so they run in vector accumulators), then the
  maxima as integer reductions of the bit patterns;
- `prange` over blocks; the per-block work is a separate function (LLVM vectorises a parfor body
  far less). Fast-math flags without `nnan`/`ninf`, so the finiteness test stays.

The statistics are a pure function of the seed and the case (per block, in a fixed order),
whatever the thread count.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .yardstick import LO32, S32, seed_path, xoshiro_next

U = np.uint64
#: Lanes per block.
LANES = 128
#: Statistics columns, in jaxcons' `BLOCK_COLUMNS` vocabulary.
COLUMNS = (
    "n_finite",
    "n_below",
    "sum_X",
    "sum_X2",
    "sum_X4",
    "sum_d2",
    "sum_d4",
    "max_X2",
    "max_d2",
)
FM = {"reassoc", "contract", "nsz", "arcp", "afn"}
F32_MAX = 3.4028234663852886e38
f32 = np.float32


@njit(error_model="numpy", cache=True)
def _maxima(a, c):
    """max(0, a[c, :]) of int64 bit patterns: for float64 values >= 0 (no NaN) the largest value
    has the largest pattern. An integer reduction vectorises; a float max reduction would need
    the no-NaN flag, which the finiteness test forbids."""
    m = np.int64(0)
    for b in range(a.shape[1]):
        v = a[c, b]
        m = v if v > m else m
    return m


@njit(fastmath=FM, error_model="numpy", cache=True)
def _stats(acc, tmp, blk, k, mx, mn, s1, s2, w, eps, inv_n):
    """Step k's statistics of block blk, reduced over the lanes into acc[blk, :, k]."""
    B = mx.shape[0]
    for b in range(B):
        X0 = np.float64(mx[b] - mn[b])
        fin = X0 <= F32_MAX
        okf = w[b] if fin else 0.0
        X = X0 if fin else 0.0
        dd = np.float64(s2[b] - s1[b] * s1[b] * f32(inv_n))
        dd = dd if (dd > 0.0 and fin) else 0.0
        tmp[0, b] = okf
        tmp[1, b] = X * w[b]
        tmp[2, b] = dd * w[b]
        tmp[3, b] = okf if X <= eps else 0.0
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    a4 = 0.0
    a5 = 0.0
    a6 = 0.0
    for b in range(B):
        X = tmp[1, b]
        dd = tmp[2, b]
        X2 = X * X
        a0 += tmp[0, b]
        a1 += tmp[3, b]
        a2 += X
        a3 += X2
        a4 += X2 * X2
        a5 += dd
        a6 += dd * dd
    acc[blk, 0, k] = a0
    acc[blk, 1, k] = a1
    acc[blk, 2, k] = a2
    acc[blk, 3, k] = a3
    acc[blk, 4, k] = a4
    acc[blk, 5, k] = a5
    acc[blk, 6, k] = a6
    # the maxima as bit patterns (tmp rows 1, 2 hold no NaN and no negative value), turned back
    # into float64 through the spare row 3
    ti = tmp.view(np.int64)
    ti[3, 0] = _maxima(ti, 1)
    ti[3, 1] = _maxima(ti, 2)
    acc[blk, 7, k] = tmp[3, 0] * tmp[3, 0]
    acc[blk, 8, k] = tmp[3, 1]


@njit(fastmath=FM, error_model="numpy", cache=True)
def _block(
    blk, g, x0, tmpl, src, indptr, eidx, tau, K, P, markov, t_q, t_pi, t_on, t_off, seed, eps
):
    N = x0.shape[0]
    E = src.shape[0]
    B = tmpl.shape[1]
    f = tmpl.dtype.type
    tau_ = f(tau)
    one = f(1.0)
    inv_n = 1.0 / N
    s0 = np.empty(B, np.uint64)
    r1 = np.empty(B, np.uint64)
    r2 = np.empty(B, np.uint64)
    r3 = np.empty(B, np.uint64)
    w = np.zeros(B, np.float64)
    x = np.empty_like(tmpl)
    xn = np.empty_like(tmpl)
    on = np.zeros((E, B), tmpl.dtype)
    mx = np.empty(B, tmpl.dtype)
    mn = np.empty(B, tmpl.dtype)
    s1 = np.empty(B, tmpl.dtype)
    s2 = np.empty(B, tmpl.dtype)
    dg = np.empty(B, tmpl.dtype)
    ac = np.empty(B, tmpl.dtype)
    tmp = np.empty((4, B), np.float64)
    for b in range(B):
        pth = blk * B + b
        s0[b], r1[b], r2[b], r3[b] = seed_path(seed, pth)
        w[b] = 1.0 if pth < P else 0.0
    for i in range(N):
        for b in range(B):
            x[i, b] = x0[i]
    if markov:
        for e in range(E):
            for b in range(B):
                r, s0[b], r1[b], r2[b], r3[b] = xoshiro_next(s0[b], r1[b], r2[b], r3[b])
                on[e, b] = 1.0 if (r >> S32) < t_pi else 0.0
    for b in range(B):
        mx[b] = x[0, b]
        mn[b] = x[0, b]
        s1[b] = 0.0
        s2[b] = 0.0
    for i in range(1, N):
        for b in range(B):
            v = x[i, b]
            mx[b] = max(mx[b], v)
            mn[b] = min(mn[b], v)
            dv = v - x[0, b]
            s1[b] += dv
            s2[b] += dv * dv
    _stats(g, tmp, blk, 0, mx, mn, s1, s2, w, eps, inv_n)
    for k in range(K):
        if not markov:
            e = 0
            while e < E:
                if e + 1 < E:
                    for b in range(B):
                        r, s0[b], r1[b], r2[b], r3[b] = xoshiro_next(s0[b], r1[b], r2[b], r3[b])
                        on[e, b] = 1.0 if (r >> S32) < t_q else 0.0
                        on[e + 1, b] = 1.0 if (r & LO32) < t_q else 0.0
                else:
                    for b in range(B):
                        r, s0[b], r1[b], r2[b], r3[b] = xoshiro_next(s0[b], r1[b], r2[b], r3[b])
                        on[e, b] = 1.0 if (r >> S32) < t_q else 0.0
                e += 2
        # fused: exact-copy update per destination node, running max/min and d2 sums
        for i in range(N):
            e0 = indptr[i]
            e1 = indptr[i + 1]
            if e0 == e1:
                for b in range(B):
                    xn[i, b] = x[i, b]
            elif e1 == e0 + 1:
                e = eidx[e0]
                j = src[e]
                for b in range(B):
                    o = on[e, b]
                    xn[i, b] = (one - tau_ * o) * x[i, b] + tau_ * (o * x[j, b])
            else:
                e = eidx[e0]
                j = src[e]
                for b in range(B):
                    o = on[e, b]
                    dg[b] = o
                    ac[b] = o * x[j, b]
                for t in range(e0 + 1, e1 - 1):
                    e = eidx[t]
                    j = src[e]
                    for b in range(B):
                        o = on[e, b]
                        dg[b] += o
                        ac[b] += o * x[j, b]
                e = eidx[e1 - 1]
                j = src[e]
                for b in range(B):
                    o = on[e, b]
                    xn[i, b] = (one - tau_ * (dg[b] + o)) * x[i, b] + tau_ * (ac[b] + o * x[j, b])
            if i == 0:
                for b in range(B):
                    v = xn[0, b]
                    mx[b] = v
                    mn[b] = v
                    s1[b] = 0.0
                    s2[b] = 0.0
            else:
                for b in range(B):
                    v = xn[i, b]
                    mx[b] = max(mx[b], v)
                    mn[b] = min(mn[b], v)
                    dv = v - xn[0, b]
                    s1[b] += dv
                    s2[b] += dv * dv
        _stats(g, tmp, blk, k + 1, mx, mn, s1, s2, w, eps, inv_n)
        x, xn = xn, x
        if markov:
            e = 0
            while e < E:
                if e + 1 < E:
                    for b in range(B):
                        r, s0[b], r1[b], r2[b], r3[b] = xoshiro_next(s0[b], r1[b], r2[b], r3[b])
                        th0 = t_on if on[e, b] > 0.5 else t_off
                        th1 = t_on if on[e + 1, b] > 0.5 else t_off
                        on[e, b] = 1.0 if (r >> S32) < th0 else 0.0
                        on[e + 1, b] = 1.0 if (r & LO32) < th1 else 0.0
                else:
                    for b in range(B):
                        r, s0[b], r1[b], r2[b], r3[b] = xoshiro_next(s0[b], r1[b], r2[b], r3[b])
                        th0 = t_on if on[e, b] > 0.5 else t_off
                        on[e, b] = 1.0 if (r >> S32) < th0 else 0.0
                e += 2


@njit(parallel=True, cache=True)
def _kernel(x0, tmpl, src, indptr, eidx, tau, K, P, markov, t_q, t_pi, t_on, t_off, seed, eps):
    B = tmpl.shape[1]
    nblk = (P + B - 1) // B
    acc = np.zeros((nblk, len(COLUMNS), K + 1))
    for blk in prange(nblk):
        _block(
            blk,
            acc,
            x0,
            tmpl,
            src,
            indptr,
            eidx,
            tau,
            K,
            P,
            markov,
            t_q,
            t_pi,
            t_on,
            t_off,
            seed,
            eps,
        )
    return acc


def run_blocks(case, seed=0, lanes=LANES, dtype=np.float32, eps=1e-6):
    """Per-block statistics of `case`: shape `(blocks, len(COLUMNS), steps+1)` float64."""
    indptr, eidx = case.csr_in()
    t_init, t_on, t_off = case.thresholds()
    markov = case.kind == "markov"
    return _kernel(
        np.asarray(case.x0, np.float64),
        np.zeros((case.n, lanes), dtype),
        case.src,
        indptr,
        eidx,
        float(case.tau),
        int(case.steps),
        int(case.paths),
        markov,
        t_off if markov else t_init,
        t_init,
        t_on,
        t_off,
        U(seed),
        float(eps),
    )


def summarize(acc):
    """`dict` of per-step arrays from `run_blocks`' output: `n_finite`, `n_below`, `mean_X`,
    `mean_X2`, `mean_d2`, `se_X2`, `se_d2` (over paths; the blocks' sums of squares give the
    variance), `max_X2`, `max_d2`."""
    s = acc[:, :7].sum(0)
    n = s[0]
    out = {"n_finite": n, "n_below": s[1]}
    out["mean_X"] = s[2] / n
    out["mean_X2"] = s[3] / n
    out["mean_d2"] = s[5] / n
    out["se_X2"] = np.sqrt(np.maximum(s[4] / n - out["mean_X2"] ** 2, 0) / n)
    out["se_d2"] = np.sqrt(np.maximum(s[6] / n - out["mean_d2"] ** 2, 0) / n)
    out["max_X2"] = acc[:, 7].max(0)
    out["max_d2"] = acc[:, 8].max(0)
    return out


def run(case, seed=0, lanes=LANES, dtype=np.float32, eps=1e-6):
    """Simulate `case`: the `summarize` dictionary."""
    return summarize(run_blocks(case, seed, lanes, dtype, eps))
