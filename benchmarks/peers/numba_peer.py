"""A lock-step Numba kernel computing every statistic `jaxcons.simulate` reports.

Written the way a performance-minded user writes a CPU Monte Carlo kernel for one graph:

- the step of one lane is generated as straight-line code for the case's graph (nodes and
  in-edges unrolled, the state in local variables), and the loop over the `LANES` lanes of a
  block runs it for every path in lock-step: LLVM vectorises that loop, so each lane's values
  stay in registers through the step, with no pass over per-edge or per-node arrays;
- one xoshiro256++ stream per path, seeded by splitmix64 from `(seed, path index)` (the
  yardstick's): a path's numbers do not depend on the block size or the thread count; one 64-bit
  output gives two edge draws (its high and low 32-bit halves compared with `floor(q 2^32)`,
  exact to `2^-32` as in jaxcons);
- the update in jaxcons' exact-copy form `x_i <- (1 - tau deg_i) x_i + tau sum_{on j->i} x_j`
  (unit edge weights, float32 state like jaxcons' default), the max/min of the new state and the
  sums for `||d||^2` (shifted by `x_0`, in the state dtype) taken in the same pass;
- per step, in float64: the count of finite paths, the count with `X <= eps`, the sums of `X`,
  `X^2`, `X^4`, `||d||^2`, `||d||^4` (reductions in the lane loop, reassociated so that they run
  in vector accumulators), and the largest `X^2` and `||d||^2` (an integer reduction of the bit
  patterns afterwards: a float max reduction would need the no-NaN flag, which the finiteness
  test forbids); non-finite paths are excluded, as jaxcons does;
- `prange` over blocks; the per-block work is a separate function (LLVM vectorises a parfor
  body far less).

The statistics are a pure function of the seed and the case (per block, in a fixed order),
whatever the thread count. The generated kernel is compiled once per graph and model (a few
seconds; timed apart by the benchmark).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .yardstick import LO32, S32, seed_path, xoshiro_next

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
#: Fast-math flags without `nnan`/`ninf`, so the finiteness test stays.
FM = {"reassoc", "contract", "nsz", "arcp", "afn"}
F32_MAX = 3.4028234663852886e38
_KERNELS: dict = {}


@njit(error_model="numpy", cache=True)
def _maxima(a, c):
    """max(0, a[c, :]) of int64 bit patterns: for float64 values >= 0 (no NaN) the largest value
    has the largest pattern, and an integer max reduction vectorises."""
    m = np.int64(0)
    for b in range(a.shape[1]):
        v = a[c, b]
        m = v if v > m else m
    return m


def _block_source(n: int, edges: tuple, markov: bool) -> str:
    """Python source of `_block(blk, acc, x0, ...)`: the block's paths through every step, the
    lane loop's body unrolled over the graph's nodes and edges."""
    E = len(edges)
    ins = [[e for e in range(E) if edges[e][1] == i] for i in range(n)]
    out = []

    def w(depth, line):
        out.append("    " * depth + line)

    w(0, "def _block(blk, acc, x0, tau, K, P, t_q, t_pi, t_on, t_off, seed, eps, inv_n):")
    w(1, "B = LANES")
    w(1, "one = x0.dtype.type(1.0)")
    w(1, "zero = x0.dtype.type(0.0)")
    for r in range(4):
        w(1, f"s{r} = np.empty(B, np.uint64)")
    w(1, "wt = np.zeros(B, np.float64)  # 1 for real paths, 0 for padding lanes")
    w(1, f"x = np.empty(({n}, B), x0.dtype)")
    w(1, f"on = np.empty(({E}, B), x0.dtype)  # chains: the edge states of the coming step")
    w(1, "tmp = np.empty((4, B), np.float64)  # X and ||d||^2 per lane (maxima); row 3 spare")
    w(1, "for b in range(B):")
    w(2, "pth = blk * B + b")
    w(2, "s0[b], s1[b], s2[b], s3[b] = seed_path(seed, pth)")
    w(2, "wt[b] = 1.0 if pth < P else 0.0")
    for i in range(n):
        w(2, f"x[{i}, b] = x0[{i}]")
    if markov:  # sigma(0) from the stationary law, one output per edge
        w(2, "a0, a1, a2, a3 = s0[b], s1[b], s2[b], s3[b]")
        for e in range(E):
            w(2, "r, a0, a1, a2, a3 = xoshiro_next(a0, a1, a2, a3)")
            w(2, f"on[{e}, b] = one if (r >> S32) < t_pi else zero")
        w(2, "s0[b], s1[b], s2[b], s3[b] = a0, a1, a2, a3")
    w(1, "for k in range(K + 1):")
    for c in range(7):
        w(2, f"c{c} = 0.0")
    w(2, "for b in range(B):")
    for i in range(n):
        w(3, f"v{i} = x[{i}, b]")
    w(3, "if k > 0:  # step k - 1 -> k")
    w(4, "a0, a1, a2, a3 = s0[b], s1[b], s2[b], s3[b]")
    if markov:
        for e in range(E):
            w(4, f"o{e} = on[{e}, b]")
    else:  # i.i.d.: two edges per output
        for e in range(0, E, 2):
            w(4, "r, a0, a1, a2, a3 = xoshiro_next(a0, a1, a2, a3)")
            w(4, f"o{e} = one if (r >> S32) < t_q else zero")
            if e + 1 < E:
                w(4, f"o{e + 1} = one if (r & LO32) < t_q else zero")
    for i in range(n):
        if not ins[i]:
            w(4, f"u{i} = v{i}")
        else:
            deg = " + ".join(f"o{e}" for e in ins[i])
            acc = " + ".join(f"o{e} * v{edges[e][0]}" for e in ins[i])
            w(4, f"u{i} = (one - tau * ({deg})) * v{i} + tau * ({acc})")
    for i in range(n):
        w(4, f"x[{i}, b] = u{i}")
        w(4, f"v{i} = u{i}")
    if markov:  # sigma(k - 1) -> sigma(k), two edges per output
        for e in range(0, E, 2):
            w(4, "r, a0, a1, a2, a3 = xoshiro_next(a0, a1, a2, a3)")
            w(4, f"on[{e}, b] = one if (r >> S32) < (t_on if o{e} > 0.5 else t_off) else zero")
            if e + 1 < E:
                f = e + 1
                w(4, f"on[{f}, b] = one if (r & LO32) < (t_on if o{f} > 0.5 else t_off) else zero")
    w(4, "s0[b], s1[b], s2[b], s3[b] = a0, a1, a2, a3")
    # observation of state k
    w(3, "mx = v0")
    w(3, "mn = v0")
    w(3, "q1 = zero")
    w(3, "q2 = zero")
    for i in range(1, n):
        w(3, f"mx = max(mx, v{i})")
        w(3, f"mn = min(mn, v{i})")
        w(3, f"dv = v{i} - v0")
        w(3, "q1 += dv")
        w(3, "q2 += dv * dv")
    w(3, "X0 = np.float64(mx - mn)")
    w(3, "fin = X0 <= F32_MAX")
    w(3, "okf = wt[b] if fin else 0.0")
    w(3, "X = (X0 if fin else 0.0) * wt[b]")
    w(3, "dd = np.float64(q2 - q1 * q1 * inv_n)")
    w(3, "dd = (dd if (dd > 0.0 and fin) else 0.0) * wt[b]")
    w(3, "X2 = X * X")
    w(3, "c0 += okf")
    w(3, "c1 += okf if X <= eps else 0.0")
    w(3, "c2 += X")
    w(3, "c3 += X2")
    w(3, "c4 += X2 * X2")
    w(3, "c5 += dd")
    w(3, "c6 += dd * dd")
    w(3, "tmp[1, b] = X")
    w(3, "tmp[2, b] = dd")
    for c in range(7):
        w(2, f"acc[blk, {c}, k] = c{c}")
    w(2, "ti = tmp.view(np.int64)")
    w(2, "ti[3, 0] = _maxima(ti, 1)")
    w(2, "ti[3, 1] = _maxima(ti, 2)")
    w(2, "acc[blk, 7, k] = tmp[3, 0] * tmp[3, 0]")
    w(2, "acc[blk, 8, k] = tmp[3, 1]")
    return "\n".join(out) + "\n"


def _kernel(n: int, edges: tuple, markov: bool):
    """The compiled kernel of one graph and model (cached)."""
    key = (n, tuple(edges), markov)
    if key not in _KERNELS:
        env = dict(
            np=np,
            LANES=LANES,
            seed_path=seed_path,
            xoshiro_next=xoshiro_next,
            S32=S32,
            LO32=LO32,
            F32_MAX=F32_MAX,
            _maxima=_maxima,
        )
        exec(compile(_block_source(*key), f"<numba_peer block {key}>", "exec"), env)
        block = njit(fastmath=FM, error_model="numpy")(env["_block"])

        @njit(parallel=True)
        def kern(x0, tau, K, P, t_q, t_pi, t_on, t_off, seed, eps, inv_n):
            nblk = (P + LANES - 1) // LANES
            acc = np.zeros((nblk, len(COLUMNS), K + 1))
            for blk in prange(nblk):
                block(blk, acc, x0, tau, K, P, t_q, t_pi, t_on, t_off, seed, eps, inv_n)
            return acc

        _KERNELS[key] = kern
    return _KERNELS[key]


def run_blocks(case, seed=0, dtype=np.float32, eps=1e-6):
    """Per-block statistics of `case`: shape `(blocks, len(COLUMNS), steps+1)` float64."""
    t_init, t_on, t_off = case.thresholds()
    markov = case.kind == "markov"
    f = np.dtype(dtype).type
    return _kernel(case.n, case.edges, markov)(
        np.asarray(case.x0, dtype),
        f(case.tau),
        int(case.steps),
        int(case.paths),
        t_off if markov else t_init,
        t_init,
        t_on,
        t_off,
        np.uint64(seed),
        float(eps),
        f(1.0 / case.n),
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


def run(case, seed=0, dtype=np.float32, eps=1e-6):
    """Simulate `case`: the `summarize` dictionary."""
    return summarize(run_blocks(case, seed, dtype, eps))
