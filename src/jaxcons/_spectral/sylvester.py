"""Triangular Sylvester and Lyapunov solvers and block-diagonal real Schur forms.

The i.i.d. threshold's generalized-eigenvalue form (`geneig.py`) solves `T X + X T' = C` with
`T` the real Schur form of the projected expected Laplacian once per application.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def _split(A: np.ndarray, m: int) -> int:
    k = m // 2
    if 0 < k < m and A[k, k - 1] != 0.0:  # do not split a 2x2 block of the real Schur form
        k += 1
    return k


def _sylvester_inplace(A: np.ndarray, B: np.ndarray, X: np.ndarray, block: int) -> None:
    """Overwrite `X` (a view) with the solution `Y` of `A Y + Y B' = X`."""
    m, n = X.shape
    if m <= block and n <= block:
        Y, scale, info = lapack.dtrsyl(A, B, X, trana="N", tranb="T", isgn=1)
        if info < 0:
            raise FloatingPointError(f"dtrsyl failed (info={info})")
        X[...] = Y / scale if scale != 1.0 else Y
        return
    if m >= n:
        k = _split(A, m)
        _sylvester_inplace(A[k:, k:], B, X[k:], block)
        A12 = A[:k, k:]
        if A12.any():  # zero for a block-diagonal A: no product
            X[:k] -= A12 @ X[k:]
        _sylvester_inplace(A[:k, :k], B, X[:k], block)
    else:
        k = _split(B, n)
        _sylvester_inplace(A, B[k:, k:], X[:, k:], block)
        B12 = B[:k, k:]
        if B12.any():
            X[:, :k] -= X[:, k:] @ B12.T
        _sylvester_inplace(A, B[:k, :k], X[:, :k], block)


def _lyapunov_inplace(T: np.ndarray, X: np.ndarray, block: int) -> None:
    """Overwrite the symmetric `X` (a view, both triangles) with the symmetric solution of
    `T Y + Y T' = X`: the recursion on the lower-right block, the off-diagonal block (a
    Sylvester solve) and the upper-left block halves the work of the general solver."""
    n = X.shape[0]
    if n <= block:
        _sylvester_inplace(T, T, X, block)
        X[...] = 0.5 * (X + X.T)  # symmetric to rounding: exactly
        return
    k = _split(T, n)
    T12 = T[:k, k:]
    _lyapunov_inplace(T[k:, k:], X[k:, k:], block)
    X12 = X[:k, k:]
    if T12.any():
        X12 -= T12 @ X[k:, k:]
    _sylvester_inplace(T[:k, :k], T[k:, k:], X12, block)
    if T12.any():
        W = T12 @ X12.T
        X[:k, :k] -= W + W.T
    _lyapunov_inplace(T[:k, :k], X[:k, :k], block)
    X[k:, :k] = X12.T


def solve_lyapunov_triangular(T: np.ndarray, C: np.ndarray, block: int = 64) -> np.ndarray:
    """Solve `T X + X T' = C` for upper quasi-triangular `T` and symmetric `C` (its symmetric
    part is used); the solution is symmetric. About half the work of
    `solve_sylvester_triangular(T, T, C)`."""
    X = 0.5 * (np.asarray(C, np.float64) + np.asarray(C, np.float64).T)
    _lyapunov_inplace(np.asarray(T, np.float64), X, int(block))
    return X


def solve_sylvester_triangular(A: np.ndarray, B: np.ndarray, C: np.ndarray, block: int = 64):
    """Solve `A X + X B' = C` for upper quasi-triangular `A` (m, m) and `B` (n, n).

    Recursive blocking (Jonsson–Kågström), solved in place in one output array: the updates
    are matrix products (BLAS 3), skipped where the off-diagonal block is zero, the leaves
    LAPACK `dtrsyl`.
    """
    X = np.array(C, dtype=np.float64, copy=True)
    _sylvester_inplace(np.asarray(A, np.float64), np.asarray(B, np.float64), X, int(block))
    return X


def _diagonal_blocks(T: np.ndarray) -> np.ndarray:
    """Shape `(n,)`: for each index of a quasi-triangular `T`, the size (1 or 2) of its
    diagonal block (a 2x2 block where the subdiagonal entry is nonzero)."""
    n = T.shape[0]
    sub = np.diag(T, -1) != 0.0
    size = np.ones(n, np.int64)
    k = 0
    while k < n:
        if k + 1 < n and sub[k]:
            size[k] = size[k + 1] = 2
            k += 2
        else:
            k += 1
    return size


#: A real Schur form whose part off its diagonal blocks is below this times `n eps ||T||_F`
#: is block diagonal to within the backward error of the factorisation itself (the matrix is
#: normal: a directed cycle, any symmetric `Lq`); it is then solved block by block.
BLOCK_DIAGONAL_RTOL = 8.0


class _BlockDiagonal:
    """Products with and Lyapunov solves `T X + X T' = C` for a block-diagonal `T` ordered
    with its `n1` 1x1 blocks `t1` first, then its `nb` 2x2 blocks `T2` (shape `(nb, 2, 2)`).

    Every pair of blocks is an independent system of at most 4 unknowns; their inverses are
    formed once, so a solve is `O(n^2)`.
    """

    def __init__(self, t1: np.ndarray, T2: np.ndarray):
        self.t1, self.T2 = t1, T2
        self.n1, self.nb = len(t1), len(T2)
        I2 = np.eye(2)
        self.W11 = 1.0 / (t1[:, None] + t1[None, :])
        # row block i (1x1), column block J: y (t_i I + T_J') = c
        self.G12 = np.linalg.inv(t1[:, None, None, None] * I2 + T2.transpose(0, 2, 1)[None])
        # row block I, column block j (1x1): (T_I + t_j I) y = c
        self.G21 = np.linalg.inv(T2[:, None] + t1[None, :, None, None] * I2)
        # 2x2 by 2x2: kron(T_I, I) + kron(I, T_J) on the row-major vec of the block
        K = np.einsum("iac,bd->iabcd", T2, I2)[:, None] + np.einsum("ac,jbd->jabcd", I2, T2)[None]
        self.G22 = np.linalg.inv(K.reshape(self.nb, self.nb, 4, 4))

    def left(self, Y: np.ndarray) -> np.ndarray:
        """`T @ Y`."""
        out = np.empty_like(Y)
        n1 = self.n1
        out[:n1] = self.t1[:, None] * Y[:n1]
        if self.nb:
            Y2 = Y[n1:].reshape(self.nb, 2, -1)
            out[n1:] = np.einsum("kab,kbj->kaj", self.T2, Y2).reshape(2 * self.nb, -1)
        return out

    def sandwich(self, Y: np.ndarray) -> np.ndarray:
        """`T Y T'`."""
        return self.left(self.left(Y).T).T

    def solve(self, C: np.ndarray) -> np.ndarray:
        n1, nb = self.n1, self.nb
        X = np.empty_like(C)
        X[:n1, :n1] = C[:n1, :n1] * self.W11
        if nb:
            c12 = C[:n1, n1:].reshape(n1, nb, 2)
            X[:n1, n1:] = np.einsum("ijb,ijba->ija", c12, self.G12).reshape(n1, 2 * nb)
            c21 = C[n1:, :n1].reshape(nb, 2, n1).transpose(0, 2, 1)
            x21 = np.einsum("ijab,ijb->ija", self.G21, c21)
            X[n1:, :n1] = x21.transpose(0, 2, 1).reshape(2 * nb, n1)
            c22 = C[n1:, n1:].reshape(nb, 2, nb, 2).transpose(0, 2, 1, 3).reshape(nb, nb, 4)
            x22 = np.einsum("ijab,ijb->ija", self.G22, c22).reshape(nb, nb, 2, 2)
            X[n1:, n1:] = x22.transpose(0, 2, 1, 3).reshape(2 * nb, 2 * nb)
        return X

    def transposed(self) -> _BlockDiagonal:
        """The same for `T'`: every small system is transposed, so are the inverses (views)."""
        out = object.__new__(_BlockDiagonal)
        out.t1, out.T2 = self.t1, self.T2.transpose(0, 2, 1)
        out.n1, out.nb, out.W11 = self.n1, self.nb, self.W11
        out.G12 = self.G12.transpose(0, 1, 3, 2)
        out.G21 = self.G21.transpose(0, 1, 3, 2)
        out.G22 = self.G22.transpose(0, 1, 3, 2)
        return out


def _block_diagonal_form(T: np.ndarray, Z: np.ndarray):
    """`(T, Z, blocks)` reordered (1x1 blocks first) with `T` exactly block diagonal, where
    the real Schur form `T` is block diagonal to within rounding; else `None`."""
    n = T.shape[0]
    size = _diagonal_blocks(T)
    first = np.flatnonzero(size == 2)[::2]  # the first index of each 2x2 block
    big = float(np.max(np.abs(T))) if T.size else 0.0
    if not big > 0.0:
        return None
    off = np.triu(T, 1) / big  # scaled: entries near the underflow threshold do not square to 0
    off[first, first + 1] = 0.0  # inside the 2x2 blocks
    if not np.linalg.norm(off) <= BLOCK_DIAGONAL_RTOL * n * np.finfo(float).eps * np.linalg.norm(
        T / big
    ):
        return None
    ones = np.flatnonzero(size == 1)
    order = np.concatenate([ones, np.stack([first, first + 1], -1).reshape(-1)]).astype(np.int64)
    t1 = T[ones, ones].copy()
    T2 = (
        np.stack(
            [
                np.stack([T[first, first], T[first, first + 1]], -1),
                np.stack([T[first + 1, first], T[first + 1, first + 1]], -1),
            ],
            -2,
        )
        if len(first)
        else np.zeros((0, 2, 2))
    )
    Tb = np.zeros_like(T)
    n1 = len(ones)
    Tb[np.arange(n1), np.arange(n1)] = t1
    for a in range(2):
        for b in range(2):
            Tb[n1 + a + 2 * np.arange(len(first)), n1 + b + 2 * np.arange(len(first))] = T2[:, a, b]
    return Tb, Z[:, order], _BlockDiagonal(t1, T2)
