"""The Markov threshold of a small mode space as a quadratic eigenvalue problem.

On the state `Q = (Q_s)` over the `M = 2^|E|` edge modes, `T_tau(Q)_t = sum_s Pi[s, t] J W_s Q_s
W_s' J` with `W_s = I - tau L_s`. In the coordinates `Y_s = V' Q_s V` (`V` an orthonormal basis
of `1-perp`; `J W_s J = J W_s` because `W_s 1 = 1`) the mode blocks are `W~_s (x) W~_s` with
`W~_s = V' W_s V = I - tau L~_s`, so

    T_tau = T0 + tau T1 + tau^2 T2,   T0 = Pi' (x) I,
    T1 = -(Pi' (x) I) diag(L~_s (x) I + I (x) L~_s),   T2 = (Pi' (x) I) diag(L~_s (x) L~_s).

`T_tau` preserves a cone, so its spectral radius is an eigenvalue (Krein-Rutman): wherever
`rho(T_tau) = 1`, 1 is an eigenvalue, and `tilde_tau_dagger`, the first `tau > 0` with
`rho = 1`, is the smallest positive real root of `det((T0 - I) + tau T1 + tau^2 T2) = 0` once
the `(N - 1)^2` roots at `tau = 0` (the eigenvalue 1 of `T0`, one per direction of `1-perp`
squared) are set aside. The roots come from one dense QZ of the companion pencil, no root find
on `rho`: where an edge's recovery probability is tiny, `rho(T_tau)` is the larger of two
eigenvalues, one of the modes with the rare edges off, within `O(q)` of 1 on both sides of the
threshold, and one that crosses 1 there with a slope of order 1 from modes of small stationary
weight; the sign of `rho - 1` below the threshold is then near rounding, and an iterative
eigen-solve started from the stationary law can miss the crossing eigenvalue altogether.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .basis import orthonormal_complement_of_ones
from .eigensolve import eigenvalue_rounding

#: The reduced state size (`2^|E| (N - 1)^2` numbers) up to which the quadratic eigenproblem
#: is solved (one dense QZ of twice this size).
QEP_MAX_STATE = 640
#: The `(N - 1)^2` roots nearest 0 are the ones at 0 only if they are this much smaller than
#: the next root: where an edge probability is far below float64's resolution of the pencil,
#: the roots at 0 spread out (their condition grows like `1 / q`) and the rest is not trusted.
ZERO_SEPARATION = 1e-3
#: A root is real where its imaginary part is below this fraction of its modulus.
REAL_RTOL = 1e-7


def qep_state_size(n: int, num_edges: int) -> int:
    """Numbers of the reduced state: `2^|E| (N - 1)^2`."""
    return (1 << num_edges) * (n - 1) ** 2


def quadratic_eigvals(T0: np.ndarray, T1: np.ndarray, T2: np.ndarray) -> np.ndarray:
    """The finite `tau` with `det((T0 - I) + tau T1 + tau^2 T2) = 0` (one dense QZ of the
    companion pencil, `z = (y, tau y)`; a singular `T2` gives infinite ones, dropped)."""
    d = T0.shape[0]
    eye, zero = np.eye(d), np.zeros((d, d))
    A = np.block([[zero, eye], [eye - T0, -T1]])
    B = np.block([[eye, zero], [zero, T2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        w = sla.eigvals(A, B, overwrite_a=True, check_finite=False)
    return w[np.isfinite(w)]


class MarkovQEP:
    """The matrices `T0, T1, T2` of a `MarkovCore` in reduced coordinates, and the roots."""

    def __init__(self, core):
        self.core = core
        V = orthonormal_complement_of_ones(core.n)
        L = np.eye(core.n)[None] - core.mode_w(1.0)  # (M, n, n): the mode Laplacians
        self.Lr = np.einsum("ai,mab,bj->mij", V, L, V)  # (M, n - 1, n - 1)
        self.Pi = core.pi_matrix()
        self.m = core.n - 1
        self.d = core.num_modes * self.m * self.m

    def _assemble(self, blocks: np.ndarray) -> np.ndarray:
        """`(Pi' (x) I) diag(blocks)` as a `(d, d)` matrix; `blocks` shape `(M, m^2, m^2)`."""
        K = np.einsum("st,sab->tasb", self.Pi, blocks)
        return K.reshape(self.d, self.d)

    def coefficients(self):
        """`(T0, T1, T2)`, each `(d, d)`."""
        m, Lr = self.m, self.Lr
        eye = np.eye(m)
        one = np.broadcast_to(np.eye(m * m), (len(Lr), m * m, m * m))
        lin = np.stack([np.kron(L, eye) + np.kron(eye, L) for L in Lr])
        quad = np.stack([np.kron(L, L) for L in Lr])
        return self._assemble(one), -self._assemble(lin), self._assemble(quad)

    def matrix(self, tau: float) -> np.ndarray:
        """`T_tau` in reduced coordinates (its spectrum is `T_tau`'s less zeros)."""
        m = self.m
        W = np.eye(m)[None] - tau * self.Lr
        return self._assemble(np.stack([np.kron(w, w) for w in W]))

    def rho(self, tau: float) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.matrix(tau)))))

    def rho_rounding(self, tau: float) -> float:
        """The rounding error of the dense `rho(T_tau)` (`eigenvalue_rounding` of its
        eigenvalue, with left vectors): near a crossing of two eigenvalues it is far more
        than a few units of rounding."""
        K = self.matrix(tau)
        w, vl, vr = sla.eig(K, left=True, right=True)
        k = int(np.argmax(np.abs(w)))
        return eigenvalue_rounding(K, vr[:, k], vl[:, k], float(np.abs(w[k])))

    def roots(self):
        """`(roots, separated)`: the positive real roots of the quadratic eigenproblem other
        than the `(N - 1)^2` at 0, ascending; `separated` says whether the roots at 0 were
        told apart from the rest (`ZERO_SEPARATION`)."""
        w = quadratic_eigvals(*self.coefficients())
        m0 = self.m * self.m
        if w.size <= m0:
            return np.zeros(0), False
        w = w[np.argsort(np.abs(w))]
        zeros, rest = np.abs(w[:m0]), w[m0:]
        separated = bool(zeros.max() <= ZERO_SEPARATION * abs(rest[0]))
        real = rest[(np.abs(rest.imag) <= REAL_RTOL * np.abs(rest)) & (rest.real > 0.0)]
        return np.sort(real.real), separated
