"""The i.i.d. threshold as a generalized eigenvalue: `tau_dagger = 1 / rho(A^{-1} B)`.

See docs/theory/mean-square.md.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg import blas

from .basis import _ones_reflector
from .sylvester import _block_diagonal_form, _BlockDiagonal, solve_lyapunov_triangular

#: numbers per chunk of gathered rows in the edge sums of `GenEigIID.b` (bounds their memory)
_EDGE_CHUNK_NUMBERS = 1 << 22
#: the edge sums gather four rows of `n - 1` numbers per edge, or form `S = P U'` (`2 n^3`
#: flops, at BLAS-3 speed): the product once `|E|` exceeds `n^2` over this
_EDGE_GATHER_PER_PRODUCT = 200


class GenEigIID:
    """`A^{-1} B` and its adjoint on symmetric `S = J S J`, in real-Schur coordinates.

    With `V` an orthonormal basis of `1-perp`, `M = V' Lq V = Z T Z'` (one real Schur
    factorisation) and `U = V Z`, a matrix `S = U Y U'` maps to `Y`; then
    `A(Y) = T Y + Y T'` (solved by `solve_sylvester_triangular`) and
    `B(Y) = T Y T' + U' D(U Y U') U`. The adjoint uses `T'` (reversed to upper form) and
    `B^*(Y) = T' Y T + sum_e c_e a_e^2 R_ii r_e r_e'`, `r_e = U_i - U_j`.
    `tau_dagger = 1 / rho(A^{-1} B)` (see docs/theory/mean-square.md).

    A symmetric `Lq` is diagonalised (`eigh`: `T` diagonal); a Schur form that is block
    diagonal to rounding (a normal `M`, e.g. a directed cycle) is made exactly block diagonal
    (`BLOCK_DIAGONAL_RTOL`). Then `A` is solved and `T Y T'` formed block by block in
    `O(n^2)`, and an application costs two `O(n^3)` products (`U Y` and `U' D U`).

    Scaling: `A` is of order `q` and `B` of order `q^2 + q (1 - q)`, so for small `q` the
    products in `B` underflow and the Lyapunov solves lose their accuracy long before `A^{-1} B`
    (of order 1: `tau_dagger` has a finite limit as `q -> 0`) does. Everything is therefore held
    divided by `s`, the power of two nearest below `max_e q_e a_e` (an exact rescaling):
    `A^{-1} B = (A/s)^{-1} (B/s)` with `B/s = s (T/s) Y (T/s)' + U' (D/s)(U Y U') U`.
    """

    def __init__(self, core):  # an `operators.IIDCore`
        self.core = core
        n = core.n
        u, beta = _ones_reflector(n)
        # M = V' Lq V = (H Lq H)[1:, 1:] in O(n^2) from the reflection
        L = core.Lq.toarray()
        HL = L - beta * np.outer(u, u @ L)
        M = (HL - beta * np.outer(HL @ u, u))[1:, 1:]
        qa = core.prm.q * core.prm.w
        top = float(np.max(qa)) if qa.size else 1.0
        self.s = float(np.ldexp(1.0, int(np.floor(np.log2(top))))) if top > 0 else 1.0
        self._bd = None
        if (core.Lq != core.LqT).nnz == 0:  # symmetric: T diagonal
            lam, Z = sla.eigh(0.5 * (M + M.T), driver="evd")
            T = np.diag(lam)
            self._bd = _BlockDiagonal(lam / self.s, np.zeros((0, 2, 2)))
        else:
            T, Z = sla.schur(M, output="real")
            form = _block_diagonal_form(T, Z)
            if form is not None:
                T, Z, bd = form
                self._bd = _BlockDiagonal(bd.t1 / self.s, bd.T2 / self.s)
        T = T / self.s
        self._bdt = self._bd.transposed() if self._bd is not None else None
        self.ca2 = core.ca2 / self.s
        self.T = T
        # U = V Z = H [0; Z], again from the reflection
        self.U = np.vstack([np.zeros((1, n - 1)), Z])
        self.U -= beta * np.outer(u, u[1:] @ Z)
        self.Tt_rev = T.T[::-1, ::-1].copy()  # upper quasi-triangular form of T'
        self._Tu_c = np.triu(T)  # the upper triangle, C and Fortran ordered, and the
        self._Tu_f = np.asfortranarray(self._Tu_c)  # 2x2 blocks' subdiagonal (k+1, k)
        k = np.flatnonzero(np.diag(T, -1) != 0.0)
        self._sub = (k, T[k + 1, k].copy())
        self.n1 = n - 1
        self.block_diagonal = self._bd is not None

    state_shape = property(lambda self: (self.n1, self.n1))

    def start(self):
        return np.eye(self.n1)

    def to_full(self, Y):
        return self.U @ Y @ self.U.T

    def from_full(self, S):
        return self.U.T @ S @ self.U

    def _edge_sums(self, P: np.ndarray) -> np.ndarray:
        """Shape `(n,)`: `d_i = sum_{e = (j, i)} c_e a_e^2 / s (S_ii - S_ij - S_ji + S_jj)` for
        `S = P U'`, i.e. `(P_i - P_j) . (U_i - U_j)`, in chunks of edges."""
        c = self.core
        i, j = c.dst, c.src
        if len(i) * _EDGE_GATHER_PER_PRODUCT > self.n1 * self.n1:
            # many edges: one product S = P U' and the four entries per edge from it
            S = P @ self.U.T
            v = S[i, i] - S[i, j] - S[j, i] + S[j, j]
            return np.bincount(i, weights=self.ca2 * v, minlength=c.n)
        v = np.empty(len(i))
        step = max(1, _EDGE_CHUNK_NUMBERS // max(1, self.n1))
        for a in range(0, len(i), step):
            ii, jj = i[a : a + step], j[a : a + step]
            v[a : a + step] = np.einsum("ij,ij->i", P[ii] - P[jj], self.U[ii] - self.U[jj])
        return np.bincount(i, weights=self.ca2 * v, minlength=c.n)

    def _gram(self, d: np.ndarray) -> np.ndarray:
        """`U' diag(d) U` (symmetric: two rank-k updates, the rows with `d > 0` and `d < 0`)."""
        out = None
        for mask, sign in ((d > 0, 1.0), (d < 0, -1.0)):
            if not mask.any():
                continue
            a = self.U[mask] * np.sqrt(np.abs(d[mask]))[:, None]
            if out is None:
                out = blas.dsyrk(sign, a.T, trans=0)
            else:
                out = blas.dsyrk(sign, a.T, beta=1.0, c=out, trans=0, overwrite_c=1)
        if out is None:
            return np.zeros((self.n1, self.n1))
        out = np.triu(out)
        out += np.triu(out, 1).T
        return out

    def _tri_left(self, Y, transpose: bool = False):
        """`T @ Y` (or `T' @ Y`) for the quasi-triangular `T`: a triangular product (BLAS
        `trmm`, half the work of a general one) on the transposed Fortran views, plus the
        subdiagonal entries of the 2x2 blocks."""
        k, sub = self._sub
        if transpose:  # (T' Y)' = Y' T: times the upper triangle
            out = blas.dtrmm(1.0, self._Tu_f, Y.T, side=1, lower=0).T
            out[k] += sub[:, None] * Y[k + 1]
        else:  # (T Y)' = Y' T': times the lower triangle T' (the C-ordered T read as Fortran)
            out = blas.dtrmm(1.0, self._Tu_c.T, Y.T, side=1, lower=1).T
            out[k + 1] += sub[:, None] * Y[k]
        return out

    def _sandwich(self, Y, transpose: bool = False):
        """`T Y T'` (or `T' Y T`)."""
        if self._bd is not None:
            return (self._bdt if transpose else self._bd).sandwich(Y)
        Y = np.asarray(Y, np.float64)
        return self._tri_left(self._tri_left(Y, transpose).T, transpose).T

    def b(self, Y):
        """`B(Y) / s` in these coordinates."""
        d = self._edge_sums(self.U @ Y)
        out = self._gram(d)
        out += self.s * self._sandwich(Y)
        return out

    def solve_a(self, C):
        """The solution `X` of `T X + X T' = C` (`A^{-1}(C)` in these scaled coordinates)."""
        if self._bd is not None:
            return self._bd.solve(C)
        return solve_lyapunov_triangular(self.T, C)

    def apply(self, Y, tau=None):
        """`A^{-1} B (Y)`."""
        return self.solve_a(self.b(Y))

    def adjoint(self, Y, tau=None):
        """`A^{-*} B^* (Y)`: its Perron vector is the left eigenvector of `T_tau_dagger`."""
        c = self.core
        P = self.U @ Y
        Rii = np.einsum("ij,ij->i", P, self.U)[c.dst]
        # sum_e w_e r_e r_e' = U' M U with the sparse M = sum_e w_e (e_i - e_j)(e_i - e_j)':
        # O(|E| N + N^3) instead of O(|E| N^2)
        wgt = self.ca2 * Rii
        i, j = c.dst, c.src
        M = sp.coo_array(
            (np.concatenate([wgt, wgt, -wgt, -wgt]), (np.r_[i, j, i, j], np.r_[i, j, j, i])),
            shape=(c.n, c.n),
        ).tocsr()
        Bv = self.U.T @ (M @ self.U)
        Bv += self.s * self._sandwich(Y, transpose=True)  # T' Y T
        if self._bdt is not None:
            return self._bdt.solve(Bv)  # T' X + X T = Bv
        return solve_lyapunov_triangular(self.Tt_rev, Bv[::-1, ::-1])[::-1, ::-1]

    def shifted(self, Y, tau: float):
        """`(T_tau - I)(Y) / s = -tau A(Y)/s + tau^2 B(Y)/s` in these coordinates.

        Its rightmost eigenvalue `lambda` gives `rho(T_tau) = 1 + s lambda + O(s^2)` without
        forming `1 + s lambda` (which rounds to 1 when `s` is tiny): `rho(T_tau) < 1` near the
        threshold iff `lambda < 0`.
        """
        return -tau * (self.T @ Y + Y @ self.T.T) + (tau * tau) * self.b(Y)

    def memory_bytes(self, copies: int) -> int:
        return 8 * self.n1 * self.n1 * copies
