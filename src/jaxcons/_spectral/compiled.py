"""The Markov second-moment operator as one compiled float64 JAX program (XLA, jit).

The state is held in reduced coordinates: with `V` an orthonormal basis of `1-perp` (shape
`(n, n-1)`), every mode-conditioned moment `Q_s = J Q_s J` is `V Y_s V'`, and

    T(Y)_{s'}   = sum_s Pi[s, s'] What_s Y_s What_s'          What_s = V' W_s V = I - tau Lhat_s
    T^*(R)_s    = What_s' (sum_{s'} Pi[s, s'] R_{s'}) What_s
    dT/dtau (Y) = -sum_s Pi[s, s'] (Lhat_s Y_s What_s' + What_s Y_s Lhat_s')

on `M = 2^E` symmetric blocks (mode `s` has bit `E-1-e` for edge `e`, the order of
`MarkovCore`'s `(2,)*E` axes). The projection `J . J` is gone (it is built into `V`). Each
block is stored packed, its upper triangle with the off-diagonal entries times `sqrt 2`
(`P = n(n-1)/2` numbers, shape `(M, P)`): the packing is an isometry of the symmetric blocks,
so inner products, the adjoint and the Perron pair (symmetric, Krein-Rutman) carry over
unchanged, and every pass over the state, of the mode mixing and of the Arnoldi basis, moves
about half the memory of full blocks. The `W_s`-products are batched matrix products on the
unpacked blocks, and `Pi = P_0 ⊗ ... ⊗ P_{E-1}` is applied a group of `MIX_GROUP` edges at a
time as a `2^g x 2^g` mixing of the mode axis, written out elementwise (one fused pass over
the state per group instead of one per edge). The input buffer of `apply`/`adjoint` is
donated to the output where XLA can reuse it.

Everything here runs under a scoped `jax.enable_x64(True)`; no global setting is changed.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .basis import orthonormal_complement_of_ones

#: edges per group of the mode mixing (one fused pass over the state per group, `2^g` terms
#: per output: fewer passes against more arithmetic per number).
MIX_GROUP = 3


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
    """`Pi' Y` (`transpose`) or `Pi Y` on the mode axis, one group of edges at a time.

    Each group is written out as `2^g` sums of `2^g` scaled slices rather than a batched
    `2^g x 2^g` matrix product: XLA fuses them into one pass over the state that streams
    memory, where the small matrix products of a dot ran several times slower (the mode axis
    sits in the middle of the array, between the earlier modes and the `N x N` blocks)."""
    import jax.numpy as jnp

    shape = Y.shape
    for (e, k), K in zip(layout, Ks, strict=True):
        Z = Y.reshape(1 << e, 1 << k, -1)
        A = K.T if transpose else K  # out_a = sum_b A[a, b] Z_b
        parts = [Z[:, b] for b in range(1 << k)]
        out = []
        for a in range(1 << k):
            acc = A[a, 0] * parts[0]
            for b in range(1, 1 << k):
                acc = acc + A[a, b] * parts[b]
            out.append(acc)
        Y = jnp.stack(out, 1)
    return Y.reshape(shape)


class CompiledMarkov:
    """`T_tau`, its adjoint and `dT/dtau` of a `MarkovCore`, compiled, on `state_shape`:
    `(M, P)` packed symmetric blocks (`packed=True`, the default) or `(M, n-1, n-1)`.

    **Methods:** `apply(Y, tau)`, `adjoint(R, tau)`, `dtau(Y, tau)` (NumPy in, NumPy out, float64),
    `start()`, `to_full(Y)` (the `(2,)*E + (n, n)` state of `MarkovCore`), `from_full(Q)`,
    `pack(B)` / `unpack(Y)` (between the state and `(M, n-1, n-1)` symmetric blocks).
    Must be called under `jax.enable_x64(True)` (the threshold solvers do).
    """

    def __init__(self, core, group: int = MIX_GROUP, packed: bool = True):
        import jax.numpy as jnp

        self.core = core
        n, E = core.n, core.E
        self.n, self.E, self.M = n, E, 1 << E
        self.n1 = n - 1
        self.packed = bool(packed)
        self.P = self.n1 * (self.n1 + 1) // 2 if self.packed else self.n1 * self.n1
        self.V = orthonormal_complement_of_ones(n)
        P = core.transition_matrices()  # (E, 2, 2), rows sum to 1
        groups = _mix_groups(P, group)
        self.layout = tuple((e, k) for e, k, _ in groups)
        self._K = tuple(jnp.asarray(K) for _, _, K in groups)
        self._lhat = _lhat_fn(n, E, tuple(core.src.tolist()), tuple(core.dst.tolist()))(
            jnp.asarray(mode_bits(E)), jnp.asarray(core.prm.w), jnp.asarray(self.V)
        )
        self._key = (self.layout, self.n1 if self.packed else 0)
        self._apply = _compiled(*self._key, "apply")
        self._adjoint = _compiled(*self._key, "adjoint")
        self._dtau = _compiled(*self._key, "dtau")

    @property
    def state_shape(self):
        return (self.M, self.P) if self.packed else (self.M, self.n1, self.n1)

    def pack(self, Y) -> np.ndarray:
        """`(M, n-1, n-1)` symmetric blocks to the state (packed: `(M, P)`)."""
        Y = np.asarray(Y, np.float64).reshape(self.M, self.n1, self.n1)
        if not self.packed:
            return Y
        iu, _, _, c = _pack_indices(self.n1)
        return (Y[:, iu[0], iu[1]] + Y[:, iu[1], iu[0]]) * c

    def unpack(self, Y) -> np.ndarray:
        """The state to `(M, n-1, n-1)` symmetric blocks."""
        Y = np.asarray(Y, np.float64).reshape(self.state_shape)
        if not self.packed:
            return Y
        idx, scale = _unpack_indices(self.n1)
        return (Y[:, idx] * scale).reshape(self.M, self.n1, self.n1)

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
        (`"adjoint"`) as a pure JAX function on `state_shape`, for the Arnoldi of
        `krylov.py` (traced inside its compiled step; no host copies)."""
        import jax.numpy as jnp

        return _raw(*self._key, which), (self._lhat, self._K, jnp.float64(tau))

    def start(self) -> np.ndarray:
        """`pi_s I` in every mode (stationary mode law): the reduced form of `pi_s J`."""
        pi = self.core.mode_probs(self.core.stationary_on()).reshape(-1)
        return self.pack(pi[:, None, None] * np.eye(self.n1)[None])

    def to_full(self, Y, left: bool = False) -> np.ndarray:
        """The `(2,)*E + (n, n)` state of `MarkovCore`, `V Y V'` (the same map for a left
        vector, `left=True`: the coordinates are orthonormal)."""
        Q = np.einsum("ia,sab,jb->sij", self.V, self.unpack(Y), self.V, optimize=True)
        return Q.reshape(self.core.state_shape)

    def from_full(self, Q) -> np.ndarray:
        Q = np.asarray(Q).reshape(self.M, self.n, self.n)
        return self.pack(np.einsum("ia,sij,jb->sab", self.V, Q, self.V, optimize=True))

    def memory_bytes(self, copies: int) -> int:
        return 8 * self.M * self.P * copies


@functools.lru_cache(maxsize=16)
def _pack_indices(n1):
    """`(iu, flat_upper, flat_lower, c)`: the upper triangle `iu` of an `n1 x n1` block, its
    flat indices and those of its mirror, and the packing weights (`1/2` on the diagonal,
    where both indices coincide; `1/sqrt 2` off it)."""
    iu = np.triu_indices(n1)
    c = np.where(iu[0] == iu[1], 0.5, np.sqrt(0.5))
    return iu, iu[0] * n1 + iu[1], iu[1] * n1 + iu[0], c


@functools.lru_cache(maxsize=16)
def _unpack_indices(n1):
    """`(idx, scale)`: flat `(n1*n1,)` index of each block entry into the packed vector, and
    its weight (`1` on the diagonal, `1/sqrt 2` off it)."""
    iu = np.triu_indices(n1)
    idx = np.zeros((n1, n1), np.int64)
    idx[iu] = np.arange(len(iu[0]))
    idx[iu[1], iu[0]] = np.arange(len(iu[0]))
    scale = np.where(np.eye(n1, dtype=bool), 1.0, np.sqrt(0.5))
    return idx.reshape(-1), scale.reshape(-1)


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
def _compiled(layout, n1, which):
    return jax.jit(_raw(layout, n1, which), donate_argnums=(2,))


@functools.lru_cache(maxsize=64)
def _raw(layout, n1, which):
    """The uncompiled `f(lhat, Ks, Y, tau)` of `apply`/`adjoint`/`dtau` (cached: its identity
    keys the compiled programs that trace it). `n1 > 0`: the state is packed, `(M, P)`; `0`:
    full blocks `(M, n-1, n-1)`."""
    import jax.numpy as jnp

    if n1:
        _, fu, fl, c = _pack_indices(n1)
        idx, scale = _unpack_indices(n1)

        def unpack(Y):
            return (jnp.take(Y, idx, axis=1) * scale).reshape(Y.shape[0], n1, n1)

        def pack(Y):
            F = Y.reshape(Y.shape[0], n1 * n1)
            return (jnp.take(F, fu, axis=1) + jnp.take(F, fl, axis=1)) * c

    else:

        def unpack(Y):
            return Y

        def pack(Y):
            return Y

    def wmul(A, Y, B):  # A_s Y_s B_s' for every mode
        return jnp.matmul(jnp.matmul(A, Y), jnp.swapaxes(B, -1, -2))

    def what(lhat, tau):
        eye = jnp.eye(lhat.shape[-1], dtype=lhat.dtype)
        return eye - tau * lhat

    if which == "apply":

        def f(lhat, Ks, Y, tau):
            W = what(lhat, tau)
            return _mix(pack(wmul(W, unpack(Y), W)), layout, Ks, transpose=True)

    elif which == "adjoint":

        def f(lhat, Ks, R, tau):
            W = jnp.swapaxes(what(lhat, tau), -1, -2)
            return pack(wmul(W, unpack(_mix(R, layout, Ks, transpose=False)), W))

    else:

        def f(lhat, Ks, Y, tau):
            W = what(lhat, tau)
            Y = unpack(Y)
            return -_mix(pack(wmul(lhat, Y, W) + wmul(W, Y, lhat)), layout, Ks, transpose=True)

    return f
