"""`rho(T_t)` at the two ends of a geneig bracket, evaluated on the forward operator.

geneig finds `tau_dagger = 1 / rho(A^{-1} B)` together with the right Perron vector `V` of
`T_tau_dagger` (the eigenvectors of `A Y = tau B Y` and of `T_tau Y = Y` are the same). At
`t = tau_dagger (1 -+ delta)` the Perron vector of `T_t` differs from `V` only to first order
in `delta`, so an Arnoldi solve of the sparse forward operator (`O(|E| N + N^2)` an application
against `O(N^3)` for `A^{-1} B`) started from `V` converges in a few steps wherever `T_t` has a
spectral gap (a well-connected graph). Where it has almost none (a long cycle: eigenvalues
`1 - O(1/N^2)`) it would need thousands; the attempt is therefore capped
(`FORWARD_MAX_RESTARTS` restarts of a `FORWARD_NCV`-vector basis, a fixed number of
applications) and the caller falls back to the first-order values from the left Perron vector.
"""

from __future__ import annotations

import numpy as np

from .._errors import SolverError
from .eigensolve import solve_radius

#: the Arnoldi basis of a bracket-end solve (started from the Perron vector at the threshold)
FORWARD_NCV = 8
#: ARPACK restarts at most per bracket end before giving up on the forward evaluation
FORWARD_MAX_RESTARTS = 3
#: an evaluated `rho` resolves its side of 1 only if `|rho - 1|` exceeds this many residuals
#: (the eigenvalue error is of the order of the residual times the eigenvalue's condition)
RESOLVE_RESIDUALS = 100.0
#: ... and this absolute margin (float64 rounding of an eigenvalue near 1)
RESOLVE_ABS = 1e-13


def forward_bracket_rho(core, lo: float, hi: float, V: np.ndarray, radius_tol: float, wrap=None):
    """`(rho(T_lo), rho(T_hi), applications)` by warm-started Arnoldi on `core.apply`.

    `V`: the right Perron vector at the threshold (shape `core.state_shape`); `wrap(f)`: an
    optional wrapper of each application (progress). Returns `(nan, nan, applications)` when a
    solve does not reach `radius_tol` within the cap, or the two values do not resolve the
    bracket (`rho(lo) < 1 <= rho(hi)`, each farther from 1 than its error); `applications`
    counts the applications spent either way.
    """
    count = [0]
    vals = []
    v0 = V
    for t in (lo, hi):

        def apply(x, t=t):
            count[0] += 1
            return core.apply(x, t)

        fn = wrap(apply) if wrap is not None else apply
        try:
            r = solve_radius(
                fn,
                core.state_shape,
                core.start(),
                method="arnoldi",
                tol=radius_tol,
                maxiter=FORWARD_MAX_RESTARTS,
                v0=v0,
                want_vector=True,
                ncv=FORWARD_NCV,
            )
        except SolverError:  # nothing converged within the cap
            return float("nan"), float("nan"), count[0]
        margin = max(RESOLVE_RESIDUALS * r.residual * abs(r.rho), RESOLVE_ABS)
        if not (r.residual <= 10.0 * radius_tol and abs(r.rho - 1.0) > margin):
            return float("nan"), float("nan"), count[0]
        vals.append(float(r.rho))
        v0 = r.vector  # the other end's vector is closer still
    if not (vals[0] < 1.0 <= vals[1]):
        return float("nan"), float("nan"), count[0]
    return vals[0], vals[1], count[0]
