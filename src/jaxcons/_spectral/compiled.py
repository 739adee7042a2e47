"""The Markov second-moment operator as one compiled float64 JAX program (XLA, jit).

The state is held in grounded coordinates: the disagreement `x - mean(x) 1` is described by
its differences to the last node, `y = D x` with `D = [I, -1]` (shape `(n-1, n)`), so every
mode-conditioned moment `Q_s = J Q_s J` is `Q_s = (J R) Y_s (J R)'` with `Y_s = D Q_s D'`
(`R = [I; 0]`, and `D J R = I`), and

    T(Y)_{s'}   = sum_s Pi[s, s'] What_s Y_s What_s'          What_s = D W_s R = I - tau Lhat_s
    T^*(U)_s    = What_s' (sum_{s'} Pi[s, s'] U_{s'}) What_s
    dT/dtau (Y) = -sum_s Pi[s, s'] (Lhat_s Y_s What_s' + What_s Y_s Lhat_s')

on `M = 2^E` symmetric blocks (mode `s` has bit `E-1-e` for edge `e`, the order of
`MarkovCore`'s `(2,)*E` axes). A similarity of the operator on `J`-space: the spectrum, the
Perron pair (mapped back by `to_full`) and the slope `<U, T' V> / <U, V>` are those of the full
operator, and no projection `J . J` is needed. The point of these coordinates is that
`Lhat_s = D L_s R = sum_e b_e(s) a_e (D e_i)(R'(e_i - e_j))'` stays as sparse as the graph
(edge `e = (j -> i)`: `D e_i` is `e_i`, or `-1` for the last node; `R' e_j` is `e_j`, or `0`),
so `Lhat_s Y_s` is a few row differences per edge for every mode at once (`O(|E| n)` per
mode, where a dense `What_s Y_s What_s'` costs `O(n^3)`), with the edge bits `b_e(s)`
computed from the mode index inside the program (nothing of size `M x n^2` besides states).

The state is chunked and mode-minor, shape `(C, P, B)` (`M = C B`, `B = 2^CHUNK_BITS` modes a
chunk, mode `s = c B + b`): entry `p` of every block of a chunk is one contiguous vector over
its modes, so the products are elementwise passes over whole vectors, and they run chunk by
chunk (a loop whose intermediates stay in cache). Each block is stored packed, its upper
triangle with the off-diagonal entries times `sqrt 2` (`P = n(n-1)/2`, `packed=True`, the
default; `packed=False`: all `(n-1)^2` entries): the packing is an isometry of the symmetric
blocks, so inner products, the adjoint and the Perron pair carry over. `Pi = P_0 ⊗ ... ⊗
P_{E-1}` is applied a group of `MIX_GROUP` edges at a time as a `2^g x 2^g` mixing of the
mode axis, written out elementwise: the edges of the chunk's own bits inside the loop, those
of the chunk index in one pass over the state per group. The graph's structure is static in
each program; the weights, `Pi`'s factors and `tau` are arguments, so one program serves
every `tau` (and every weight and probability) of a graph.

Everything here runs under a scoped `jax.enable_x64(True)`; no global setting is changed.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

#: edges per group of the mode mixing (one fused pass over the state per group, `2^g` terms
#: per output: fewer passes against more arithmetic per number).
MIX_GROUP = 3
#: modes per chunk, as bits: the blocks' products run chunk by chunk (a loop over `(P, 2^b)`
#: slices whose intermediates stay in cache) with the mixing of the chunk's own edges; the
#: edges of the chunk index are mixed in passes over the whole state.
CHUNK_BITS = 8


def grounded_maps(n: int) -> tuple[np.ndarray, np.ndarray]:
    """`(D, R)`: `D = [I, -1]` (shape `(n-1, n)`, differences to the last node) and
    `R = [I; 0]` (shape `(n, n-1)`), with `D R = I` and `J R D = J`."""
    D = np.hstack([np.eye(n - 1), -np.ones((n - 1, 1))])
    R = np.vstack([np.eye(n - 1), np.zeros((1, n - 1))])
    return D, R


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


def _mix_high(Y, layout, Ks, transpose: bool):
    """`_mix` on the chunk axis (the first) of a `(C, P, B)` state."""
    return _mix(Y, layout, Ks, transpose, tail=Y.shape[1] * Y.shape[2], axis=0)


def _mix(Y, layout, Ks, transpose: bool, tail: int = 1, axis: int = -1):
    """`Pi' Y` (`transpose`) or `Pi Y` on a mode axis (`axis`, the last or the first, `tail`
    numbers after it), one group of edges at a time (`layout`: `(e, k)` pairs, the bits
    `e .. e+k-1` of the axis' index counted from its top bit).

    Each group is written out as `2^g` sums of `2^g` scaled slices rather than a batched
    `2^g x 2^g` matrix product: XLA fuses them into one pass over the state that streams
    memory."""
    import jax.numpy as jnp

    shape = Y.shape
    size = shape[axis]
    for (e, k), K in zip(layout, Ks, strict=True):
        Z = Y.reshape(-1, 1 << e, 1 << k, (size >> (e + k)) * tail)
        A = K.T if transpose else K  # out_a = sum_b A[a, b] Z_b
        parts = [Z[:, :, b] for b in range(1 << k)]
        out = []
        for a in range(1 << k):
            acc = A[a, 0] * parts[0]
            for b in range(1, 1 << k):
                acc = acc + A[a, b] * parts[b]
            out.append(acc)
        Y = jnp.stack(out, 2)
    return Y.reshape(shape)


class CompiledMarkov:
    """`T_tau`, its adjoint and `dT/dtau` of a `MarkovCore`, compiled, on `state_shape`:
    `(P, M)` packed symmetric blocks (`packed=True`, the default) or `((n-1)^2, M)`.

    **Methods:** `apply(Y, tau)`, `adjoint(R, tau)`, `dtau(Y, tau)` (NumPy in, NumPy out, float64),
    `start()`, `to_full(Y, left=False)` (the `(2,)*E + (n, n)` state of `MarkovCore`),
    `from_full(Q)`, `pack(B)` / `unpack(Y)` (between the state and `(M, n-1, n-1)` symmetric
    blocks). Must be called under `jax.enable_x64(True)` (the threshold solvers do).
    """

    def __init__(self, core, group: int = MIX_GROUP, packed: bool = True):
        import jax.numpy as jnp

        self.core = core
        n, E = core.n, core.E
        self.n, self.E, self.M = n, E, 1 << E
        self.n1 = n - 1
        self.packed = bool(packed)
        self.P = self.n1 * (self.n1 + 1) // 2 if self.packed else self.n1 * self.n1
        self.D, self.R = grounded_maps(n)
        self.low_bits = min(E, CHUNK_BITS)
        self.B = 1 << self.low_bits
        self.C = self.M // self.B
        h = E - self.low_bits
        P = core.transition_matrices()  # (E, 2, 2), rows sum to 1
        hi, lo = _mix_groups(P[:h], group), _mix_groups(P[h:], group)
        self.layout = (tuple((e, k) for e, k, _ in hi), tuple((e, k) for e, k, _ in lo))
        self._K = tuple(jnp.asarray(K) for _, _, K in (*hi, *lo))
        self._w = jnp.asarray(np.asarray(core.prm.w, np.float64))
        graph = (n, tuple(int(x) for x in core.src), tuple(int(x) for x in core.dst))
        self._key = (self.layout, graph, self.packed)
        self._apply = _compiled(*self._key, "apply")
        self._adjoint = _compiled(*self._key, "adjoint")
        self._dtau = _compiled(*self._key, "dtau")

    @property
    def state_shape(self):
        return (self.C, self.P, self.B)

    def pack(self, Y) -> np.ndarray:
        """`(M, n-1, n-1)` symmetric blocks to the state."""
        Y = np.asarray(Y, np.float64).reshape(self.M, self.n1, self.n1)
        if self.packed:
            iu, _, _, c = _pack_indices(self.n1)
            F = (Y[:, iu[0], iu[1]] + Y[:, iu[1], iu[0]]) * c
        else:
            F = Y.reshape(self.M, -1)
        return np.ascontiguousarray(F.reshape(self.C, self.B, self.P).transpose(0, 2, 1))

    def unpack(self, Y) -> np.ndarray:
        """The state to `(M, n-1, n-1)` symmetric blocks."""
        Y = np.asarray(Y, np.float64).reshape(self.state_shape)
        Y = Y.transpose(0, 2, 1).reshape(self.M, self.P)
        if self.packed:
            idx, scale = _unpack_indices(self.n1)
            Y = Y[:, idx] * scale
        return Y.reshape(self.M, self.n1, self.n1)

    def _run(self, fn, Y, tau):
        import jax.numpy as jnp

        Y = jnp.asarray(np.asarray(Y, np.float64).reshape(self.state_shape))
        return np.asarray(fn(self._w, self._K, Y, jnp.float64(tau)))

    def apply(self, Y, tau):
        return self._run(self._apply, Y, tau)

    def adjoint(self, R, tau):
        return self._run(self._adjoint, R, tau)

    def dtau(self, Y, tau):
        return self._run(self._dtau, Y, tau)

    def jax_fn(self, which: str, tau: float):
        """`(fn, args)`: `fn(w, Ks, Y, tau)` with `args = (w, Ks, tau)` is `T_tau Y`
        (`which="apply"`) or `T_tau^* Y` (`"adjoint"`) as a pure JAX function on `state_shape`,
        for the Arnoldi of `krylov.py` (traced inside its compiled cycle; no host copies). `fn`
        depends on the graph's structure only: `tau` and the parameters are arguments."""
        import jax.numpy as jnp

        return _raw(*self._key, which), (self._w, self._K, jnp.float64(tau))

    def start(self) -> np.ndarray:
        """`w_s D J D'` in every mode (`MarkovCore.start_weights`): the coordinates of
        `w_s J`."""
        pi = self.core.start_weights().reshape(-1)
        DJD = self.D @ self.D.T  # D J = D (D 1 = 0)
        return self.pack(pi[:, None, None] * DJD[None])

    def left_start(self, Y) -> np.ndarray:
        """The left coordinates `R' Q R` of the full state `Q` whose right coordinates are
        `Y` (`N Y_s N`, `N = R' J R = I - 11'/n`): the start of a left solve from a right
        vector (the left and right Perron vectors coincide for a normal operator)."""
        B = self.unpack(Y)
        N = np.eye(self.n1) - 1.0 / self.n
        return self.pack(np.einsum("ab,sbc,cd->sad", N, B, N, optimize=True))

    def to_full(self, Y, left: bool = False) -> np.ndarray:
        """The `(2,)*E + (n, n)` state of `MarkovCore`: `(J R) Y (J R)'` for a right vector,
        `J D' U D J` for a left one (`left=True`: the `U` with `<U, Q> = <coordinates of U,
        coordinates of Q>` on `J`-space)."""
        J = np.eye(self.n) - 1.0 / self.n
        A = J @ self.D.T if left else J @ self.R
        Q = np.einsum("ia,sab,jb->sij", A, self.unpack(Y), A, optimize=True)
        return Q.reshape(self.core.state_shape)

    def from_full(self, Q) -> np.ndarray:
        """The coordinates `D Q_s D'` of a `(2,)*E + (n, n)` state on `J`-space."""
        Q = np.asarray(Q).reshape(self.M, self.n, self.n)
        return self.pack(np.einsum("ai,sij,bj->sab", self.D, Q, self.D, optimize=True))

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


@functools.lru_cache(maxsize=64)
def _compiled(layout, graph, packed, which):
    return jax.jit(_raw(layout, graph, packed, which), donate_argnums=(2,))


def _lhat_rows(X, c, n, src, dst):
    """`Lhat_s X_s` for every mode, `X` as a list of `n-1` rows of shape `(n-1, M)`.

    Edge `e = (j -> i)` adds `c_e (X_i - X_j)` to row `i` (`X_{n-1} = 0`: the last node is the
    ground), and for `i` the last node, `-c_e (0 - X_j)` to every row."""
    g = n - 1
    rows = [None] * g
    common = None
    for e, (j, i) in enumerate(zip(src, dst, strict=True)):
        if i == g:  # D e_i = -1: -c_e (R'(e_i - e_j))' X = c_e X_j on every row
            t = c[e][None] * X[j]
            common = t if common is None else common + t
            continue
        d = X[i] - X[j] if j != g else X[i]
        t = c[e][None] * d
        rows[i] = t if rows[i] is None else rows[i] + t
    return _finish_rows(rows, common, X[0])


def _lhat_t_rows(X, c, n, src, dst):
    """`Lhat_s' X_s` for every mode (rows as in `_lhat_rows`).

    Edge `e = (j -> i)` adds `c_e t_e` to row `i` and subtracts it from row `j` (rows of the
    last node dropped), `t_e = (D e_i)' X`: row `i` of `X`, or minus the sum of the rows."""
    g = n - 1
    rows = [None] * g
    total = None
    for e, (j, i) in enumerate(zip(src, dst, strict=True)):
        if i == g:
            if total is None:
                total = functools.reduce(lambda a, b: a + b, X)
            t = -(c[e][None] * total)
        else:
            t = c[e][None] * X[i]
        if i != g:
            rows[i] = t if rows[i] is None else rows[i] + t
        if j != g:
            rows[j] = -t if rows[j] is None else rows[j] - t
    return _finish_rows(rows, None, X[0])


def _finish_rows(rows, common, like):
    import jax.numpy as jnp

    out = []
    for r in rows:
        if r is None:
            r = jnp.zeros_like(like) if common is None else common
        elif common is not None:
            r = r + common
        out.append(r)
    return out


@functools.lru_cache(maxsize=64)
def _raw(layout, graph, packed, which):
    """The uncompiled `f(w, Ks, Y, tau)` of `apply`/`adjoint`/`dtau` (cached: its identity
    keys the compiled programs that trace it). `graph = (n, src, dst)`; `packed`: the state is
    `(C, P, B)` packed blocks, else `(C, (n-1)^2, B)`; `layout = (high, low)` groups of the
    mixing, on the chunk index and inside a chunk."""
    import jax.numpy as jnp

    n, src, dst = graph
    E, n1 = len(src), n - 1
    high, low = layout
    if packed:
        _, fu, fl, cw = _pack_indices(n1)
        idx, scale = _unpack_indices(n1)
        fu, fl, idx = (np.asarray(a, np.int32) for a in (fu, fl, idx))

        def rows_of(Y):  # list of n1 rows (n1, B) of the symmetric blocks
            F = jnp.take(Y, idx, axis=0) * scale[:, None]
            return list(F.reshape(n1, n1, -1))

        def pack(Z):  # Z: (n1, n1, B), symmetric up to rounding
            F = Z.reshape(n1 * n1, -1)
            return (jnp.take(F, fu, axis=0) + jnp.take(F, fl, axis=0)) * cw[:, None]

    else:

        def rows_of(Y):
            return list(Y.reshape(n1, n1, -1))

        def pack(Z):
            return 0.5 * (Z + jnp.swapaxes(Z, 0, 1)).reshape(n1 * n1, -1)

    def stack(rows):
        return jnp.stack(rows, 0)

    def transpose(rows):
        return list(jnp.swapaxes(stack(rows), 0, 1))

    def gamma(w, y, c, tau, left, deriv):
        """One chunk `(P, B)`: `W X W'` (or its `tau`-derivative) for every mode, `W = What_s`
        (`left`) or `What_s'`."""
        X = rows_of(y)
        B = y.shape[-1]
        s = c * B + jnp.arange(B, dtype=jnp.int32)
        cf = [w[e] * ((s >> (E - 1 - e)) & 1).astype(w.dtype) for e in range(E)]
        f = _lhat_rows if left else _lhat_t_rows
        G = f(X, cf, n, src, dst)
        K = stack(f(transpose(G), cf, n, src, dst))
        G = stack(G)
        S = G + jnp.swapaxes(G, 0, 1)
        if deriv:
            return pack(S - (2.0 * tau) * K)
        return pack(stack(X) - tau * S + (tau * tau) * K)

    def chunks(body, Y, *args):
        C = Y.shape[0]
        return jax.lax.map(lambda a: body(a[0], a[1], *args), (Y, jnp.arange(C, dtype=jnp.int32)))

    nK = len(high)

    if which == "apply":

        def f(w, Ks, Y, tau):
            def body(y, c):
                return _mix(gamma(w, y, c, tau, True, False), low, Ks[nK:], True)

            return _mix_high(chunks(body, Y), high, Ks[:nK], True)

    elif which == "adjoint":

        def f(w, Ks, R, tau):
            def body(r, c):
                return gamma(w, _mix(r, low, Ks[nK:], False), c, tau, False, False)

            return chunks(body, _mix_high(R, high, Ks[:nK], False))

    else:

        def f(w, Ks, Y, tau):
            def body(y, c):
                return _mix(gamma(w, y, c, tau, True, True), low, Ks[nK:], True)

            return -_mix_high(chunks(body, Y), high, Ks[:nK], True)

    return f
