"""The Perron eigenpair of a host (NumPy) operator by Krylov-Schur, stopping at the first step
whose Ritz residual reaches the tolerance.

The host form of `krylov.py` (whose basis lives on the JAX side): the operators preserve the
PSD cone, so their spectral radius is the eigenvalue of largest real part (Krein-Rutman). An
`m`-step Arnoldi basis (classical Gram-Schmidt with a second pass where the first cancelled) is
checked after every step, so a warm start close to the eigenvector (the previous root-find
step's vector) stops after a few applications; ARPACK always fills its whole basis first. A
cycle that does not converge restarts from the Schur vectors of its `m / 2` Ritz values of
largest real part (the basis is rewritten in place, a block of columns at a time).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .._errors import SolverError
from .fixed_sums import combination_into, fnorm, projections, run_chunks, subtract_combination

#: columns per block of the in-place restart
_RESTART_COLUMNS = 1 << 14


def _ritz(H: np.ndarray, end: int):
    """`(theta, y, vals)`: the Ritz value of largest real part of `H[:end, :end]`, its unit
    (real part of the) vector, and all Ritz values."""
    vals, vecs = np.linalg.eig(H[:end, :end])
    i = int(np.argmax(vals.real))
    y = np.real(vecs[:, i])
    return float(vals[i].real), y / np.linalg.norm(y), vals


def _schur_sorted(Hs: np.ndarray, keep: int):
    """`(T, Z, k)`: a real Schur form `Hs = Z T Z'` with the `k >= 1` leading Schur vectors
    spanning the Ritz values of largest real part (about `keep` of them; a complex pair is
    not split)."""
    vals = np.linalg.eigvals(Hs)
    order = np.sort(vals.real)[::-1]
    cut = order[min(keep, len(order)) - 1] - 1e-9 * max(1.0, float(np.abs(vals).max()))
    try:
        T, Z, k = sla.schur(Hs, output="real", sort=lambda re, im, c=cut: re >= c)
    except np.linalg.LinAlgError:  # a reordering that rounding upset
        k = 0
    if not 1 <= k <= Hs.shape[0]:
        theta, y, _ = _ritz(Hs, Hs.shape[0])
        return np.array([[theta]]), y[:, None], 1
    return T, Z, int(k)


def perron_krylov(
    apply,
    shape,
    v0,
    *,
    tol: float,
    m: int,
    min_basis: int = 2,
    max_restarts: int = 500,
    counter=None,
    monitor=None,
):
    """`(rho, x, applications, ritz_residual)` of `x -> apply(x)` on float64 arrays of
    `shape`: the eigenvalue of largest real part and its unit eigenvector (shape `shape`), by
    Krylov-Schur with an `m`-step basis. The Ritz residual `|h_{j+1,j} y_j| / |theta|` is
    checked after every application from `min_basis` vectors on (a warm start close to the
    eigenvector stops after a few). `counter()` is called after each application, and
    `monitor(residual)` after each Ritz residual (for a progress estimate). Raises
    `SolverError` when `max_restarts` cycles do not reach `tol`."""
    shape = tuple(shape)
    size = int(np.prod(shape))
    m = int(max(3, min(m, size - 1)))
    V = np.empty((m + 1, size))
    x = np.asarray(v0, np.float64).reshape(-1)
    V[0] = x / fnorm(x)
    H = np.zeros((m + 1, m))
    k, apps, est = 0, 0, np.inf
    for _ in range(max_restarts):
        for j in range(k, m):
            w = np.asarray(apply(V[j].reshape(shape)), np.float64).reshape(-1)
            apps += 1
            if counter is not None:
                counter()
            n0 = fnorm(w)
            Vj = V[: j + 1]
            h = projections(Vj, w)
            subtract_combination(w, h, Vj)
            beta = fnorm(w)
            if beta < 0.7071 * n0:  # DGKS: a second pass where the first cancelled much of w
                h2 = projections(Vj, w)
                subtract_combination(w, h2, Vj)
                h += h2
                beta = fnorm(w)
            H[: j + 1, j] = h
            H[j + 1, j] = beta
            invariant = beta <= 1e-14 * max(1.0, float(np.max(np.abs(h))))
            if invariant:
                V[j + 1] = 0.0
            else:
                np.divide(w, beta, out=V[j + 1])
            del w
            if invariant or j + 1 >= min_basis:
                theta, y, _ = _ritz(H, j + 1)
                est = 0.0 if invariant else abs(beta * y[j]) / max(abs(theta), 1e-300)
                if monitor is not None:
                    monitor(est)
                if est <= tol:
                    x = combination_into(y, V[: j + 1], np.empty(size))
                    return theta, (x / fnorm(x)).reshape(shape), apps, est
        # restart: keep the Schur vectors of the m/2 Ritz values of largest real part
        T, Z, keep = _schur_sorted(H[:m, :m], max(1, m // 2))
        if keep > m - 2:  # (rounding put nearly every Ritz value above the cut) plain restart
            theta, y, _ = _ritz(H, m)
            T, Z, keep = np.array([[theta]]), y[:, None], 1
        Q = Z[:, :keep].T  # (keep, m)

        def rewrite(a, b, Q=Q, keep=keep):  # columns a:b; each sum runs over the m rows only
            V[:keep, a:b] = np.einsum("ij,jk->ik", Q, V[:m, a:b])

        run_chunks(rewrite, size, _RESTART_COLUMNS)
        V[keep] = V[m]
        Hn = np.zeros((m + 1, m))
        Hn[:keep, :keep] = T[:keep, :keep]
        Hn[keep, :keep] = H[m, m - 1] * Z[m - 1, :keep]
        H, k = Hn, keep
    raise SolverError(
        f"the Krylov-Schur eigen-solve did not converge in {max_restarts} restarts of {m} steps "
        f"({apps} operator applications; Ritz residual {est:.3g}, tolerance {tol:.3g}): "
        "loosen radius_tol or use method='brent'"
    )
