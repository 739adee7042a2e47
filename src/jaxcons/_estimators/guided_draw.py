"""What every edge-by-edge guided proposal shares: the set-up of a step and the draw of one bit.

**Exact likelihood ratios.** A draw with probability `p` compares a uint32 word `w` with the
threshold `t = floor(p 2^32)`; its actual probability is `t / 2^32` (or `1 - t / 2^32`), and that
is the probability the log-likelihood ratio uses. The numerator uses the model's exact
probabilities. So the weights are the exact ratio of the actual sampling law and the model
(up to float64 rounding), whatever the precision of the proposal's own arithmetic.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

TWO32 = 4294967296.0


def quantize(p):
    """`(threshold, actual probability)` of a Bernoulli(`p`) draw by `w < floor(p 2^32)`."""
    thr = jnp.floor(jnp.clip(p, 0.0, 1.0) * TWO32)
    return thr, thr * (1.0 / TWO32)


def edge_setup(x: Float[Array, "N T"], H, s, q, a, src, dst, centre: bool = True):
    """The per-edge quantities of one i.i.d. step before any bit is drawn (all float64).

    `x` shape `(N, T)`; `H` shape `(N, N)` (its diagonal is read); `q` shape `(E,)` or `(E, T)`
    (each path's own on-probabilities); `a` shape `(E,)`; `src`, `dst` static NumPy arrays.
    `centre`: subtract each path's mean first (`H 1 = 0`: a centred `y` keeps the rounding of
    `H y` relative to the disagreement, not to the mean).

    **Returns:** `(xc, mean, q2, dx, hd, var, y)`: the (centred) states `(N, T)`, the means
    `(1, T)` (zeros if not centred), `q` as `(E, 1)` or `(E, T)`, `dx = a (x_i - x_j)` `(E, T)`,
    `hd = H_ii` `(E,)` at each edge's destination, `var` `(E, T)` the variance each edge adds to
    `E[V]`, `s^2 q (1 - q) dx^2 H_ii`, and `y = E[W] x` `(N, T)` (elementwise and by a
    segment sum: no float64 matrix product, whose summation order may follow the device).
    """
    f64 = jnp.float64
    x = x.astype(f64)
    mean = jnp.mean(x, 0, keepdims=True) if centre else jnp.zeros((1, x.shape[1]), f64)
    xc = x - mean if centre else x
    s = jnp.asarray(s, f64)
    q = jnp.asarray(q, f64)
    q2 = q[:, None] if q.ndim == 1 else q
    src, dst = np.asarray(src), np.asarray(dst)
    dx = jnp.asarray(a, f64)[:, None] * (xc[dst] - xc[src])  # (E, T)
    hd = jnp.diagonal(jnp.asarray(H)).astype(f64)[dst]  # (E,)
    var = q2 * (1.0 - q2) * (hd * (s * s))[:, None] * dx * dx  # (E, T)
    y = xc - s * jax.ops.segment_sum(q2 * dx, dst, num_segments=x.shape[0])
    return xc, mean, q2, dx, hd, var, y


def draw_bit(qe, v1, v0, pick, sample: bool, delta=0.0, materialise: bool = False):
    """One edge's bit from `P(b) (E[V | b] + delta)`: on with probability
    `q v1 / (q v1 + (1 - q) v0)`, `v1`, `v0` the conditional expectations of the value with the
    edge on and off (clipped at 0: rounding may take them below).

    `sample`: `pick` is the uint32 word (the bit `pick < floor(p 2^32)`, probability the
    quantised one); else `pick` is the forced bit (probability the exact one: tests,
    enumeration). `materialise`: one materialised `(2, ...)` array for the draw, read by every
    later use (else XLA recomputes the draw's chain, a division and a compare, in every fusion
    that reads it).

    **Returns:** `(b, pa)`: the bit (bool) and the probability of "on" it was drawn with.
    """
    g1 = jnp.maximum(v1, 0.0) + delta
    g0 = jnp.maximum(v0, 0.0) + delta
    n1 = qe * g1
    z = n1 + (1.0 - qe) * g0
    p1 = jnp.where(z > 0, n1 / jnp.where(z > 0, z, 1.0), qe)
    if sample:
        thr, pa = quantize(p1)
        b = pick.astype(jnp.float64) < thr
    else:
        b, pa = pick, p1
    if materialise:
        both = jax.lax.optimization_barrier(jnp.stack([b.astype(jnp.float64), pa]))
        b, pa = both[0] > 0.5, both[1]
    return b, pa


def bit_ratio(b: Bool[Array, "..."], pa, qe):
    """`P(b) / Q(b)` of one drawn bit: each factor is in `[min(q, 1 - q), 2^32]`."""
    pq = jnp.where(b, pa, 1.0 - pa)
    pp = jnp.where(b, qe, 1.0 - qe)
    return pp / pq
