"""The guided proposal by modes (`markov_modes_step`, the `"modes"` sampler): the next mode
`t` of the whole graph with probability `∝ Pi(s, t) U_k^t(x)` (`s` the previous mode; the first
mode from `mu(t) U_0^t(x0)`; i.i.d.: the law `P(t)` at every step), with `U_k^t(x) = x' U_k^t x`
from the table (the value of the future after step `k`). One uniform word per path-step; the
likelihood ratio uses the quantised cumulative thresholds actually drawn.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, UInt32

from .._kernels import cumsum
from .guided_draw import TWO32


def mode_bits(mode: Int[Array, " T"], num_edges: int) -> Bool[Array, "E T"]:
    """Edge bits of mode indices (edge 0 is the most significant bit)."""
    sh = jnp.arange(num_edges - 1, -1, -1, dtype=jnp.int32)[:, None]
    return ((mode[None, :] >> sh) & 1).astype(bool)


def markov_prior(prev, P: Float[Array, "E 2 2"], init_modes, num_edges: int):
    """Shape `(M, T)`: `Pi(prev, t)` for every mode `t` (`prev=None`: `init_modes[t]`)."""
    M = 1 << num_edges
    tb = mode_bits(jnp.arange(M, dtype=jnp.int32), num_edges).astype(jnp.int32)  # (E, M)
    if prev is None:
        return jnp.asarray(init_modes, jnp.float64)[:, None]
    sb = mode_bits(prev, num_edges).astype(jnp.int32)  # (E, T)
    out = None
    for e in range(num_edges):
        pe = P[e][sb[e][None, :], tb[e][:, None]]  # (M, T)
        out = pe if out is None else out * pe
    return out


def markov_modes_step(
    x: Float[Array, "N T"],
    U: Float[Array, "M N N"],
    prev: Int[Array, " T"] | None,
    P: Float[Array, "E 2 2"],
    init_modes: Float[Array, " M"],
    word: UInt32[Array, " T"] | None = None,
    forced: Int[Array, " T"] | None = None,
    first=None,
    delta=0.0,
):
    """Draw the mode of one Markov step from the guided proposal `∝ Pi(prev, t) x' U^t x`.

    **Arguments:** `x` shape `(N, T)`; `U` shape `(M, N, N)` (`U_k^t`); `prev` shape `(T,)`
    int32 previous modes (`None` at step 0: the law `init_modes`, shape `(M,)`); `P` shape
    `(E, 2, 2)` per-edge transition matrices (state 0 = off); `word` one uint32 per path
    (sampling) or `forced` modes (exact probabilities; tests); `first` (optional traced bool):
    use the initial law where true. `delta`: the defensive term (a scalar, traced or not):
    the proposal is `∝ Pi(prev, t) (x' U^t x + delta)`.

    **Returns:** `(mode, log_ratio, u)`, each shape `(T,)`: the drawn mode (int32),
    `log Pi(prev, mode) - log Q(mode)`, and the normaliser `sum_t Pi(prev, t) x' U^t x`.
    """
    x = x.astype(jnp.float64)
    E = int(P.shape[0])
    M = 1 << E
    T = x.shape[1]
    prior = jnp.broadcast_to(markov_prior(prev, P, init_modes, E), (M, T))
    if first is not None:  # a traced "this is step 0" flag: the initial law instead
        init = jnp.asarray(init_modes, jnp.float64)[:, None]
        prior = jnp.where(first, jnp.broadcast_to(init, (M, T)), prior)
    Ux = jnp.einsum("mij,jt->mit", U, x)
    val = jnp.maximum(jnp.sum(Ux * x[None], 1), 0.0) + delta  # (M, T)
    num = prior * val
    z = jnp.sum(num, 0)
    num = jnp.where(z[None, :] > 0, num, prior)
    zz = jnp.sum(num, 0)
    if forced is None:
        cum = cumsum(num, 0) / zz[None, :]
        C = jnp.floor(jnp.clip(cum, 0.0, 1.0) * TWO32)
        C = C.at[M - 1].set(TWO32)
        w = word.astype(jnp.float64)
        mode = jnp.sum((C <= w[None, :]).astype(jnp.int32), 0, dtype=jnp.int32)
        hi = jnp.take_along_axis(C, mode[None, :], 0)[0]
        lo = jnp.where(
            mode > 0, jnp.take_along_axis(C, jnp.maximum(mode - 1, 0)[None, :], 0)[0], 0.0
        )
        pq = (hi - lo) * (1.0 / TWO32)
    else:
        mode = forced.astype(jnp.int32)
        pq = jnp.take_along_axis(num, mode[None, :], 0)[0] / zz
    pp = jnp.take_along_axis(prior, mode[None, :], 0)[0]
    return mode, jnp.log(pp) - jnp.log(pq), z
