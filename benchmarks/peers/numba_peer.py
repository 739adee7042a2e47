"""A lock-step Numba kernel computing every statistic `jaxcons.simulate` reports.

Written the way a performance-minded user writes a CPU Monte Carlo kernel for one graph:

- the step of one lane is generated as straight-line code for the case's graph (nodes and
  in-edges unrolled, the state in local variables), and the loop over the `LANES` lanes of a
  block runs it for every path in lock-step: LLVM vectorises that loop, so each lane's values
  stay in registers through the step, with no pass over per-edge or per-node arrays;
- one xoshiro128++ stream per path (Blackman and Vigna's 32-bit generator), its four words
  seeded by splitmix64 from `(seed, path index)` as the yardstick seeds its xoshiro256++: a
  path's numbers do not depend on the block size or the thread count; one 32-bit output per edge
  draw, compared with `floor(q 2^32)` (exact to `2^-32` as in jaxcons). All-32-bit lane code
  lets LLVM vectorise the update over 8 float32 lanes per AVX2 register (a 64-bit generator
  holds it to 4);
- the update in jaxcons' exact-copy form `x_i <- (1 - tau deg_i) x_i + tau sum_{on j->i} x_j`
  (unit edge weights, float32 state like jaxcons' default), the max/min of the new state and the
  sums for `||d||^2` (shifted by `x_0`, in the state dtype) taken in the same pass;
- per step, in float64, in a second lane loop (so that the float64 work does not narrow the
  update's vectors): the count of finite paths, the count with `X <= eps`, the sums of `X`,
  `X^2`, `X^4`, `||d||^2`, `||d||^4` (reductions reassociated so that they run in vector
  accumulators), and the largest `X^2` and `||d||^2` (an integer reduction of the bit patterns
  afterwards: a float max reduction would need the no-NaN flag, which the finiteness test
  forbids); non-finite paths are excluded, as jaxcons does;
- `prange` over blocks; the per-block work is a separate function (LLVM vectorises a parfor
  body far less).

The statistics are a pure function of the seed and the case (per block, in a fixed order),
whatever the thread count. The generated kernel is compiled once per graph and model (a few
seconds; timed apart by the benchmark).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .yardstick import LO32, S32, seed_path

U32 = np.uint32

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


@njit(inline="always")
def _rotl32(x, k):
    return U32((x << U32(k)) | (x >> U32(32 - k)))


@njit(inline="always")
def xoshiro128_next(s0, s1, s2, s3):
    """xoshiro128++ (Blackman and Vigna): `(output, new state)`, uint32 words."""
    r = U32(_rotl32(U32(s0 + s3), 7) + s0)
    t = U32(s1 << U32(9))
    s2 = U32(s2 ^ s0)
    s3 = U32(s3 ^ s1)
    s1 = U32(s1 ^ s2)
    s0 = U32(s0 ^ s3)
    s2 = U32(s2 ^ t)
    s3 = _rotl32(s3, 11)
    return r, s0, s1, s2, s3


@njit(error_model="numpy", cache=True)
def _maxima(a, c):
    """max(0, a[c, :]) of int64 bit patterns: for float64 values >= 0 (no NaN) the largest value
    has the largest pattern, and an integer max reduction vectorises."""
    m = np.int64(0)
    for b in range(a.shape[1]):
        v = a[c, b]
        m = v if v > m else m
    return m


def _block_source(n: int, edges: tuple, markov: bool, never: bool) -> str:
    """Python source of `_block(blk, acc, x0, ...)`: the block's paths through every step, the
    lane loop's body unrolled over the graph's nodes and edges. A draw is on when its word
    `r < t` for the threshold `t = floor(prob 2^32)` in `0 .. 2^32`, written `r <= t - 1` in
    uint32 with a factor `0` for `t = 0` (`never`: some threshold is 0)."""
    E = len(edges)
    ins = [[e for e in range(E) if edges[e][1] == i] for i in range(n)]
    out = []

    def w(depth, line):
        out.append("    " * depth + line)

    def on(m, f):  # the float 0/1 of the draw r against threshold word m and factor f
        return f"({f} if r <= {m} else zero)" if never else f"(one if r <= {m} else zero)"

    w(0, "def _block(blk, acc, x0, tau, K, P, t_q, t_pi, t_on, t_off, seed, eps, inv_n):")
    w(1, "B = LANES")
    w(1, "one = x0.dtype.type(1.0)")
    w(1, "zero = x0.dtype.type(0.0)")
    for t in ("q", "pi", "on", "off"):
        w(1, f"m_{t} = U32(max(t_{t}, 1) - 1)")
        w(1, f"f_{t} = one if t_{t} > 0 else zero")
    for r in range(4):
        w(1, f"s{r} = np.empty(B, np.uint32)")
    w(1, "wt = np.zeros(B, np.float64)  # 1 for real paths, 0 for padding lanes")
    w(1, f"x = np.empty(({n}, B), x0.dtype)")
    w(1, f"on = np.empty(({E}, B), x0.dtype)  # chains: the edge states of the coming step")
    w(1, "ob = np.empty((3, B), x0.dtype)  # X, and the sums for ||d||^2, per lane")
    w(1, "tmp = np.empty((4, B), np.float64)  # X and ||d||^2 per lane (maxima); row 3 spare")
    w(1, "for b in range(B):")
    w(2, "pth = blk * B + b")
    w(2, "h0, h1, _, _ = seed_path(seed, pth)")
    w(2, "s0[b] = U32(h0 & LO32)")
    w(2, "s1[b] = U32(h0 >> S32)")
    w(2, "s2[b] = U32(h1 & LO32)")
    w(2, "s3[b] = U32(h1 >> S32)")
    w(2, "wt[b] = 1.0 if pth < P else 0.0")
    for i in range(n):
        w(2, f"x[{i}, b] = x0[{i}]")
    if markov:  # sigma(0) from the stationary law
        w(2, "a0, a1, a2, a3 = s0[b], s1[b], s2[b], s3[b]")
        for e in range(E):
            w(2, "r, a0, a1, a2, a3 = xoshiro128_next(a0, a1, a2, a3)")
            w(2, f"on[{e}, b] = {on('m_pi', 'f_pi')}")
        w(2, "s0[b], s1[b], s2[b], s3[b] = a0, a1, a2, a3")
    w(1, "for k in range(K + 1):")
    # the step k - 1 -> k and the per-lane observation, all in the state's dtype
    w(2, "for b in range(B):")
    for i in range(n):
        w(3, f"v{i} = x[{i}, b]")
    w(3, "if k > 0:")
    w(4, "a0, a1, a2, a3 = s0[b], s1[b], s2[b], s3[b]")
    for e in range(E):
        if markov:
            w(4, f"o{e} = on[{e}, b]")
        else:
            w(4, "r, a0, a1, a2, a3 = xoshiro128_next(a0, a1, a2, a3)")
            w(4, f"o{e} = {on('m_q', 'f_q')}")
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
    if markov:  # sigma(k - 1) -> sigma(k)
        for e in range(E):
            w(4, "r, a0, a1, a2, a3 = xoshiro128_next(a0, a1, a2, a3)")
            w(4, f"was = o{e} > 0.5")
            w(4, f"on[{e}, b] = {on('(m_on if was else m_off)', '(f_on if was else f_off)')}")
    w(4, "s0[b], s1[b], s2[b], s3[b] = a0, a1, a2, a3")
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
    w(3, "ob[0, b] = mx - mn")
    w(3, "ob[1, b] = q1")
    w(3, "ob[2, b] = q2")
    # the statistics of state k, in float64
    for c in range(7):
        w(2, f"c{c} = 0.0")
    w(2, "for b in range(B):")
    w(3, "X0 = np.float64(ob[0, b])")
    w(3, "q1 = ob[1, b]")
    w(3, "fin = X0 <= F32_MAX")
    w(3, "okf = wt[b] if fin else 0.0")
    w(3, "X = (X0 if fin else 0.0) * wt[b]")
    w(3, "dd = np.float64(ob[2, b] - q1 * q1 * inv_n)")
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


def _kernel(n: int, edges: tuple, markov: bool, never: bool):
    """The compiled kernel of one graph and model (cached)."""
    key = (n, tuple(edges), markov, never)
    if key not in _KERNELS:
        env = dict(
            np=np,
            U32=U32,
            LANES=LANES,
            seed_path=seed_path,
            xoshiro128_next=xoshiro128_next,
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
    t_q = t_off if markov else t_init
    never = min(int(t_q), int(t_init), int(t_on), int(t_off)) == 0
    return _kernel(case.n, case.edges, markov, never)(
        np.asarray(case.x0, dtype),
        f(case.tau),
        int(case.steps),
        int(case.paths),
        t_q,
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
