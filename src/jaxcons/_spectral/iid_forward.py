"""The i.i.d. second-moment operator on symmetric states, for the Newton threshold root find.

`T_tau(S) = J (S - tau A0(S) + tau^2 B0(S)) J` with `A0(S) = Lq S + S Lq'` and
`B0(S) = Lq S Lq' + D(S)` (`D` the diagonal edge-variance term, see `operators.py`). On a
symmetric `S`, `S Lq' = (Lq S)'` and `Lq S Lq' = Lq (Lq S)'`, so one application is two sparse
products `P = Lq S`, `Lq P'` (`O((|E| + N) N)`) and a few `O(N^2)` passes, against the
`O(N^3)` dense products of the generalized-eigenvalue form (`GenEigIID`). The symmetric part of
`J (c0 S + 2 c1 P + c2 B0(S)) J` is `J (c0 S + c1 A0(S) + c2 B0(S)) J`, so the transpose of `P`
is never added explicitly: the output is assembled symmetric, tile pair by tile pair, from three
work arrays kept between applications (no fresh `(N, N)` array but the output), and centred.
Every step is split between a few threads in a way that leaves the bits alone (row blocks of
the sparse products, row tiles of the passes; the reductions of `fixed_sums.py`), so the same
call gives the same numbers whatever the machine's thread count.

The operator is a map of symmetric matrices (the second moments; its spectral radius there is
the radius on all matrices, the Perron vector being PSD). Its adjoint for the Frobenius inner
product is `T_tau^*(R) = J (R - tau (Lq' R + R Lq) + tau^2 (Lq' R Lq + D^*(R))) J`,
`D^*(R) = sum_e c_e a_e^2 R_ii (e_i - e_j)(e_i - e_j)'` for `e = (j, i)`.

`auto_method` is the i.i.d. threshold's `method="auto"` rule: a function of the graph only.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float
from scipy.sparse import _sparsetools
from scipy.sparse.csgraph import breadth_first_order

from .fixed_sums import POOL_THREADS, fdot, fnorm, pool

#: `method="auto"` for the i.i.d. threshold: the Newton root find on this operator from this
#: many nodes on (below, geneig's `O(N^3)` dense work is small and it needs no root find) ...
FORWARD_MIN_N = 256
#: ... on graphs whose hop radius from node 0 (edges taken both ways) is at most this. The
#: forward eigen-solves converge at the rate of `T_tau`'s spectral gap, which the slow
#: (smooth) modes close like the inverse square of the graph's length scale: a long cycle or a
#: lattice has eigenvalues `1 - O(1/N^2)` next to the Perron value, where geneig (whose
#: operator `A^{-1} B` has no such cluster) is the method that converges.
FORWARD_MAX_HOPS = 12


def hop_radius(n: int, src: np.ndarray, dst: np.ndarray) -> int:
    """Largest breadth-first distance from node 0 on the graph with every edge taken both
    ways (`n` if some node is unreached). `O(N + |E|)`."""
    if n <= 1:
        return 0
    adj = sp.coo_array((np.ones(len(src)), (src, dst)), shape=(n, n)).tocsr()
    adj = (adj + adj.T).tocsr()
    order, pred = breadth_first_order(adj, 0, directed=True, return_predecessors=True)
    if len(order) < n:
        return n
    depth = np.zeros(n, np.int64)
    for v in order[1:]:  # breadth-first order: a node's predecessor comes before it
        depth[v] = depth[pred[v]] + 1
    return int(depth.max())


def auto_method(n: int, src: np.ndarray, dst: np.ndarray) -> str:
    """`"newton"` (the forward operator) for a large graph of small hop radius, `"geneig"`
    otherwise (`FORWARD_MIN_N`, `FORWARD_MAX_HOPS`)."""
    if n < FORWARD_MIN_N:
        return "geneig"
    return "newton" if hop_radius(n, src, dst) <= FORWARD_MAX_HOPS else "geneig"


#: the tile of the blocked transposes and of the symmetrised assembly (in cache, where
#: NumPy's strided transpose is not)
_TILE = 256


def _center(X: np.ndarray) -> np.ndarray:
    """`J X J` in place."""
    X -= X.mean(axis=1, keepdims=True)
    X -= X.mean(axis=0, keepdims=True)
    return X


def _tiles(fn, n: int) -> None:
    """`fn(a)` for every row tile start `a` of an `(n, n)` state, shared among the pool's
    threads (each writes its own entries: the result does not depend on the count)."""
    starts = range(0, n, _TILE)
    if n < 2 * _TILE or POOL_THREADS == 1:
        for a in starts:
            fn(a)
    else:
        list(pool().map(fn, starts))


def _center_symmetric(X: np.ndarray) -> np.ndarray:
    """`J X J` in place for an exactly symmetric `X`: `X_ij - ((r_i + r_j) - mu)` with `r` the
    row means and `mu` their mean (one read and one write pass; the result is exactly
    symmetric, `r_i + r_j` being commutative)."""
    n = X.shape[0]
    r = np.empty(n)

    def means(a):
        r[a : a + _TILE] = X[a : a + _TILE].mean(axis=1)

    _tiles(means, n)
    mu = r.mean()

    def sub(a):
        X[a : a + _TILE] -= (r[a : a + _TILE, None] + r[None, :]) - mu

    _tiles(sub, n)
    return X


def _transpose_into(X: np.ndarray, out: np.ndarray) -> np.ndarray:
    """`X'` written into `out` (C-ordered), in row tiles."""

    def one(a):
        out[:, a : a + _TILE] = X[a : a + _TILE].T

    _tiles(one, X.shape[0])
    return out


def _assembled(terms, out: np.ndarray, upper=None) -> np.ndarray:
    """The symmetric part of `sum_k c_k M_k` (`terms`: pairs `(c_k, M_k)` of square arrays),
    plus `c M` for `upper = (c, M)`, a symmetric `M` of which only the tiles on and above the
    diagonal are filled (`_upper_product`), written into `out` tile pair by tile pair (one
    read of each array, one write of `out`, no full-size temporary); `out` is exactly
    symmetric."""
    n = out.shape[0]

    def tile(rs, cs):
        acc = np.zeros((rs.stop - rs.start, cs.stop - cs.start))
        for c, M in terms:
            acc += M[rs, cs] * c if c != 1.0 else M[rs, cs]
        return acc

    def row(a):
        ra = slice(a, min(n, a + _TILE))
        D = tile(ra, ra)
        if upper is not None:
            D += upper[1][ra, ra] * upper[0]
        D += D.T.copy()
        D *= 0.5
        out[ra, ra] = D
        for b in range(a + _TILE, n, _TILE):
            rb = slice(b, min(n, b + _TILE))
            U = tile(ra, rb)
            U += tile(rb, ra).T
            U *= 0.5
            if upper is not None:
                U += upper[1][ra, rb] * upper[0]
            out[ra, rb] = U
            out[rb, ra] = U.T

    _tiles(row, n)
    return out


#: rows per block from which the sparse products are split between the pool's threads (row
#: blocks: each output row is computed as in one product, so the result does not depend on
#: the count; SciPy releases the GIL there)
_SPLIT_MIN_ROWS = 512


def _row_blocks(L) -> list:
    """`[(a, b, L[a:b])]`: `L` (CSR) cut into `POOL_THREADS` row blocks of similar size."""
    n = L.shape[0]
    k = POOL_THREADS if n >= _SPLIT_MIN_ROWS * POOL_THREADS else 1
    cuts = np.linspace(0, n, k + 1).astype(int)
    return [(int(a), int(b), L[a:b].tocsr()) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


def _block_product(blk, X: np.ndarray, out: np.ndarray) -> None:
    """`out[a:b] = L[a:b] @ X` in place (SciPy's CSR kernel, accumulating into the zeroed
    rows: no new array, so no fresh pages to fault in an application)."""
    a, b, L = blk
    Y = out[a:b]
    Y.fill(0.0)
    _sparsetools.csr_matvecs(
        b - a, X.shape[0], X.shape[1], L.indptr, L.indices, L.data, X.reshape(-1), Y.reshape(-1)
    )


def _sparse_times_dense(blocks, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """`L @ X` (dense C-ordered, written into `out` when given) from `L`'s row blocks, one
    thread a block."""
    X = np.ascontiguousarray(X, np.float64)
    if out is None:
        out = np.empty((blocks[-1][1], X.shape[1]))
    if len(blocks) == 1:
        _block_product(blocks[0], X, out)
        return out
    list(pool().map(lambda blk: _block_product(blk, X, out), blocks))
    return out


class IIDForward:
    """`T_tau`, `T_tau^*` and `d T_tau / d tau` on symmetric `(n, n)` states of an `IIDCore`.

    The operator interface of the Newton root find: `apply(S, tau)`, `adjoint(R, tau)`,
    `dtau(S, tau)`, `start()`, `state_shape`, `to_full(X, left=False)`; and `parts(S)`, the
    pair `(A(S), B(S))` with `T_tau = I - tau A + tau^2 B` on `J S J = S`.
    """

    def __init__(self, core):
        self.core = core
        self.n = core.n
        self.Lq, self.LqT = core.Lq, core.LqT
        self._rows = _row_blocks(self.Lq), _row_blocks(self.LqT)
        self._csr = self.Lq.tocsr()
        i, j = core.dst, core.src
        self._i, self._j, self._ca2 = i, j, core.ca2
        self._diag = np.diag_indices(core.n)
        self._work = None

    state_shape = property(lambda self: (self.n, self.n))

    def start(self) -> Float[np.ndarray, "n n"]:
        return self.core.start()

    def to_full(self, X, left: bool = False):
        return X

    def _scratch(self):
        """`(P, Pt, X)`: the operator's three `(n, n)` work arrays, allocated once and reused
        by every application (a fresh array would be page-faulted in each time)."""
        if self._work is None:
            self._work = tuple(np.empty((self.n, self.n)) for _ in range(3))
        return self._work

    def _lq(self, X, out=None):
        return _sparse_times_dense(self._rows[0], X, out)

    def _lqt(self, X, out=None):
        return _sparse_times_dense(self._rows[1], X, out)

    def _diag_term(self, S):
        i, j = self._i, self._j
        v = self._ca2 * (S[i, i] - S[i, j] - S[j, i] + S[j, j])
        return np.bincount(i, weights=v, minlength=self.n)

    def _products(self, S, second: bool = True):
        """`(P, X)` = `(Lq S, Lq S Lq' + D(S))` in the work arrays (`X` is `None` without
        `second`; only its tiles on and above the diagonal are filled, `_upper_product`);
        `S Lq' = (Lq S)'` on a symmetric `S`."""
        P, _, X = self._scratch()
        self._lq(S, P)
        if not second:
            return P, None
        self._upper_product(P, X)
        X[self._diag] += self._diag_term(S)
        return P, X

    def _upper_product(self, P, X) -> None:
        """The tiles on and above the diagonal of `X = Lq P'` (symmetric when `P = Lq S`,
        `S` symmetric: half the work of the full product). Column tile `c:d` is
        `Lq[:d] @ P[c:d]'` (a column block of `P'` is a transposed row block of `P`: no full
        transpose); each entry is one row of one product, whatever the threads."""
        L, n = self._csr, self.n

        def one(c):
            d = min(n, c + _TILE)
            Z = np.ascontiguousarray(P[c:d].T)
            Y = np.zeros((d, d - c))
            _sparsetools.csr_matvecs(
                d, n, d - c, L.indptr, L.indices, L.data, Z.reshape(-1), Y.reshape(-1)
            )
            X[:d, c:d] = Y

        _tiles(one, n)

    def _combine(self, S, c0: float, c1: float, c2: float) -> Float[np.ndarray, "n n"]:
        """`J (c0 S + c1 A0(S) + c2 B0(S)) J` for a symmetric `(n, n)` `S` (a new array).

        The symmetric part of `c0 S + 2 c1 P + c2 X` is assembled tile by tile from the work
        arrays, then centred."""
        S = np.ascontiguousarray(S, np.float64)
        P, X = self._products(S, second=c2 != 0.0)
        terms = [(c, M) for c, M in ((c0, S), (2.0 * c1, P)) if c != 0.0]
        upper = (c2, X) if c2 != 0.0 else None
        return _center_symmetric(_assembled(terms, np.empty((self.n, self.n)), upper))

    def apply(self, S, tau: float) -> Float[np.ndarray, "n n"]:
        """`T_tau(S)` for a symmetric `S = J S J`."""
        return self._combine(S, 1.0, -tau, tau * tau)

    def dtau(self, S, tau: float) -> Float[np.ndarray, "n n"]:
        """`d T_tau(S) / d tau = J (-A0(S) + 2 tau B0(S)) J`."""
        return self._combine(S, 0.0, -1.0, 2.0 * tau)

    def parts(self, S) -> tuple[Float[np.ndarray, "n n"], Float[np.ndarray, "n n"]]:
        """`(J A0(S) J, J B0(S) J)` (symmetric parts, from one product `Lq S`; new arrays)."""
        P, X = self._products(np.ascontiguousarray(S, np.float64))
        A = _center_symmetric(_assembled([(2.0, P)], np.empty((self.n, self.n))))
        B = _center_symmetric(_assembled([], np.empty((self.n, self.n)), (1.0, X)))
        return A, B

    def power_start(self, steps: int, rtol: float, counter=None):
        """`(t, S, applications)`: a first point and vector for the root find, by the
        nonlinear power iteration `t_k = <S_k, A S_k> / <S_k, B S_k>` (the root of
        `<S, T_t S> = <S, S>`), `S_{k+1} = T_{t_k}(S_k) / |.|` from `S_0 = J`, one `parts` a
        step (`T_t` for any `t` from them), until `t` moves by less than `rtol` relatively or
        after `steps` steps. At the Perron vector of the threshold `t_k` is the threshold;
        each step brings `S` closer to it at the power method's rate, without a Krylov basis.
        `counter()` is called after each step."""
        S = self.start().copy()
        S /= fnorm(S)
        t = float("nan")
        done = 0
        for _ in range(steps):
            A, B = self.parts(S)
            done += 1
            if counter is not None:
                counter()
            den = fdot(S, B)
            new = fdot(S, A) / den if den > 0.0 else float("nan")
            if not (np.isfinite(new) and new > 0.0):
                break
            B *= new * new
            A *= -new
            B += A
            B += S  # T_t(S)
            nrm = fnorm(B)
            if not (np.isfinite(nrm) and nrm > 0.0):
                break
            S, B = B / nrm, None
            close = np.isfinite(t) and abs(new - t) <= rtol * new
            t = new
            if close:
                break
        return t, S, done

    def adjoint(self, R, tau: float) -> Float[np.ndarray, "n n"]:
        """`T_tau^*(R)` for a symmetric `R` (projected first: `T^*(J R J)`; a new array)."""
        R = _center(np.array(R, np.float64))
        P, Pt, X = self._scratch()
        self._lqt(R, P)
        self._lqt(_transpose_into(P, Pt), X)  # Lq' R Lq
        i, j = self._i, self._j
        wgt = self._ca2 * R[i, i]
        n = self.n
        d = np.bincount(i, weights=wgt, minlength=n) + np.bincount(j, weights=wgt, minlength=n)
        X[self._diag] += d
        flat = X.reshape(-1)
        np.subtract.at(flat, i * n + j, wgt)
        np.subtract.at(flat, j * n + i, wgt)
        terms = ((1.0, R), (-2.0 * tau, P), (tau * tau, X))
        return _center_symmetric(_assembled(terms, np.empty((n, n))))

    #: the tolerance of the Newton root find's first eigen-solves (see `FIRST_TOL`)
    first_tol = property(lambda self: FIRST_TOL)

    def quadratic_model(self, U, V) -> QuadraticModel:
        """The model `<U, T_t V> / <U, V>` of `rho(t)` from a left/right Perron pair."""
        return QuadraticModel(self, U, V)

    def rayleigh_tau(self, S) -> float:
        """`<S, A(S)> / <S, B(S)>`: the `tau` at which `<S, T_tau(S)> = <S, S>` (the root of
        the quadratic `1 - tau a + tau^2 b = 1`); at an eigenvector of `T` with eigenvalue 1 it
        is the threshold itself. `nan` when `<S, B(S)> <= 0`."""
        a, b = self.parts(S)
        den = fdot(S, b)
        return fdot(S, a) / den if den > 0.0 else float("nan")


#: the tolerance of the first eigen-solves (right and left vectors at the first point): the
#: quadratic model's root is accurate to second order in their error, and the later solves
#: are warm-started near the root
FIRST_TOL = 1e-4


class QuadraticModel:
    """`rho(t) ~ m(t) = <U, T_t V> / <U, V> = 1 - a t + b t^2` from a left/right Perron pair
    `(U, V)` at one point `tm` (`T_t = I - t A + t^2 B` is quadratic in `t`): `m` has `rho`'s
    value and slope at `tm` (the eigenvalue's first-order perturbation), so
    `rho - m = O((t - tm)^2)`. `first_root()` is `a / b`, the root other than `t = 0` of
    `m(t) = 1` (the two-sided generalized Rayleigh quotient `<U, A V> / <U, B V>`);
    `root(t0, tm, c)` the root nearest `t0` of `m(t) + c (t - tm)^2 = 1`.
    """

    def __init__(self, op: IIDForward, U, V):
        A, B = op.parts(V)
        n0 = fdot(U, V)
        self.a = fdot(U, A) / n0 if n0 else float("nan")
        self.b = fdot(U, B) / n0 if n0 else float("nan")
        self.valid = bool(np.isfinite(self.a) and np.isfinite(self.b) and self.a > 0 < self.b)

    def value(self, t: float) -> float:
        return 1.0 - self.a * t + self.b * t * t

    def slope(self, t: float) -> float:
        return -self.a + 2.0 * self.b * t

    def first_root(self) -> float:
        return self.a / self.b

    def root(self, t0: float, tm: float, c: float) -> float:
        """Root nearest `t0` of `(b + c) t^2 - (a + 2 c tm) t + c tm^2 = 0` (nan if none)."""
        k2, k1, k0 = self.b + c, -(self.a + 2.0 * c * tm), c * tm * tm
        disc = k1 * k1 - 4.0 * k2 * k0
        if not (disc >= 0.0 and k2 != 0.0):
            return float("nan")
        # the two roots without cancellation: w = -(k1 + sign(k1) sqrt(disc)) / 2, roots
        # w / k2 and k0 / w
        w = -0.5 * (k1 + np.copysign(np.sqrt(disc), k1))
        roots = [w / k2, k0 / w if w != 0.0 else float("nan")]
        roots = [x for x in roots if np.isfinite(x)]
        return float(min(roots, key=lambda x: abs(x - t0))) if roots else float("nan")
