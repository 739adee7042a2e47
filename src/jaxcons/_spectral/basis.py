"""An orthonormal basis of the complement of the ones vector (the consensus direction), from
one Householder reflection: shared by the host operator cores and the compiled operator."""

from __future__ import annotations

import numpy as np


def _ones_reflector(n: int):
    """`(u, beta)` of the Householder reflection `H = I - beta u u'` with `H e_0 = 1/sqrt(n)`."""
    u = np.full(n, 1.0 / np.sqrt(n))
    u[0] -= 1.0
    return u, 2.0 / (u @ u)


def orthonormal_complement_of_ones(n: int) -> np.ndarray:
    """Shape `(n, n-1)`: an orthonormal basis of `1-perp` (a Householder reflection)."""
    u, beta = _ones_reflector(n)
    H = np.eye(n) - beta * np.outer(u, u)
    return H[:, 1:]
