"""Eigen-solvers for the spectral radius of a linear operator given by its action: dense,
power iteration and Arnoldi (`solve_radius`), with the result's provenance (`SpectralRadius`).

Model-agnostic: it sees only `apply(x)` and a state shape, so the operator cores
(`operators`) and the analysis (`radius`, `threshold`) can both use it.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import numpy as np
import scipy.linalg as sla

from .._errors import InputError, SolverError
from .._results import AbstractResult
from .fixed_sums import fnorm

#: The eigen-solver methods of `solve_radius`.
METHODS = ("auto", "dense", "power", "arnoldi")
#: State size (numbers) up to which `method="auto"` solves densely (the i.i.d. core's).
DENSE_MAX = 256
ARNOLDI_NCV = 20
#: Under `method="auto"`, an iterative solve that does not converge on a state of at most this
#: many numbers is done densely instead.
DENSE_FALLBACK_MAX = 1024
# working copies of the state that a solve may hold (Arnoldi basis + temporaries)
SOLVER_COPIES = ARNOLDI_NCV + 8

#: The rounding of a dense `rho(T_tau)`, in units of float64's epsilon (times the eigenvalue's
#: condition number and the matrix's norm): forming `T_tau` from its `2^|E|` or `|E|` terms
#: rounds each entry, and the eigen-solve's backward error adds to it, so a margin of a few
#: units would let the sign of `rho - 1` be noise where that difference is of the order of a
#: tiny edge probability.
DENSE_ULPS = 64.0


class SpectralRadius(AbstractResult):
    """A spectral radius with its provenance.

    **Attributes:**

    - `rho`: the spectral radius (float).
    - `method`: `"dense"`, `"power"`, `"arnoldi"` or `"power+arnoldi"`.
    - `iterations`: operator applications (dense: 0).
    - `residual`: `||T v - rho v|| / (rho ||v||)` for the returned eigenvector `v`.
    - `converged`: whether `residual <= tol` (dense: always).
    - `vector`: the (right) Perron eigenvector, shape of the state, unit Frobenius norm with
      positive trace; `None` unless asked for.
    - `rounding`: an estimate of the absolute error of `rho` from floating point. Dense:
      `DENSE_ULPS` units of float64's epsilon times the Perron eigenvalue's condition number
      (from its left and right eigenvectors) and the matrix's 2-norm: large where eigenvalues
      near `rho` nearly coincide (an edge probability or weight close to 0), so that `rho - 1`
      can be wrong in its leading digits while the residual is tiny. Power / Arnoldi:
      `rho` times the larger of 10 residuals and `DENSE_ULPS` epsilons, which bounds the error
      only for a well-conditioned eigenvalue (a badly conditioned or defective one, as on a
      directed path of identical edges, is off by far more: only the dense solve measures
      that). NaN where not computed (inside the threshold solvers).
    """

    rho: float
    method: str = eqx.field(static=True)
    iterations: int
    residual: float
    converged: bool
    vector: np.ndarray | None = None
    rounding: float = float("nan")


def _normalise(v: np.ndarray, shape) -> np.ndarray:
    v = np.real(np.asarray(v)).reshape(shape)
    nrm = fnorm(v)
    if nrm == 0.0 or not np.isfinite(nrm):
        return v
    v = v / nrm
    tr = np.trace(v, axis1=-2, axis2=-1).sum()
    return -v if tr < 0 else v


def _residual(apply, v, rho) -> float:
    r = apply(v) - rho * v
    return float(np.linalg.norm(r) / max(abs(rho) * np.linalg.norm(v), 1e-300))


def eigenvalue_rounding(
    K: np.ndarray, x: np.ndarray, y: np.ndarray, rho: float | None = None
) -> float:
    """The rounding error of an eigenvalue of the dense matrix `K` with right and left
    eigenvectors `x`, `y`: `DENSE_ULPS` epsilons times `max(1, kappa ||K||_2)`, with the
    eigenvalue's condition number `kappa = ||x|| ||y|| / |y^H x|` (first-order perturbation
    theory: a perturbation `E` of `K` moves the eigenvalue by at most `kappa ||E||`).

    With `rho` (the computed spectral radius, the modulus of that eigenvalue), at least the
    largest change of the spectral radius under `PERTURBATIONS` fixed pseudo-random
    perturbations of `K` of relative size `DENSE_ULPS` epsilons: at a cluster of eigenvalues
    that (nearly) coincide with non-normal coupling (several blocks of a reducible operator
    crossing 1 at the same step size, a nearly defective eigenvalue) the eigenvalue moves like
    a root of the perturbation's size, far more than the first-order bound says where the
    computed vectors happen to be far from parallel. The perturbations are the same on every
    call (a fixed seed): the estimate is a function of `K` alone."""
    den = abs(np.vdot(y, x))
    kappa = np.linalg.norm(x) * np.linalg.norm(y) / den if den > 0 else np.inf
    eps = float(np.finfo(np.float64).eps)
    first = float(DENSE_ULPS * eps * max(1.0, kappa * np.linalg.norm(K, 2)))
    if rho is None or not np.isfinite(first):
        return first
    return max(first, perturbed_spread(K, rho))


#: `eigenvalue_rounding`: the number of random perturbations of the matrix tried.
PERTURBATIONS = 2


def perturbed_spread(K: np.ndarray, rho: float) -> float:
    """The largest `|rho(K + E) - rho|` over `PERTURBATIONS` fixed pseudo-random `E` with
    `||E||_F = DENSE_ULPS eps ||K||_F` (see `eigenvalue_rounding`)."""
    gen = np.random.default_rng(0x5EED)
    scale = DENSE_ULPS * float(np.finfo(np.float64).eps) * float(np.linalg.norm(K))
    spread = 0.0
    for _ in range(PERTURBATIONS):
        E = gen.standard_normal(K.shape)
        E *= scale / float(np.linalg.norm(E))
        w = sla.eigvals(K + E, check_finite=False)
        spread = max(spread, abs(float(np.abs(w).max()) - rho))
    return spread


def _perron_index(w: np.ndarray) -> int:
    mod = np.abs(w)
    rho = float(mod.max())
    cand = np.flatnonzero(mod >= rho * (1 - 1e-9) - 1e-300)
    return int(cand[np.argmax(w[cand].real)])


def _dense(dense_fn, shape, apply, want_rounding=False):
    K = dense_fn()
    if want_rounding:
        w, vl, vr = sla.eig(K, left=True, right=True)
    else:
        w, vr = sla.eig(K)
    k = _perron_index(w)
    rho = float(np.abs(w).max())
    v = _normalise(vr[:, k], shape)
    rounding = eigenvalue_rounding(K, vr[:, k], vl[:, k], rho) if want_rounding else float("nan")
    return rho, v, 0, _residual(apply, v, rho), rounding


def _power(apply, x0, tol, maxiter):
    x = np.asarray(x0, np.float64)
    x = x / np.linalg.norm(x)
    lam, res = np.nan, np.inf
    for it in range(1, maxiter + 1):
        y = apply(x)
        lam = float(np.vdot(x, y))
        ny = np.linalg.norm(y)
        if ny == 0.0:
            return 0.0, x, it, 0.0
        res = float(np.linalg.norm(y - lam * x) / max(abs(lam), 1e-300))
        x = y / ny
        if res <= tol:
            break
    return abs(lam), x, it, res


def _arnoldi(apply, shape, x0, tol, maxiter, ncv=ARNOLDI_NCV):
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

    size = int(np.prod(shape))
    count = [0]

    def mv(v):
        count[0] += 1
        return apply(v.reshape(shape)).ravel()

    op = LinearOperator((size, size), matvec=mv, dtype=np.float64)
    v0 = np.asarray(x0, np.float64).ravel()
    ncv = min(ncv, size - 1)
    k = 1
    while True:
        try:
            with warnings.catch_warnings():
                # a state of a few numbers: ARPACK falls back to a dense solve itself and says so
                warnings.filterwarnings("ignore", message="k >= N - 1", category=RuntimeWarning)
                vals, vecs = eigs(
                    op, k=k, which="LM", v0=v0, tol=tol, maxiter=maxiter, ncv=max(ncv, 2 * k + 1)
                )
        except ArpackNoConvergence as exc:
            vals, vecs = exc.eigenvalues, exc.eigenvectors
            if len(vals) == 0:
                raise SolverError(
                    f"the Arnoldi eigen-solve (ARPACK) did not converge in maxiter={maxiter} "
                    f"restarts ({count[0]} operator applications) on a state of {size} numbers: "
                    "raise maxiter, loosen tol, or use another method (method='dense' for small "
                    "problems, 'power')"
                ) from None
        mod = np.abs(vals)
        rho = float(mod.max())
        cand = np.flatnonzero(mod >= rho * (1 - 1e-8))
        idx = cand[np.argmax(vals[cand].real)]
        if abs(vals[idx].imag) <= 1e-8 * rho or k >= 3 or size <= 8:
            break
        k = 3  # the largest-modulus Ritz value was complex: look at a few more
    v = _normalise(vecs[:, idx], shape)
    return rho, v, count[0], _residual(apply, v, rho)


def solve_radius(
    apply,
    shape,
    start,
    *,
    method: str = "auto",
    tol: float = 1e-12,
    maxiter: int | None = None,
    dense_fn=None,
    dense_max: int = DENSE_MAX,
    power_maxiter: int = 30,
    v0=None,
    want_vector: bool = False,
    ncv: int = ARNOLDI_NCV,
    want_rounding: bool = False,
) -> SpectralRadius:
    """Spectral radius of a PSD-preserving linear map `apply` on arrays of shape `shape`.

    `start` is a PSD start (used when `v0`, a warm start, is not given); `ncv` is the Arnoldi
    basis size (a warm start close to the eigenvector needs fewer); `want_rounding` fills in
    `SpectralRadius.rounding` (a dense solve then also computes left eigenvectors).
    """
    if method not in METHODS + ("power+arnoldi",):  # the last: what auto runs above dense_max
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    size = int(np.prod(shape))
    x0 = start if v0 is None else v0
    if method == "auto":
        method = "dense" if (dense_fn is not None and size <= dense_max) else "power+arnoldi"
        if method != "dense" and dense_fn is not None and size <= DENSE_FALLBACK_MAX:
            # an iterative solve that does not converge (a defective Perron eigenvalue: a
            # Jordan block, where the residual stalls at about eps^(1/m)) is solved densely
            try:
                r = solve_radius(
                    apply, shape, start, method="power+arnoldi", tol=tol, maxiter=maxiter,
                    dense_fn=dense_fn, dense_max=dense_max, power_maxiter=power_maxiter, v0=v0,
                    want_vector=want_vector, ncv=ncv, want_rounding=want_rounding,
                )  # fmt: skip
            except SolverError:
                r = None
            if r is not None and r.converged:
                return r
            method = "dense"

    if method == "dense":
        if dense_fn is None:
            raise InputError("method='dense' is not available for this operator")
        rho, v, it, res, rounding = _dense(dense_fn, shape, apply, want_rounding)
        conv = True
    elif method == "power":
        rho, v, it, res = _power(apply, x0, tol, maxiter or 100_000)
        v = _normalise(v, shape)
        res = _residual(apply, v, rho) if it else res
        conv = res <= tol * 10
    elif method == "arnoldi":
        rho, v, it, res = _arnoldi(apply, shape, x0, tol, maxiter or 10 * size, ncv)
        conv = res <= max(tol * 1e3, 1e-9)
    else:  # power+arnoldi
        rho, v, it, res = _power(apply, x0, tol, power_maxiter)
        if res <= tol:
            method, conv = "power", True
            v = _normalise(v, shape)
        else:
            rho, v, it2, res = _arnoldi(apply, shape, v, tol, maxiter or 10 * size)
            it += it2
            conv = res <= max(tol * 1e3, 1e-9)
    if method != "dense":
        # the eigenvalue of a non-symmetric operator can be off by a few residuals where it is
        # well-conditioned (no condition number is computed here)
        eps = float(np.finfo(np.float64).eps)
        rounding = float(abs(rho) * max(10.0 * res, DENSE_ULPS * eps)) if want_rounding else np.nan
    return SpectralRadius(
        float(rho), method, int(it), float(res), bool(conv), v if want_vector else None, rounding
    )


def not_converged_error(r: SpectralRadius, what: str, tol: float) -> SolverError:
    others = [m for m in ("dense", "arnoldi", "power") if m not in r.method.split("+")]
    return SolverError(
        f"{what}: the {r.method} eigen-solve did not converge (relative residual "
        f"{r.residual:.3g} after {r.iterations} operator applications, tolerance {tol:.3g}); "
        f"loosen the tolerance, or choose another eigen-solver ({' or '.join(others)}; dense "
        "for states of up to a few thousand numbers)"
    )
