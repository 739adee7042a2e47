"""The Markov second-moment operator as one compiled float64 JAX program (XLA, jit).

The state is held in reduced coordinates: with `V` an orthonormal basis of `1-perp` (shape
`(n, n-1)`), every mode-conditioned moment `Q_s = J Q_s J` is `V Y_s V'`, and

    T(Y)_{s'}   = sum_s Pi[s, s'] What_s Y_s What_s'          What_s = V' W_s V = I - tau Lhat_s
    T^*(R)_s    = What_s' (sum_{s'} Pi[s, s'] R_{s'}) What_s
    dT/dtau (Y) = -sum_s Pi[s, s'] (Lhat_s Y_s What_s' + What_s Y_s Lhat_s')

on arrays of shape `(M, n-1, n-1)`, `M = 2^E` (mode `s` has bit `E-1-e` for edge `e`, the order of
`MarkovCore`'s `(2,)*E` axes). The projection `J . J` is gone (it is built into `V`), the
`W_s`-products are batched matrix products, and `Pi = P_0 ⊗ ... ⊗ P_{E-1}` is applied a group
of `MIX_GROUP` edges at a time as a `2^g x 2^g` matrix product on the mode axis (a few passes
over the state instead of one per edge). The input buffer of `apply`/`adjoint` is donated to
the output where XLA can reuse it.

Everything here runs under a scoped `jax.enable_x64(True)`; no global setting is changed.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .operators import orthonormal_complement_of_ones

#: edges per group of the mode mixing (a `2^g x 2^g` matrix product per group).
MIX_GROUP = 4


def mode_bits(E: int) -> np.ndarray:
    """Shape `(2^E, E)`: bit `e` of mode `s` (edge `e` on), in `MarkovCore`'s axis order."""
    M = 1 << E
    return ((np.arange(M)[:, None] >> (E - 1 - np.arange(E))) & 1).astype(np.float64)


def _mix_groups(P: np.ndarray, group: int):
    """`(start, width, K)` with `K = P_start ⊗ ... ⊗ P_{start+width-1}`."""
    E = P.shape[0]
    out, e = [], 0
    while e < E:
        k = min(group, E - e)
        K = np.ones((1, 1))
        for f in range(e, e + k):
            K = np.kron(K, P[f])
        out.append((e, k, K))
        e += k
    return out


def _mix(Y, layout, Ks, transpose: bool):
    import jax.numpy as jnp

    shape = Y.shape
    for (e, k), K in zip(layout, Ks, strict=True):
        Z = Y.reshape(1 << e, 1 << k, -1)
        Y = jnp.matmul(K.T if transpose else K, Z)
    return Y.reshape(shape)


class CompiledMarkov:
    """`T_tau`, its adjoint and `dT/dtau` of a `MarkovCore`, compiled, on `(M, n-1, n-1)`.

    **Methods:** `apply(Y, tau)`, `adjoint(R, tau)`, `dtau(Y, tau)` (NumPy in, NumPy out, float64),
    `start()`, `to_full(Y)` (the `(2,)*E + (n, n)` state of `MarkovCore`), `from_full(Q)`.
    Must be called under `jax.enable_x64(True)` (the threshold solvers do).
    """

    def __init__(self, core, group: int = MIX_GROUP):
        import jax.numpy as jnp

        self.core = core
        n, E = core.n, core.E
        self.n, self.E, self.M = n, E, 1 << E
        self.n1 = n - 1
        self.V = orthonormal_complement_of_ones(n)
        P = core.transition_matrices()  # (E, 2, 2), rows sum to 1
        groups = _mix_groups(P, group)
        self.layout = tuple((e, k) for e, k, _ in groups)
        self._K = tuple(jnp.asarray(K) for _, _, K in groups)
        Vj = jnp.asarray(self.V)
        self._lhat = _lhat_fn(n, E, tuple(core.src.tolist()), tuple(core.dst.tolist()))(
            jnp.asarray(mode_bits(E)), jnp.asarray(core.prm.w), Vj
        )
        self._apply = _compiled(self.layout, "apply")
        self._adjoint = _compiled(self.layout, "adjoint")
        self._dtau = _compiled(self.layout, "dtau")

    state_shape = property(lambda self: (self.M, self.n1, self.n1))

    def _run(self, fn, Y, tau):
        import jax.numpy as jnp

        Y = jnp.asarray(np.asarray(Y, np.float64).reshape(self.state_shape))
        return np.asarray(fn(self._lhat, self._K, Y, jnp.float64(tau)))

    def apply(self, Y, tau):
        return self._run(self._apply, Y, tau)

    def adjoint(self, R, tau):
        return self._run(self._adjoint, R, tau)

    def dtau(self, Y, tau):
        return self._run(self._dtau, Y, tau)

    def jax_fn(self, which: str, tau: float):
        """`(fn, args)`: `fn(Y, *args)` is `T_tau Y` (`which="apply"`) or `T_tau^* Y`
        (`"adjoint"`) as a pure JAX function on `(M, n-1, n-1)`, for the Arnoldi of
        `krylov.py` (traced inside its compiled step; no host copies)."""
        import jax.numpy as jnp

        return _raw(self.layout, which), (self._lhat, self._K, jnp.float64(tau))

    def start(self) -> np.ndarray:
        """`pi_s I` in every mode (stationary mode law): the reduced form of `pi_s J`."""
        pi = self.core.mode_probs(self.core.stationary_on()).reshape(-1)
        return pi[:, None, None] * np.eye(self.n1)[None]

    def to_full(self, Y) -> np.ndarray:
        Y = np.asarray(Y).reshape(self.state_shape)
        Q = np.einsum("ia,sab,jb->sij", self.V, Y, self.V, optimize=True)
        return Q.reshape(self.core.state_shape)

    def from_full(self, Q) -> np.ndarray:
        Q = np.asarray(Q).reshape(self.M, self.n, self.n)
        return np.einsum("ia,sij,jb->sab", self.V, Q, self.V, optimize=True)

    def memory_bytes(self, copies: int) -> int:
        return 8 * self.M * self.n1 * self.n1 * copies


@functools.lru_cache(maxsize=16)
def _lhat_fn(n, E, src, dst):
    import jax.numpy as jnp

    @jax.jit
    def f(bits, w, V):
        M = bits.shape[0]
        L = jnp.zeros((M, n, n), jnp.float64)
        for e in range(E):  # L_s = sum_e bit_e(s) a_e (e_i e_i' - e_i e_j'), e = (j -> i)
            c = w[e] * bits[:, e]
            L = L.at[:, dst[e], dst[e]].add(c).at[:, dst[e], src[e]].add(-c)
        return jnp.einsum("ia,sij,jb->sab", V, L, V)

    return f


@functools.lru_cache(maxsize=64)
def _compiled(layout, which):
    return jax.jit(_raw(layout, which), donate_argnums=(2,))


@functools.lru_cache(maxsize=64)
def _raw(layout, which):
    """The uncompiled `f(lhat, Ks, Y, tau)` of `apply`/`adjoint`/`dtau` (cached: its identity
    keys the compiled programs that trace it)."""
    import jax.numpy as jnp

    def wmul(A, Y, B):  # A_s Y_s B_s' for every mode
        return jnp.matmul(jnp.matmul(A, Y), jnp.swapaxes(B, -1, -2))

    def what(lhat, tau):
        eye = jnp.eye(lhat.shape[-1], dtype=lhat.dtype)
        return eye - tau * lhat

    if which == "apply":

        def f(lhat, Ks, Y, tau):
            W = what(lhat, tau)
            return _mix(wmul(W, Y, W), layout, Ks, transpose=True)

    elif which == "adjoint":

        def f(lhat, Ks, R, tau):
            W = jnp.swapaxes(what(lhat, tau), -1, -2)
            return wmul(W, _mix(R, layout, Ks, transpose=False), W)

    else:

        def f(lhat, Ks, Y, tau):
            W = what(lhat, tau)
            return -_mix(wmul(lhat, Y, W) + wmul(W, Y, lhat), layout, Ks, transpose=True)

    return f
