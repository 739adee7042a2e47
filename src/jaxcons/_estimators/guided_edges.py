"""The edge-by-edge i.i.d. guided proposal (`iid_edges_step`, the `"edges"` sampler).

The proposal of one step draws the random graph of that step given the current state `x`
(docs/theory/guided.md): `Q(b | x) ∝ P(b) U(x, b)` with `U(x, b) = V_{k+1}(W_b x) =
(W_b x)' H (W_b x)`, `H = H_{k+1}`. With `u_e = L_e x = delta_e e_{i(e)}`,
`delta_e = a_e (x_i - x_j)` for edge `e = (j, i)`, the conditional expectation over the bits not
drawn yet is closed form:
`E[U | b_1..b_e] = y' H y + s^2 sum_{f > e} q_f (1 - q_f) delta_f^2 H_{i(f) i(f)}`, with `y` the
conditional mean of `W_b x`. Edge `e` is on with probability
`q_e g_e(1) / (q_e g_e(1) + (1 - q_e) g_e(0))`; the product of these is exactly `Q(b | x)`.
`O(|E| N + N^2)` per path-step (the `N^2` is one `H y`), one uniform word per edge. The
likelihood ratio uses the quantised probabilities actually drawn (`guided_draw`). All proposal
arithmetic is float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt32

from .._kernels import cumsum
from .guided_draw import bit_ratio, draw_bit, edge_setup

#: Graphs with at most this many edges get the edge-by-edge loop unrolled; larger ones a loop
#: (partial unrolling measured slower than a plain loop). Read by `GuidedEstimator.build`
#: (the static field `unroll_edges`), never while tracing.
UNROLL_EDGES = 8


def iid_edges_step(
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
    unroll: bool | None = None,
) -> tuple[Bool[Array, "E T"], Float[Array, " T"], Float[Array, " T"]]:
    """Draw the edge bits of one i.i.d. step from the guided proposal, edge by edge.

    **Arguments:**

    - `x`: shape `(N, T)`, the states (any float dtype; used in float64).
    - `H`: shape `(N, N)` float64, `H_{k+1}`.
    - `s`: the step size `s_k`. `q`, `a`: shape `(E,)` float64 on-probabilities and weights.
    - `src`, `dst`: the edges' endpoints (static NumPy arrays; `j -> i` is `(src, dst)`).
    - `words`: shape `(E, T)` uint32, one word per edge and path (sampling), or
    - `forced`: shape `(E, T)` bool: evaluate the proposal at these bits with the exact
      (unquantised) probabilities instead (tests, enumeration).
    - `delta`: the defensive term (a scalar, traced or not): `Q(b | x) ∝ P(b) (U(x, b) + delta)`.
    - `unroll`: unroll the loop over the edges (static; `None`: for at most `UNROLL_EDGES`
      edges). The same numbers either way.

    **Returns:** `(b, log_ratio, u)`: `b` shape `(E, T)` bool; `log_ratio` shape `(T,)`,
    `log P(b) - log Q(b | x)`; `u` shape `(T,)`, `E_P[U(x, b)] = V_k(x) - c_k(x)` (the
    normaliser).
    """
    E = int(len(src))
    x, _, _, dx, hd, var, y = edge_setup(x, H, s, q, a, src, dst, centre=False)
    s = jnp.asarray(s, jnp.float64)
    q = jnp.asarray(q, jnp.float64)
    tail = cumsum(var, 0, reverse=True)  # tail[e] = sum_{f >= e}
    tail = jnp.concatenate([tail[1:], jnp.zeros_like(tail[:1])], 0)  # sum_{f > e}
    Hy = H @ y
    yHy = jnp.sum(y * Hy, 0)
    u0 = yHy + tail[0] + var[0] if E else yHy
    T = x.shape[1]
    if E == 0:
        return jnp.zeros((0, T), bool), jnp.zeros(T, jnp.float64), u0
    sample = forced is None
    picks = words if sample else forced  # (E, T)
    Hcols = H.T[np.asarray(dst)]  # (E, N): column i(e) of H (H is symmetric)
    # The rank-one update of `Hy` by edge e is applied one iteration late (carried `al`, `hcol`),
    # and edge e reads `Hy[i(e)]` as the not yet updated entry plus `al_{e-1} H[i(e), i(e-1)]`
    # (the same sum): the `(N, T)` update then only reads carried arrays, so XLA neither
    # recomputes the per-path chain for each of its N T entries nor copies `Hy` every edge.
    di = np.asarray(dst)
    hprev = H[di, np.concatenate([di[:1], di[:-1]])]  # (E,): H[i(e), i(e-1)] (unused at e = 0)
    xs = (jnp.asarray(di, jnp.int32), q, dx, tail, Hcols, hd, hprev, picks)

    def one(carry, xe):
        yHy, Hy, logr, al_prev, hcol_prev = carry
        i, qe, de, te, hcol, hii, hp, pick = xe
        al1 = s * (qe - 1.0) * de
        al0 = s * qe * de
        hyi = jax.lax.dynamic_index_in_dim(Hy, i, 0, keepdims=False) + al_prev * hp
        v1 = yHy + 2.0 * al1 * hyi + al1 * al1 * hii + te
        v0 = yHy + 2.0 * al0 * hyi + al0 * al0 * hii + te
        b, pa = draw_bit(qe, v1, v0, pick, sample, delta)
        logr = logr + jnp.log(bit_ratio(b, pa, qe))
        al = jnp.where(b, al1, al0)
        yHy = yHy + 2.0 * al * hyi + al * al * hii
        Hy = Hy + al_prev[None, :] * hcol_prev[:, None]
        return (yHy, Hy, logr, al, hcol), b

    if unroll is None:  # direct calls; the estimator passes its static choice
        unroll = E <= UNROLL_EDGES
    unroll = E if unroll else 1
    zero = jnp.zeros(T, jnp.float64)
    init = (yHy, Hy, zero, zero, jnp.zeros(x.shape[0], jnp.float64))
    (_, _, logr, _, _), b = jax.lax.scan(one, init, xs, unroll=unroll)
    return b, logr, u0
