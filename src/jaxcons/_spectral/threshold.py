"""The mean-square thresholds `tau_dagger` (i.i.d., Theorem 2) and `tilde_tau_dagger` (Markov,
Theorem 3): roots of `rho(T_tau) = 1`, and their derivatives by implicit differentiation.

Methods:

- `"geneig"` (i.i.d. only): `tau_dagger = 1 / rho(A^{-1} B)`, with one real Schur
  factorisation of `V' Lq V` reused for every Lyapunov solve (Bartels–Stewart, blocked) and
  Arnoldi on `A^{-1} B`. No bisection; `O(N^3)` an application.
- `"newton"`: a safeguarded root find on `rho(T_tau) = 1` with the slope from the left/right
  Perron vectors. Markov: on the compiled operator. i.i.d.: on the sparse forward operator
  (`iid_forward.IIDForward`, `O(N |E| + N^2)` an application), where `T_tau` is quadratic in
  `tau`: the steps are roots of the two-sided model `<U, T_t V> / <U, V>` from the Perron pair
  at the first point, corrected by the value at the last one.
- `"circulant"` (i.i.d. only, a circulant network: each edge offset `i - d -> i` present at
  every node with one `q` and one weight, e.g. a directed cycle): the Fourier reduction of
  `circulant.py`, `rho(T_tau)` from a diagonal-plus-rank-one map on the `N - 1` Fourier
  modes and `tau_dagger` from a scalar secular equation, `O(N D)` an evaluation for `D`
  offsets, no operator application (a directed cycle: `N / (N - 1 + q)`).
- `"auto"`: newton for Markov; for i.i.d., circulant on a circulant network, else newton from
  `FORWARD_MIN_N` nodes on graphs whose hop radius is at most `FORWARD_MAX_HOPS` (the forward
  eigen-solves need a spectral gap, which long cycles and lattices lack), geneig otherwise: a
  function of the model's graph and parameters only.
- `"brent"`: a smooth, safeguarded root finder (secant / inverse quadratic interpolation with
  bisection fallback, `scipy.optimize.brentq`) on `rho(tau) - 1` of the host operator, each
  `rho` warm-started from the previous eigenvector.
- `"bisect"`: plain bisection on `rho(tau) - 1`.

Bracket: `rho(0) = 1` is degenerate, so the search starts at `0.5 / max_i indeg_i` (where every
`W(k)` is row stochastic, Lemma 1) and halves until `rho < 1`, then doubles until `rho >= 1`.
A scan over `(0, 2 tau*]` then checks that `rho - 1` changes sign once (for the i.i.d. model
the stable set is provably an interval `(0, tau_dagger)`: the LMI is convex in `tau` and holds at
`tau = 0`; for the Markov model this is checked, not assumed). Mean-square consensus holds iff
`tau < tau_dagger` (at `tau_dagger` itself `rho = 1`; see docs/theory/mean-square.md).

Solver outcomes are explicit: an eigen-solve or root find that does not converge, and a geneig
threshold whose verification fails, raise `jaxcons.SolverError`; no unverified number is returned.

Float policy: the solvers run on the host in NumPy/SciPy float64 whatever `jax_enable_x64`
says (model parameters are read as float64; a model built with x64 off carries float32-rounded
parameters). `tau_dagger_value`, the differentiable JAX entry point, needs float64 enabled
(globally or with `with jax.enable_x64(True):`) and raises `Float64RequiredError` otherwise.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .._errors import InputError, ModelError, SolverError
from .._graph import Graph, require_spanning_tree
from .._network import IIDModel, MarkovModel
from .._results import AbstractResult
from .._validate import concrete
from . import radius as _radius
from .components import (
    BLOCK_STATE_MAX,
    MARKOV_NODE_MAX_IN,
    block_state,
    downstream_components,
    grounded_block,
    grounded_block_threshold_gradient,
    grounded_split,
    markov_node_block,
    markov_node_rho,
    markov_node_threshold,
    markov_node_threshold_gradient,
    markov_nodes_fit,
    node_rho,
    node_threshold_gradient,
    node_thresholds,
    source_edges,
    split_blocks,
    structural_split,
    whole_is_small,
)
from .eigensolve import DENSE_FALLBACK_MAX, DENSE_MAX, DENSE_ULPS, METHODS
from .errors import require_x64
from .fixed_sums import fdot, fnorm
from .geneig import GenEigIID
from .geneig_bracket import forward_bracket_rho
from .geneig_markov import QEP_MAX_STATE, MarkovQEP, qep_state_size
from .host_krylov import perron_krylov
from .krylov import perron_arnoldi
from .operators import IIDCore, MarkovCore, analysis_core, host_params, make_core
from .params import _analysis_model, params_from_arrays, weight_rescaled
from .progress import Tracker
from .radius import (
    ARNOLDI_NCV,
    SOLVER_COPIES,
    SpectralRadius,
    _core_radius,
    _normalise,
    block,
    host_call,
    host_core,
    host_errors,
    jax_operator,
    model_arrays,
    not_converged_error,
    perron_pair,
    solve_radius,
    state_shape,
)

THRESHOLD_METHODS = ("auto", "circulant", "geneig", "newton", "brent", "bisect")


class ThresholdResult(AbstractResult):
    """A mean-square threshold with its provenance.

    **Attributes:**

    - `tau`: the threshold (`tau_dagger` or `tilde_tau_dagger`).
    - `bracket`: `(lo, hi)` with `rho(lo) < 1 <= rho(hi)` (geneig: from the eigenvalue residual).
    - `rho_at_bracket`: `(rho(lo), rho(hi))` (geneig above `GENEIG_VERIFY_N` nodes: evaluated
      on the forward operator from the Perron vector where that converges in a few steps, else
      to first order from the Perron pair at `tau`, see `note`; `(nan, nan)` only with
      `verify=False`).
    - `method`: `"circulant"`, `"geneig"`, `"newton"`, `"brent"` or `"bisect"`, or
      `"components"` where a node downstream of the source component of a network that is not
      strongly connected sets the threshold in closed form (`tau_dagger`);
      `radius_method`: how each `rho` was found (`"secular"`: the circulant reduction,
      `"closed form"`: the one-node blocks).
    - `evaluations`: spectral-radius evaluations (i.i.d. geneig: 1, the eigenproblem of
      `A^{-1} B`; Markov geneig: 1, the quadratic eigenproblem, plus the dense `rho` of its
      bracket and monotonicity check; circulant: of the secular function, the bracket ends
      included).
    - `iterations`: operator applications in total (circulant: 0); `residual`: of the last
      eigenproblem (circulant: `|rho(T_tau) - 1|` at `tau`).
    - `monotone`: whether the scan saw a single sign change of `rho - 1` (`None`: no scan).
    - `scan`: the `(tau, rho)` pairs of the scan; `note`: a human-readable remark or `""`.
    - `seconds`: wall time.
    """

    tau: float
    bracket: tuple[float, float]
    rho_at_bracket: tuple[float, float]
    method: str = eqx.field(static=True)
    radius_method: str = eqx.field(static=True)
    evaluations: int
    iterations: int
    residual: float
    monotone: bool | None
    scan: tuple = ()
    note: str = eqx.field(static=True, default="")
    seconds: float = 0.0


def _dense_from_apply(apply, shape):
    size = int(np.prod(shape))
    cols = []
    for k in range(size):
        e = np.zeros(size)
        e[k] = 1.0
        cols.append(apply(e.reshape(shape)).ravel())
    return np.stack(cols, axis=1)


def _start_tau(core) -> float:
    deg = np.bincount(core.prm.dst, weights=core.prm.w, minlength=core.prm.n)
    return 0.5 / float(deg.max())


class _RhoFunction:
    """`tau -> rho(T_tau)` with warm starts and a record of every evaluation."""

    def __init__(self, core, radius_method, radius_tol):
        self.core = core
        self.method = radius_method
        self.tol = radius_tol
        self.v = None
        self.records: list[tuple[float, float]] = []
        self.iterations = 0
        self.residual = 0.0
        self.methods: set[str] = set()

    def rho(self, tau: float, record: bool = True) -> float:
        try:
            r = _core_radius(
                self.core, tau, method=self.method, tol=self.tol, want_vector=True, v0=self.v
            )
        except SolverError:
            # an Arnoldi solve that does not converge (a defective Perron eigenvalue: a Jordan
            # block, where the residual stalls at about eps^(1/m)) is done densely where the
            # state is small enough
            small = int(np.prod(self.core.state_shape)) <= DENSE_FALLBACK_MAX
            if self.method == "dense" or not (small and hasattr(self.core, "dense")):
                raise
            r = _core_radius(self.core, tau, method="dense", want_vector=True)
        if r.method != "dense":
            self.v = r.vector
        self.iterations += r.iterations
        self.residual = r.residual
        self.methods.add(r.method)
        if record:
            self.records.append((float(tau), float(r.rho)))
        return r.rho

    def __call__(self, tau: float) -> float:
        return self.rho(tau) - 1.0


def _reducible(core) -> bool:
    """Whether the network of `core` is not strongly connected (edges of weight 0 left out):
    its operator is then block triangular, one block per strongly connected component."""
    prm = core.prm
    keep = np.asarray(prm.w) != 0.0
    src = np.array([a for a, _ in prm.edges], np.int64)[keep]
    dst = np.array([b for _, b in prm.edges], np.int64)[keep]
    adj = csr_matrix((np.ones(src.size), (src, dst)), shape=(prm.n, prm.n))
    return connected_components(adj, directed=True, connection="strong")[0] > 1


def _check_cold(solve, lo: float, rho_lo: float, floor: float, finder: str) -> None:
    """Refuse a root find whose lower end `lo` is not below 1 after all. A root find
    warm-starts each solve from the last vector, so it follows one eigenvalue as tau moves; on
    a block-triangular operator (a network that is not strongly connected) the blocks'
    eigenvalues cross as tau moves, and the one followed need not be the largest where the
    root find ends: its root then lies above the threshold, in a tight bracket. The upper end
    is safe (the largest eigenvalue is at least the one followed); the lower end is solved
    again from the operator's own start: `solve(v0, tol)` gives `(rho, vector)` (NaN where it
    did not converge: no check), first to `COLD_TOL`, then, where that is within
    `COLD_MARGIN` such tolerances of 1, on from its own vector to the root find's accuracy
    (`floor`: rho's noise). Refused where that value is not below 1 and above the one
    followed by more than `COLD_MARGIN * COLD_TOL` (a root of another eigenvalue closer than
    that is off by about that over the slope). A defective eigenvalue, which each solve places
    only to a root of its tolerance, or an ill-conditioned one at a root resolved to rounding,
    differs between the two solves without being another eigenvalue."""
    cold, v = solve(None, COLD_TOL)
    if np.isfinite(cold) and abs(cold - 1.0) <= COLD_MARGIN * COLD_TOL:
        cold, _ = solve(v, None)
    if np.isfinite(cold) and cold >= 1.0 - floor and cold - rho_lo > COLD_MARGIN * COLD_TOL:
        raise SolverError(
            f"the threshold root find ({finder}) followed an eigenvalue that is not the "
            f"spectral radius: at tau = {lo:.12g} the warm-started solve gave rho = "
            f"{rho_lo:.12g}, a solve from the start {cold:.12g} (the network is not strongly "
            "connected, and its parts' eigenvalues cross as tau moves); use method='geneig'"
        )


def _auto_bracket(f: _RhoFunction, start: float):
    lo = start
    seen = []
    for _ in range(60):
        seen.append(f(lo))
        if seen[-1] < 0:
            break
        lo /= 2.0
    else:
        if max(abs(v) for v in seen) <= 10 * _RESOLVED:
            raise SolverError(
                "the threshold cannot be resolved in float64: rho(T_tau) - 1 is below rounding "
                f"(|rho - 1| <= {10 * _RESOLVED:g}) at every tau tried from {start:.3g} down to "
                f"{lo:.3g}; the edge probabilities are too close to 0"
            )
        raise ModelError(
            f"no step size with rho(T_tau) < 1 found down to tau = {lo:.3g}: the model is not "
            "mean-square stabilisable (check assumption A1 and the parameters)"
        )
    hi = 2.0 * lo
    for _ in range(80):
        if f(hi) >= 0:
            return lo, hi
        lo, hi = hi, 2.0 * hi
    raise ModelError(f"rho(T_tau) stays below 1 up to tau = {hi:.3g}; no threshold found")


def _tight_bracket(records, tau):
    below = [(t, r) for t, r in records if r < 1.0 and t <= tau]
    above = [(t, r) for t, r in records if r >= 1.0 and t >= tau]
    lo = max(below) if below else (np.nan, np.nan)
    hi = min(above) if above else (np.nan, np.nan)
    return (lo[0], hi[0]), (lo[1], hi[1])


def _rho_noise(methods, radius_tol: float) -> float:
    """How far from 1 a computed `rho(T_tau)` must be for its side of 1 to be certain: for a
    dense eigen-solve `DENSE_ULPS` units of rounding (the matrix itself is a sum of rounded
    terms, and the eigen-solve adds its own), the requested relative accuracy `radius_tol` for
    an iterative one."""
    dense = DENSE_ULPS * float(np.finfo(np.float64).eps)
    return dense if set(methods) <= {"dense"} else max(dense, float(radius_tol))


def _dense_noise(core, tau: float) -> float:
    """The rounding error of the dense `rho(T_tau)` at `tau` (`SpectralRadius.rounding` of a
    dense solve: `eigenvalue_rounding` of the Perron eigenvalue): large where eigenvalues near
    `rho` nearly coincide (a near-defective cluster: a weight close to 0 at `tau` near
    `2 / weight` of the others), where a computed eigenvalue is off by far more than a few
    units of rounding."""
    return _core_radius(core, tau, method="dense", want_rounding=True).rounding


def _resolved_bracket(
    f: _RhoFunction, tau: float, bracket, rhos, noise: float, tol: float, noise_at=None
):
    """The root finder's bracket, with ends at which `rho` is on its side of 1 by more than
    its rounding: `((lo, hi), (rho(lo), rho(hi)), note)`.

    The rounding at a point `t` is `noise`, or where `noise_at` is given (`t -> ` the dense
    eigenvalue's rounding there, `_dense_noise`) the larger of `noise` (then the solver's floor,
    `_rho_noise`) and `noise_at(t)`: the rounding at the root says nothing of the ends, where
    eigenvalues near `rho` may nearly coincide (several blocks of a reducible operator crossing
    1 at one step size, e.g. a directed tree of equal weights) or be well apart.

    Where `rho(T_tau) - 1` changes slowly at the root (an edge with a tiny `q` or weight: near
    the root `rho - 1` is of the order of that `q` times `tau - tau_dagger`), the root finder's
    final bracket is narrower than what float64 can tell: its ends are within rounding of 1,
    and which side each falls on is noise. Such an end is moved out from `tau` (first step `0.45 tol
    tau`, doubling) to the nearest point whose side is certain, down to the smallest point
    evaluated if none below is; an end that is certain but farther than the asked width (a
    root at the end of the first bracket) is moved in the same way. The note says so where
    the bracket is wider than `tol` asked."""
    (lo, hi), (rlo, rhi) = bracket, rhos
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return bracket, rhos, ""
    seen: dict[float, float] = {}

    def limit(t):
        if noise_at is None:
            return noise
        if t not in seen:
            seen[t] = max(noise, float(noise_at(t)))
        return seen[t]

    def certain(sign, t, r):
        # the constant noise first: the point's own rounding is only solved for where needed
        if (r < 1.0 - noise) if sign < 0 else (r > 1.0 + noise):
            lim = limit(t)
            return (r < 1.0 - lim) if sign < 0 else (r > 1.0 + lim)
        return False

    # the first step keeps a bracket of both ends moved within the width tol asks for
    d0 = max(0.45 * tol * tau, 4.0 * np.finfo(np.float64).eps * tau)
    below = sorted(((t, r) for t, r in f.records if r < 1.0 - noise and t <= tau), reverse=True)
    above = sorted((t, r) for t, r in f.records if r > 1.0 + noise and t >= tau)

    def side(sign, end, r_end, known):
        sure = certain(sign, end, r_end)
        if sure and abs(end - tau) <= 4.0 * d0:
            return end, r_end, True
        far = next(((t, r) for t, r in known if certain(sign, t, r)), None)
        last = (end, r_end)
        d = d0
        for _ in range(64):  # d0 2^64 is past any bracket the root finders start from
            t = tau + sign * d
            if far is not None and sign * (t - far[0]) >= 0:
                return far[0], far[1], True
            if t <= 0:
                return last[0], last[1], sure
            r = f.rho(t)
            if certain(sign, t, r):
                return t, r, True
            last = (t, r)
            gap = abs(r - 1.0)
            if t in seen and gap > 0.0:
                # on the right side but within its own rounding: rho - 1 grows about
                # linearly away from the root, so the distance that clears the rounding is
                # about d times their ratio (a jump there, not one doubling per solve)
                d *= min(8.0, max(2.0, 1.5 * seen[t] / gap))
            else:
                d *= 2.0
        return (end, r_end, sure) if sure else (last[0], last[1], False)

    lo, rlo, lo_sure = side(-1, lo, rlo, below)
    hi, rhi, _ = side(+1, hi, rhi, above)
    note = ""
    if hi - lo > 4.0 * tol * hi:
        sure = "" if lo_sure else f"; below {lo:.6g} too"
        shown = f"{noise:.2g}"
        if noise_at is not None:
            shown = f"{limit(lo):.2g} and {limit(hi):.2g} at the ends"
        note = (
            f"float64 resolves the threshold only to [{lo:.12g}, {hi:.12g}] (relative width "
            f"{(hi - lo) / tau:.2g}, wider than tol): rho(T_tau) - 1 is within the rounding of "
            f"rho ({shown}) of 0 in between{sure} (it changes slowly near the root, or "
            "eigenvalues near rho nearly coincide: an edge probability or weight close to 0, "
            "or several parts of a reducible network crossing 1 together)"
        )
    return (float(lo), float(hi)), (float(rlo), float(rhi)), note


def _scan(f: _RhoFunction, tau, points: int, noise: float = 0.0):
    """The monotonicity scan: `rho` at `points` points of `(0, 2 tau]` away from `tau`; with
    the evaluations of the root find, any on the wrong side of 1 by more than `noise` (the
    rounding of `rho`) makes the crossing non-monotone. `(pairs, monotone, note)`."""
    grid = [t for t in np.linspace(0.0, 2.0 * tau, points + 2)[1:-1] if abs(t - tau) > 0.02 * tau]
    pairs = tuple((float(t), float(f.rho(t, record=False))) for t in grid)
    every = sorted(set(pairs) | set(f.records))
    bad = [
        (t, r) for t, r in every if (t < tau and r >= 1.0 + noise) or (t > tau and r < 1.0 - noise)
    ]
    note = ""
    if bad:
        note = (
            "non-monotone crossing: rho(tau) - 1 has the wrong sign at "
            + ", ".join(f"tau={t:.6g} (rho={r:.6g})" for t, r in bad[:5])
            + f"; {tau:.10g} is a root of rho = 1 but the stable set is not the interval "
            "(0, tau)"
        )
    return pairs, not bad, note


#: brent / bisect check their bracket against the dense eigenvalue's rounding on states of up
#: to this many numbers (one dense eigen-solve with left vectors at the root).
BRENT_NOISE_DENSE_MAX = 512
#: geneig evaluates rho at both ends of its bracket up to this many nodes (`verify=None`);
#: above it, rho there comes to first order from the Perron pair at the threshold.
GENEIG_VERIFY_N = 40
#: `|rho - 1|` below this is rounding noise of the float64 eigenvalue near 1.
_RESOLVED = 1e-13
#: geneig verification on the scaled operator densely up to this state size ((N-1)^2 numbers).
_SHIFTED_DENSE_MAX = 4096


def _uniform_left(adj, start, mu: float, tol: float) -> SpectralRadius | None:
    """The adjoint's Perron pair where it is the uniform second moment `J` (coordinates
    `start`, positive definite), from one application, or `None` (that application spent).

    On a directed cycle `J` is the left Perron vector of `T_tau` at the threshold, where an
    Arnoldi solve from the right vector would need to undo the right vector's slow modes. A
    positive definite eigenvector of a cone-preserving operator belongs to its spectral radius
    (pair it with the dual Perron vector), so a residual below `tol` whose Rayleigh quotient
    agrees with `mu` (the right solve's eigenvalue) is the pair."""
    y = adj(start)
    nrm = float(np.vdot(start, start))
    rq = float(np.vdot(start, y)) / nrm
    res = float(np.linalg.norm(y - rq * start)) / max(abs(rq) * np.sqrt(nrm), 1e-300)
    if not (res <= tol and abs(rq - mu) <= 1e3 * tol * abs(mu)):
        return None
    return SpectralRadius(rq, "arnoldi", 1, res, True, _normalise(start, start.shape))


def _verify_geneig(core, ge, lo, hi, radius_tol):
    """Check `rho(T_lo) < 1 <= rho(T_hi)`; returns `(rho(lo), rho(hi), note)`.

    Where both values are within rounding of 1 (small `q`: `rho(T_tau) = 1 - O(q)`), the check
    is made on the scaled operator `(T_tau - I)/s` (rightmost eigenvalue `< 0` at `lo`, `>= 0`
    at `hi`), which has no such cancellation. Raises `SolverError` when the bracket is not
    confirmed or cannot be resolved.
    """
    noise = 8.0 * float(np.finfo(np.float64).eps)  # a dense eigenvalue's rounding near 1
    if hasattr(core, "dense") and int(np.prod(core.state_shape)) <= BRENT_NOISE_DENSE_MAX:
        # each end's own rounding (the eigenvalue's condition there): where several blocks of
        # a reducible operator cross 1 at one step size (a directed tree of equal weights) the
        # eigenproblem's root and rho near it are both off by far more than a few units
        ends = [_core_radius(core, t, method="dense", want_rounding=True) for t in (lo, hi)]
        (rlo, nlo), (rhi, nhi) = ((r.rho, max(noise, r.rounding)) for r in ends)
        if rlo < 1.0 - nlo and rhi > 1.0 + nhi:
            return rlo, rhi, ""
        if max(abs(rlo - 1.0), abs(rhi - 1.0)) > _RESOLVED:
            raise SolverError(
                f"tau_dagger could not be verified: rho({lo:.12g}) = {rlo:.15g} and "
                f"rho({hi:.12g}) = {rhi:.15g} are not on their sides of 1 by more than their "
                f"rounding ({nlo:.2g} and {nhi:.2g}: eigenvalues near rho nearly coincide); "
                "try method='brent'"
            )
    else:
        rlo = _core_radius(core, lo, tol=radius_tol).rho
        rhi = _core_radius(core, hi, tol=radius_tol).rho
        if rlo < 1.0 - noise and rhi > 1.0 + noise:
            return rlo, rhi, ""
    unresolved = abs(rlo - 1.0) <= _RESOLVED and abs(rhi - 1.0) <= _RESOLVED
    size = ge.n1 * ge.n1
    if unresolved and size <= _SHIFTED_DENSE_MAX:
        lam, knoise = [], []
        for t in (lo, hi):
            K = _dense_from_apply(lambda Y, t=t: ge.shifted(Y, t), ge.state_shape)
            lam.append(float(np.max(np.linalg.eigvals(K).real)))
            knoise.append(8.0 * float(np.finfo(np.float64).eps) * float(np.linalg.norm(K, 2)))
        # the scaled check has no cancellation only where every edge is small alike (then s
        # is small too); an eigenvalue within the rounding of K is no verdict either
        if lam[0] < -knoise[0] and lam[1] > knoise[1]:
            note = (
                f"verified on (T_tau - I)/s, s = {ge.s:.3g} (rho - 1 is below float64 rounding "
                f"here): rightmost eigenvalues {lam[0]:.6g} at tau = {lo:.12g} and "
                f"{lam[1]:.6g} at tau = {hi:.12g}"
            )
            return rlo, rhi, note
        raise SolverError(
            f"tau_dagger could not be verified: the rightmost eigenvalues of (T_tau - I)/s are "
            f"{lam[0]:.6g} at tau = {lo:.12g} and {lam[1]:.6g} at tau = {hi:.12g} (need < 0 "
            "then > 0, by more than rounding); try method='brent' or a looser tol"
        )
    why = (
        "rho - 1 is below float64 rounding at both ends (parameters too close to 0) and the "
        f"state of {size} numbers is too large for the scaled dense check"
        if unresolved
        else "they do not straddle 1 by more than rounding"
    )
    raise SolverError(
        f"tau_dagger could not be verified: rho({lo:.12g}) = {rlo:.15g}, rho({hi:.12g}) = "
        f"{rhi:.15g} ({why}); try method='brent', a looser tol, or verify=False to skip the check"
    )


#: Newton: iterations at most; the state size up to which each rho is a dense eigen-solve;
#: the Arnoldi basis of a warm-started solve (a start close to the eigenvector needs few).
NEWTON_MAXITER = 60
NEWTON_DENSE_MAX = 64
#: Newton: the state size (numbers) up to which the rounding of rho at the root is judged from
#: the dense matrix's eigenvalue condition (`_dense_noise`, one dense eigen-solve with left
#: vectors); above it, from `radius_tol` alone.
NEWTON_NOISE_DENSE_MAX = 128
WARM_NCV = 8
#: the Krylov-Schur basis of a root-find step's solve on the i.i.d. forward operator (and
#: of its cold solves): a step moves `tau` by more than the slow modes of `T_tau` (on a large
#: graph, eigenvalues within a fraction of a percent of the Perron value) let the smallest
#: basis follow, while each basis vector costs passes over a state in every orthogonalisation
#: (on a large state as much as the application itself, for a basis of twenty)
STEP_NCV = 10
#: from this state size (numbers) on, the eigen-solves run the JAX-side Krylov-Schur of
#: `krylov.py` (the basis on the JAX side, one compiled program per Arnoldi cycle); below it,
#: ARPACK on the host calls the compiled operator (fewer programs to compile).
KRYLOV_JAX_MIN = 1 << 18
#: the Krylov-Schur basis there, for cold and warm starts alike.
JAX_NCV = 10
#: the memory of the Markov Newton solve, in full Markov states (`2^|E| N^2` float64 numbers
#: each), the size rule of its refusal: the Krylov-Schur basis (`JAX_NCV + 1` packed states of
#: a little under half a full one), the operator's outputs and the Arnoldi loop's vector (the
#: block products themselves run chunk by chunk), and the host copies of the vectors (right,
#: left, the two behind the extrapolated start); from the measured peak of the cycle:16 solve
#: (resident memory less the interpreter's), rounded up. The scale benchmark records the peak
#: resident memory (`peak_rss_mb`) beside it.
NEWTON_COPIES = 17


def _resolved_method(core, method: str) -> str:
    """The method `method` runs as on a host core (`"auto"` resolved)."""
    return core.threshold_method if method == "auto" else method


def _may_be_circulant(core_cls, method: str) -> bool:
    return method in ("auto", "circulant") and bool(getattr(core_cls, "has_geneig", False))


def check_threshold_memory(model, method: str, max_bytes, what: str) -> None:
    """Raise `ProblemTooLargeError` before any work where the threshold solve of `model` by
    `method` does not fit (`max_bytes`, default 80% of the free memory); a circulant i.i.d.
    network (`method="auto"` or `"circulant"`) needs no `N x N` state and always passes."""
    cls = analysis_core(model)
    if _may_be_circulant(cls, method):
        prm = host_params(model, what)
        if _resolved_method(make_core(prm), method) == "circulant":
            return
    n, num_edges = whole_solve_size(model, method)
    if n > 1:
        cls.check_size(n, num_edges, threshold_copies(cls, method), max_bytes, what)


def whole_solve_size(model, method: str = "auto") -> tuple[int, int]:
    """`(nodes, edges)` of the part of `model` whose operator `tau_dagger(model, method=method)`
    solves as one: the source component where the network is taken block by block (see
    `tau_dagger`; `(1, 0)` for a source of one node), else the whole network. Where a Markov
    node's block then turns out not to be solved on its own, the whole operator is, and
    `tau_dagger` checks its size itself."""
    cls = analysis_core(model)
    g = model.graph
    if method != "auto" or cls not in (IIDCore, MarkovCore):
        return g.n, g.num_edges
    prm = host_params(model, "the mean-square threshold")
    split = downstream_components(prm.n, prm.edges, prm.w)
    if split is None:
        return g.n, g.num_edges
    singles = [int(c[0]) for c in split[1] if c.size == 1]
    if cls is MarkovCore and singles and not markov_nodes_fit(prm.n, prm.edges, singles):
        return g.n, g.num_edges
    if len(singles) < len(split[1]) and whole_is_small(prm.n, prm.num_edges, cls is MarkovCore):
        return g.n, g.num_edges
    if any(
        block_state(prm.edges, c, cls is MarkovCore) > BLOCK_STATE_MAX
        for c in split[1]
        if c.size > 1
    ):
        return g.n, g.num_edges
    root = {int(v) for v in split[0]}
    return len(root), sum(1 for a, b in prm.edges if a in root and b in root)


def threshold_method_of(model, method: str = "auto") -> str:
    """The method `tau_dagger(model, method=method)` runs (`"auto"` resolved: a function of
    the model's graph and parameters)."""
    cls = analysis_core(model)
    if method != "auto" or not cls.has_geneig:
        return cls.threshold_method if method == "auto" else method
    return make_core(host_params(model, "the mean-square threshold")).threshold_method


def threshold_copies(core, method: str) -> int:
    """Full states the threshold solve by `method` holds at its peak (`core`: a host core or
    its class): `NEWTON_COPIES` for the Markov Newton root find, `SOLVER_COPIES` otherwise."""
    if getattr(core, "kind", None) == "markov" and method in ("auto", "newton"):
        return NEWTON_COPIES
    return SOLVER_COPIES


#: the i.i.d. root find's first point: at most `POWER_STEPS` steps of the nonlinear power
#: iteration (`IIDForward.power_start`), until the point moves by less than `POWER_RTOL`
#: relatively (it approaches the root at the power method's rate; the root find's own
#: steps converge far faster once near)
POWER_STEPS = 12
POWER_RTOL = 2e-3
#: relative accuracy of the left vector behind each Newton slope, of the scan's rho values,
#: and the distance from 1 below which a scan value is recomputed to `radius_tol`.
SLOPE_TOL = 1e-8
SCAN_TOL = 1e-6
SCAN_CLOSE = 1e-3
#: a scan value is first solved to `SCAN_LOOSE_TOL` and kept where it lies more than
#: `SCAN_LOOSE_MARGIN` such tolerances from 1 (else solved again to `SCAN_TOL`).
SCAN_LOOSE_TOL = 1e-5
SCAN_LOOSE_MARGIN = 1e3
#: root-find evaluations far from the root: the eigen-solve tolerance is at most `LOOSE_TOL`
#: and at least `radius_tol`, `LOOSE_FACTOR * |rho_prev - 1|^2` in between (the next Newton or
#: secant residual is of that order, so a tolerance well below it does not slow the root
#: find); a value within `LOOSE_MARGIN` tolerances of 1 is not recorded (its side of 1 is
#: uncertain): it only steers the next step, whose tolerance is tighter, so a recorded value
#: is on the right side of 1 whatever its tolerance.
LOOSE_TOL = 1e-8
LOOSE_FACTOR = 1e-2
LOOSE_MARGIN = 1e3
#: the tolerance of the solve from the operator's own start that checks a root find's lower
#: end (`_check_cold`), and the distance from 1, in such tolerances, within which it goes on
#: to the root find's own accuracy
COLD_TOL = 1e-10
COLD_MARGIN = 100.0
#: the progress estimate's applications of a solve at a final-bracket end (warm-started a
#: bracket width away: a few applications and the true residual)
NEAR_APPS = 3


class _NewtonRho:
    """`rho(T_tau)`, its left/right Perron vectors and `d rho / d tau` on a Newton operator
    (`core.newton_operator()`), warm-started, counting applications for the progress report."""

    def __init__(self, op, radius_tol, tracker):
        self.op = op
        self.tol = radius_tol
        self.tracker = tracker
        self.shape = op.state_shape
        self.size = int(np.prod(self.shape))
        self.v = self.u = None
        self._hist: list = []  # (tau, right vector) of the last two recorded evaluations
        self.records: list[tuple[float, float]] = []
        self.steered = 0  # root-find values near 1 to a loose tolerance: not recorded
        self.sure = True
        self.iterations = 0
        self.residual = 0.0
        self.methods: set[str] = set()
        self.step_ncv = STEP_NCV if hasattr(op, "quadratic_model") else WARM_NCV

    def _solve(self, tau, adjoint, v0, tol=None, ncv=WARM_NCV):
        tol = self.tol if tol is None else tol
        dense = self.size <= NEWTON_DENSE_MAX
        if self.size >= KRYLOV_JAX_MIN and hasattr(self.op, "jax_fn"):
            return self._solve_jax(tau, adjoint, v0, tol)
        f = self.op.adjoint if adjoint else self.op.apply
        apply = self.tracker.wrap(lambda x: f(x, tau))
        if not dense and hasattr(self.op, "quadratic_model"):
            m = ncv if v0 is not None else STEP_NCV
            return self._solve_host(apply, tau, adjoint, v0, tol, m)
        r = _radius.solve_radius(
            apply,
            self.shape,
            self.op.start(),
            method="dense" if dense else "arnoldi",
            tol=tol,
            dense_fn=(lambda: _dense_from_apply(apply, self.shape)) if dense else None,
            v0=v0,
            want_vector=True,
            ncv=ncv if v0 is not None else ARNOLDI_NCV,
        )
        if not r.converged:
            raise not_converged_error(r, f"rho(T_tau) at tau = {tau:.12g}", tol)
        self.iterations += r.iterations
        self.methods.add(r.method)
        return r

    def _solve_host(self, apply, tau, adjoint, v0, tol, ncv):
        """The Perron pair by the host Krylov-Schur (`host_krylov.py`: it stops at the first
        step whose Ritz residual reaches `tol`, where ARPACK fills its basis first), and the
        true residual from one more application (counted)."""
        start = self.op.start() if v0 is None else v0
        tr = self.tracker
        monitor = (lambda est: tr.residual(est, tol)) if tr.enabled else None
        rho, x, apps, _ = perron_krylov(apply, self.shape, start, tol=tol, m=ncv, monitor=monitor)
        v = _normalise(x, self.shape)
        res = fnorm(apply(v) - rho * v) / max(abs(rho), 1e-300)
        return self._accept(float(rho), int(apps) + 1, res, v, tau, tol)

    def _solve_jax(self, tau, adjoint, v0, tol):
        """The compiled operator's Perron pair by the JAX-side Arnoldi (`krylov.py`)."""

        raw, args = self.op.jax_fn("adjoint" if adjoint else "apply", tau)
        start = self.op.start() if v0 is None else v0
        counter = self.tracker.tick if self.tracker.enabled else None
        # one basis size for cold and warm starts: one compiled cycle per direction; the true
        # residual by that program too (one more application, no other program to compile)
        rho, x, apps, res = perron_arnoldi(
            _with_args_last(raw),
            args,
            self.shape,
            start,
            tol=tol,
            m=JAX_NCV,
            counter=counter,
            true_residual=True,
        )
        v = _normalise(np.asarray(x), self.shape)
        return self._accept(float(rho), int(apps), float(res), v, tau, tol)

    def _accept(self, rho, apps, res, v, tau, tol) -> SpectralRadius:
        """The Arnoldi pair as a `SpectralRadius`, counted; refused where its true residual
        `res` exceeds the solver's allowance."""
        if not res <= max(tol * 1e3, 1e-9):
            r = SpectralRadius(rho, "arnoldi", apps, res, False, v)
            raise not_converged_error(r, f"rho(T_tau) at tau = {tau:.12g}", tol)
        r = SpectralRadius(rho, "arnoldi", apps, res, True, v)
        self.iterations += r.iterations
        self.methods.add(r.method)
        return r

    def rho(
        self,
        tau: float,
        record: bool = True,
        planned: int | None = None,
        tol=None,
        near=False,
        steer=False,
    ) -> float:
        """`rho(T_tau)` to `radius_tol` (recorded), or, with `record=False` (the scan, where
        only the side of 1 matters), to `SCAN_TOL` unless it lies within `SCAN_CLOSE` of 1.

        A looser `tol` (recorded evaluations far from the root) is used only where the value
        lies more than `LOOSE_MARGIN * tol` from 1; nearer, it is recomputed to `radius_tol`
        from the new vector.

        `steer` (a root-find step): such a value is not recomputed but returned unrecorded,
        with `sure = False`: it steers the next step (whose solve is tighter) and takes no
        part in the bracket, which only values whose side of 1 is certain decide.

        `near`: `tau` is within the root find's tolerance of the last point (the final
        bracket), so its start is close and the small warm basis (`WARM_NCV`) suffices;
        otherwise a root-find step of the i.i.d. operator runs with `STEP_NCV`."""
        self.sure = True
        if record:
            loose = tol is not None and tol > self.tol
            ncv = WARM_NCV if near else self.step_ncv
            r = self._solve(tau, False, self._start(tau), tol=tol if loose else None, ncv=ncv)
            if loose and abs(r.rho - 1.0) <= LOOSE_MARGIN * tol:
                if steer:
                    self.sure = False
                    self.steered += 1
                else:
                    r = self._solve(tau, False, r.vector)
            self.residual = r.residual
            if self.sure:
                self.records.append((float(tau), float(r.rho)))
            self._hist = [*self._hist[-1:], (float(tau), r.vector)]
        else:
            # the side of 1 only: a loose solve first, tightened where rho is near 1 (the
            # eigenvalue's error is of the order of the residual times its condition number)
            r = self._solve(tau, False, self.v, tol=max(self.tol, SCAN_LOOSE_TOL))
            if abs(r.rho - 1.0) <= SCAN_LOOSE_MARGIN * SCAN_LOOSE_TOL:
                r = self._solve(tau, False, r.vector, tol=max(self.tol, SCAN_TOL))
            if abs(r.rho - 1.0) <= SCAN_CLOSE:
                r = self._solve(tau, False, r.vector)
        self.v = r.vector
        self.tracker.solve_done(planned)
        return r.rho

    def cold(self, tau: float):
        """`v0, tol -> (rho, vector)` at `tau` for `_check_cold`: from `v0` (`None`: the
        operator's own start, not the last vector) to `tol` (`None`: `radius_tol`), no record,
        `self.v` kept; NaN where the solve does not converge."""

        def solve(v0, tol):
            try:
                r = self._solve(tau, False, v0, tol=tol)
            except SolverError:
                return float("nan"), None
            self.tracker.solve_done(None)
            return float(r.rho), r.vector

        return solve

    def _start(self, tau):
        """The start of a recorded solve: the last right vector, linearly extrapolated in `tau`
        from the one before (an error of second order in the step instead of first)."""
        if len(self._hist) < 2 or self._hist[-1][1] is not self.v:
            return self.v
        (t0, v0), (t1, v1) = self._hist
        if t1 == t0 or abs(tau - t1) > 2.0 * abs(t1 - t0):  # no extrapolation far out
            return self.v
        v0 = v0 if fdot(v0, v1) >= 0 else -v0  # eigenvectors up to sign
        x = v1 + (tau - t1) / (t1 - t0) * (v1 - v0)
        return x if np.all(np.isfinite(x)) and fnorm(x) > 0 else self.v

    def slope(self, tau: float, planned: int | None = None) -> float:
        """`d rho / d tau = <U, (dT/dtau) V> / <U, V>` at the last right vector `V` (the left
        vector `U` to `SLOPE_TOL`: an error `eps` in the slope only slows Newton to a linear
        rate `eps`)."""
        # the first left solve starts from the right vector (equal for a normal operator),
        # in the left coordinates of the operator where they differ (`left_start`)
        u0 = self.u
        if u0 is None:
            u0 = self.op.left_start(self.v) if hasattr(self.op, "left_start") else self.v
        r = self._solve(tau, True, u0, tol=max(self.tol, SLOPE_TOL))
        self.u = r.vector
        self.tracker.solve_done(planned)
        num = fdot(self.u, self.op.dtau(self.v, tau))
        den = fdot(self.u, self.v)
        return num / den if den != 0.0 else float("nan")


@functools.lru_cache(maxsize=64)
def _with_args_last(raw):
    """`raw(lhat, Ks, Y, tau)` as `g(Y, lhat, Ks, tau)` (cached: it keys compiled programs)."""

    def g(Y, lhat, Ks, tau):
        return raw(lhat, Ks, Y, tau)

    return g


def _quadratic_step(f, model, tm, tau, rho, first_tol, planned):
    """One root-find step on the operator's quadratic model of `rho` (i.i.d.; `f.op` has
    `quadratic_model`): returns `(new tau, the model's slope there, model, tm)`, with
    `d = None` where the model is not usable (then the secant / exact slope step).

    At the first point `tm` the left vector is solved (to `first_tol`, like the right one) and
    the model `m(t) = <U, T_t V> / <U, V>` built; its root `<U, A V> / <U, B V>` is the step.
    `m` has `rho`'s value and slope at `tm`, so `rho - m = c (t - tm)^2 + O((t - tm)^3)`: each
    later step is the root of `m(t) + c (t - tm)^2 = 1` with `c` from the last point (the
    corrected model is exact there; one eigen-solve a step)."""
    if model is None:
        u0 = f.u if f.u is not None else f.v
        r = f._solve(tau, True, u0, tol=max(f.tol, first_tol), ncv=f.step_ncv)
        f.u = r.vector
        f.tracker.solve_done(planned)
        model = f.op.quadratic_model(f.u, f.v)
        if not model.valid:
            return float("nan"), None, model, tau
        new = model.first_root()
        return new, model.slope(new), model, tau
    if not model.valid:
        return float("nan"), None, model, tm
    c = (rho - model.value(tau)) / (tau - tm) ** 2 if tau != tm else 0.0
    new = model.root(tau, tm, c)
    return new, model.slope(new) + 2.0 * c * (new - tm), model, tm


def _newton_threshold(core, *, tol, bracket, scan, radius_tol, want_vectors, progress):
    """Safeguarded Newton / secant on `rho(tau) = 1`.

    The first step takes the core's first slope where it has one (`guess_slope`, Markov: the
    slope of the i.i.d. model of `threshold_guess`, no left eigen-solve), else the exact slope
    `d rho/d tau` from the Perron pair (right and left vectors); the later ones the secant
    slope through the last two evaluations (one eigen-solve a step; the exact slope where
    the secant's is not positive). Every solve is warm-started from the previous step's
    vector, and far from the root runs to a looser tolerance (`LOOSE_TOL`, tightened as
    `|rho - 1|` falls; a loose value near 1 steers the next step only, outside the bracket).
    A step that leaves the current bracket `[lo, hi]` (`rho(lo) < 1 <= rho(hi)`, unbounded
    until both sides were seen) is replaced by bisection (or by halving / doubling while one
    side is missing). The first point is
    `core.threshold_guess()` (Markov: the i.i.d. threshold at the stationary on-probabilities)
    or the Lemma-1 step. At convergence the final bracket `tau (1 -+ 0.45 tol)` is evaluated,
    so `rho_at_bracket` is always filled.
    """
    import jax

    t0 = time.perf_counter()
    scan = 4 if scan is None else scan
    tracker = Tracker(progress)
    with jax.enable_x64(True):
        if tracker.enabled:
            tracker.stage("compiling the operator")
        op = core.newton_operator()
        f = _NewtonRho(op, radius_tol, tracker)
        lo = hi = None
        if bracket is not None:
            lo, hi = (float(b) for b in bracket)
            if not (0.0 < lo < hi):
                raise InputError(f"bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}")
            rl, rh = f.rho(lo), f.rho(hi)
            if not (rl < 1.0 <= rh):
                raise InputError(
                    f"bracket ({lo:g}, {hi:g}) does not straddle the threshold: rho = "
                    f"{rl:.6g} and {rh:.6g} (need rho(lo) < 1 <= rho(hi))"
                )
            tau = 0.5 * (lo + hi)
        elif hasattr(op, "power_start"):
            # i.i.d.: a first point near the root, and a vector near its Perron vector, from
            # the nonlinear power iteration (no Krylov basis; one application a step)
            tracker.stage("first point", planned=5 + 1 + scan)
            counter = tracker.tick if tracker.enabled else None
            guess, v, steps = op.power_start(POWER_STEPS, POWER_RTOL, counter=counter)
            f.iterations += steps
            # below the Lemma-1 step (tau_dagger is above it) the iteration went astray: on
            # a network of nearly decoupled parts it can head for a point where rho is 1 to
            # rounding and the eigenvalues near it cluster
            if np.isfinite(guess) and guess >= _start_tau(core):
                tau, f.v = guess, v
            else:
                tau = _start_tau(core)
        else:
            guess = core.threshold_guess()
            tau = guess if guess is not None and np.isfinite(guess) else _start_tau(core)
        tracker.stage("root find", planned=5 + 1 + scan)
        converged = False
        d = None
        prev = None  # the last evaluation (tau, rho), for the secant slope
        model = tm = None  # i.i.d.: the quadratic model of rho and the point it is from
        first_tol = getattr(op, "first_tol", LOOSE_TOL)
        iid = hasattr(op, "quadratic_model") and tracker.enabled
        tight = 0.0
        for it in range(NEWTON_MAXITER):
            if prev is None:
                rtol = first_tol
            elif model is not None and model.valid:
                # i.i.d.: the quadratic model's root is second-order accurate (within a few
                # final brackets of the root from a first point near it), so the solve there
                # is the tight one: a loose solve first would only be repeated
                rtol = radius_tol
            else:
                rtol = min(LOOSE_TOL, LOOSE_FACTOR * (prev[1] - 1.0) ** 2)
            rtol = max(radius_tol, rtol)
            # a step within a few final brackets of the last point starts close to its vector
            near = prev is not None and abs(tau - prev[0]) <= 4.0 * tol * tau
            a0 = tracker.applications
            rho = f.rho(tau, planned=max(1, 4 - it) + 1 + scan, tol=rtol, steer=True, near=near)
            if iid and it == 0:
                # the solves to come, in applications, from this one's rate per decade of
                # residual: the left solve to the same tolerance, the tight solve, the ends
                rate = (tracker.applications - a0) / max(1.0, -np.log10(first_tol))
                tight = rate * max(0.0, np.log10(first_tol / radius_tol)) + 1
                tracker.expect(after=tight + 2 * NEAR_APPS, current=tracker.applications - a0)
            elif iid:
                tracker.expect(after=NEAR_APPS, current=NEAR_APPS)
            if not f.sure:  # a loose value near 1: it steers the step, the bracket stays
                pass
            elif rho < 1.0:
                lo = tau if lo is None else max(lo, tau)
            else:
                hi = tau if hi is None else min(hi, tau)
            if lo is not None and hi is not None and hi - lo <= tol * hi:
                converged = True
                break
            if d is not None and d > 0.0 and abs(rho - 1.0) <= 0.25 * tol * tau * d:
                tau = tau - (rho - 1.0) / d  # the step is below tol/4 whatever the slope
                converged = True
                break
            # the slope: exact (left Perron vector, one more eigen-solve) at the first point,
            # then the secant through the last two points (superlinear, order 1.6, for one
            # eigen-solve a step where Newton's quadratic rate costs two); the exact slope again
            # where the secant's is not positive
            d = None
            if hasattr(op, "quadratic_model"):  # i.i.d.: T_tau is quadratic in tau
                plan = max(1, 3 - it) + 1 + scan
                new, d, model, tm = _quadratic_step(f, model, tm, tau, rho, first_tol, plan)
                if it == 0:
                    tracker.expect(after=2 * NEAR_APPS, current=tight)
                if d is not None and abs(new - tau) <= 0.25 * tol * tau:
                    tau, converged = new, True  # the final bracket is checked below
                    break
            if d is None:
                if prev is not None and prev[0] != tau:
                    d = (rho - prev[1]) / (tau - prev[0])
                if d is None and prev is None and hasattr(core, "guess_slope"):
                    d = core.guess_slope(tau)  # Markov: a first slope without the left solve
                if d is None or not (np.isfinite(d) and d > 0.0):
                    d = f.slope(tau, planned=max(1, 3 - it) + 1 + scan)
                new = tau - (rho - 1.0) / d if (np.isfinite(d) and d > 0.0) else float("nan")
            prev = (tau, rho)
            a = 0.0 if lo is None else lo
            b = np.inf if hi is None else hi
            if not (a < new < b):
                if lo is not None and hi is not None:
                    new = 0.5 * (lo + hi)
                elif hi is None:
                    new = 2.0 * tau
                else:
                    new = 0.5 * tau
            step = new - tau
            tau = new
            if abs(step) <= 0.25 * tol * tau:  # the final bracket is checked below
                converged = True
                break
        if not converged:
            raise SolverError(
                f"the threshold root find (Newton) did not converge in {NEWTON_MAXITER} "
                f"iterations (last bracket [{lo}, {hi}]): use method='brent' or 'bisect'"
            )
        taus = [t for t, _ in f.records]
        if taus and max(taus) > 1.01 * min(taus):  # far-apart points, all at rho = 1: noise
            _check_resolved(f.records, "newton")
        if d is not None and not abs(d) * tol * tau > 8 * np.finfo(np.float64).eps:
            # rho changes by less than rounding across the final bracket: its sign is noise
            raise SolverError(
                f"the threshold cannot be resolved in float64: d rho / d tau = {d:.3g} at tau = "
                f"{tau:.6g}, so rho(T_tau) - 1 across a bracket of relative width tol={tol:g} is "
                "below rounding; the edge probabilities are too close to 0 (or loosen tol, "
                "or use method='brent', whose bracket widens to what float64 resolves)"
            )
        tracker.stage("verify", planned=2 + scan)
        (blo, bhi), (rlo, rhi) = _tight_bracket(f.records, tau)
        if not (np.isfinite(blo) and np.isfinite(bhi) and bhi - blo <= tol * bhi):
            delta = 0.45 * tol * tau
            ends = [
                t
                for t in (tau - delta, tau + delta)
                if not (np.isfinite(blo) and blo >= tau - delta and t < tau)
                and not (np.isfinite(bhi) and bhi <= tau + delta and t > tau)
            ]
            for i, t in enumerate(ends):
                if iid:
                    tracker.expect(after=NEAR_APPS * (len(ends) - 1 - i), current=NEAR_APPS)
                f.rho(t, planned=scan + 1, near=True)
            (blo, bhi), (rlo, rhi) = _tight_bracket(f.records, tau)
            while not (np.isfinite(blo) and np.isfinite(bhi) and bhi - blo <= tol * bhi):
                # rho - 1 at the bracket ends has the other sign than Newton's model said:
                # bisect on the recorded values (right vectors only)
                lo_all = max((t for t, r in f.records if r < 1.0), default=np.nan)
                hi_all = min((t for t, r in f.records if r >= 1.0), default=np.nan)
                if not (np.isfinite(lo_all) and np.isfinite(hi_all) and lo_all < hi_all):
                    raise SolverError(
                        "the threshold cannot be resolved in float64: the signs of "
                        f"rho(T_tau) - 1 near tau = {tau:.12g} are rounding noise"
                    )
                tau = 0.5 * (lo_all + hi_all)
                f.rho(tau, planned=scan + 1)
                (blo, bhi), (rlo, rhi) = _tight_bracket(f.records, tau)
                if len(f.records) > NEWTON_MAXITER + 120:
                    raise SolverError(
                        f"the threshold cannot be resolved to tol={tol:g} near tau = {tau:.12g}: "
                        "rho(T_tau) - 1 is rounding noise there; loosen tol"
                    )
        # the bracket's ends must be on their side of 1 by more than rho's rounding: radius_tol
        # for the iterative solves, and where the dense matrix is small enough to form, the
        # rounding its eigenvalue's condition allows (eigenvalues near rho nearly coincide
        # where an edge weight is close to 0, and an Arnoldi value is then off by far more
        # than radius_tol)
        floor = noise = _rho_noise(f.methods, radius_tol)
        noise_at = None
        if hasattr(core, "dense") and int(np.prod(core.state_shape)) <= NEWTON_NOISE_DENSE_MAX:
            noise = max(noise, _dense_noise(core, tau))
            noise_at = functools.partial(_dense_noise, core)
        (blo, bhi), (rlo, rhi), rnote = _resolved_bracket(
            f, tau, (blo, bhi), (rlo, rhi), floor if noise_at else noise, tol, noise_at
        )
        # Each solve starts from the last vector, so the root find follows one eigenvalue as
        # tau moves (`_check_cold`)
        if _reducible(core):
            _check_cold(f.cold(blo), blo, rlo, floor, "Newton")
        U = V = None
        if want_vectors:
            f.v = f._solve(tau, False, f.v).vector
            f.slope(tau)
            U, V = op.to_full(f.u, left=True), op.to_full(f.v)
        taus = [t for t, _ in f.records]
        if max(taus) > 1.01 * min(taus):
            _check_resolved(f.records, "newton")
        pairs, mono, note = ((), None, "")
        if scan:
            tracker.stage("scan", planned=scan)
            pairs, mono, note = _scan(f, tau, scan, noise)
        note = "; ".join(x for x in (rnote, note) if x)
        tracker.expect(after=0, current=0)
        tracker.stage("done", planned=0)
    res = ThresholdResult(
        float(tau),
        (float(blo), float(bhi)),
        (float(rlo), float(rhi)),
        "newton",
        "+".join(sorted(f.methods)),
        len(f.records) + f.steered,
        int(f.iterations),
        float(f.residual),
        mono,
        pairs,
        note,
        time.perf_counter() - t0,
    )
    return res, U, V


def _check_resolved(records, method):
    spread = max(abs(r - 1.0) for _, r in records)
    if spread <= 10 * _RESOLVED:  # every evaluation, near or far from the root, is rounding
        raise SolverError(
            f"the threshold cannot be resolved in float64: |rho(T_tau) - 1| <= {spread:.3g} at "
            f"every tau evaluated ({len(records)}, from {min(t for t, _ in records):.3g} to "
            f"{max(t for t, _ in records):.3g}), so its sign is rounding noise; the edge "
            f"probabilities are too close to 0 for the {method} root find"
        )


class _QEPRho:
    """`tau -> rho(T_tau)` by dense eigenvalues of the reduced Markov matrix
    (`MarkovQEP.rho`), with the record `_resolved_bracket` and `_scan` read."""

    def __init__(self, qep):
        self.qep = qep
        self.records: list[tuple[float, float]] = []

    def rho(self, tau: float, **_) -> float:
        r = self.qep.rho(tau)
        self.records.append((float(tau), float(r)))
        return r


def _markov_geneig_threshold(core, *, tol, scan, want_vectors, t0):
    """The Markov threshold of a small mode space as the smallest positive root of the
    quadratic eigenproblem `det((T0 - I) + tau T1 + tau^2 T2) = 0` (`geneig_markov`), its
    bracket the nearest points on either side whose `rho` is on its side of 1 by more than
    the dense eigenvalue's rounding (`_resolved_bracket`), and, in place of a scan, `rho`
    between the next roots up to `2 tau` (`rho - 1` changes sign only at roots). Raises
    `SolverError` where the roots at 0 cannot be told apart from the rest or the root is not
    confirmed (`rho` clearly above 1 below it)."""
    size = qep_state_size(core.n, core.E)
    if size > QEP_MAX_STATE:
        raise InputError(
            f"method='geneig' for the Markov model solves a dense quadratic eigenproblem of "
            f"2^|E| (N-1)^2 = {size} numbers, more than its limit of {QEP_MAX_STATE}: use "
            "'auto' (newton), 'brent' or 'bisect'"
        )
    qep = MarkovQEP(core)
    roots, separated = qep.roots()
    if not separated:
        raise SolverError(
            "the quadratic eigenproblem does not resolve the threshold in float64: its roots "
            "at tau = 0 spread into the rest (an edge probability far below float64 "
            "resolution of the problem)"
        )
    if roots.size == 0:
        raise ModelError("rho(T_tau) never reaches 1 for tau > 0: no threshold found")
    tau = float(roots[0])
    f = _QEPRho(qep)
    # how far from 1 a dense rho must be for its side to be certain: at the crossing of two
    # eigenvalues near 1 the dense eigenvalues are off by far more than a few units of
    # rounding (`MarkovQEP.rho_rounding`, from the Perron eigenvalue's condition)
    noise = max(_rho_noise({"dense"}, 0.0), qep.rho_rounding(tau))
    # the bracket: the width tol asks for, each end moved out (doubling) until rho is on its
    # side of 1 by more than that rounding (`_resolved_bracket`, which says so where the
    # bracket is then wider than tol)
    d0 = 0.45 * tol * tau
    rlo, rhi = f.rho(tau - d0), f.rho(tau + d0)
    if rlo > 1.0 + noise:
        raise SolverError(
            f"the quadratic eigenproblem's first root {tau:.12g} is not confirmed: rho = "
            f"{rlo:.15g} just below it"
        )
    floor = _rho_noise({"dense"}, 0.0)
    (blo, bhi), (rlo, rhi), note = _resolved_bracket(
        f, tau, (tau - d0, tau + d0), (rlo, rhi), floor, tol, qep.rho_rounding
    )
    if not (rhi > 1.0 + max(floor, qep.rho_rounding(bhi)) and rlo < 1.0 + noise):
        raise SolverError(
            f"the quadratic eigenproblem's first root {tau:.12g} is not confirmed: rho = "
            f"{rlo:.15g} at {blo:.12g} and {rhi:.15g} at {bhi:.12g}"
        )
    # rho - 1 changes sign only at the roots: rho between them (and at 2 tau) says whether
    # the stable set is the interval (0, tau)
    later = [float(r) for r in roots[1:] if r <= 2.0 * tau]
    points = [0.5 * (a + b) for a, b in zip([tau, *later], [*later, 2.0 * tau], strict=True)]
    pairs, mono = (), None
    if scan is None or scan:
        pairs = tuple((t, f.rho(t)) for t in points)
        below = [(t, r) for t, r in pairs if r < 1.0 - noise]
        mono = not below
        if below:
            t, r = below[0]
            note = "; ".join(
                x
                for x in (
                    note,
                    f"non-monotone: rho = {r:.12g} < 1 again at tau = {t:.12g}; the stable set "
                    f"is not the interval (0, {tau:.12g})",
                )
                if x
            )
    U = V = None
    if want_vectors:
        _, U, V = perron_pair(core, tau, method="dense")
    res = ThresholdResult(
        tau,
        (float(blo), float(bhi)),
        (float(rlo), float(rhi)),
        "geneig",
        "dense",
        1 + len(f.records),
        0,
        abs(rlo - 1.0),
        mono,
        pairs,
        note,
        time.perf_counter() - t0,
    )
    return res, U, V


def _markov_doubt(core, res: ThresholdResult) -> str | None:
    """Why a Markov threshold found by a root find on `rho` is in doubt, or `None`: a dense
    eigen-solve does not put `rho` below 1 at its bracket's lower end and above 1 (by more
    than rounding) at its upper end (an Arnoldi solve converged to an eigenvalue below the
    spectral radius, or the sign of `rho - 1` at an end was rounding). A bracket wider than
    `tol` whose ends hold is not in doubt: it says what float64 resolves."""
    lo, hi = res.bracket
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "its bracket is not finite"
    qep = MarkovQEP(core)
    noise = _rho_noise({"dense"}, 0.0)
    rlo, rhi = qep.rho(lo), qep.rho(hi)
    if rlo > 1.0 + noise or not rhi > 1.0 + noise:
        return (
            f"the dense spectral radius is {rlo:.15g} at {lo:.12g} and {rhi:.15g} at {hi:.12g}, "
            "not below 1, then above it"
        )
    return None


class _SecularRho:
    """`tau -> rho(T_tau)` of a circulant network (`circulant.CirculantIID`), with the record
    the scan reads."""

    def __init__(self, circ):
        self.circ = circ
        self.records: list[tuple[float, float]] = []
        self.evaluations = 0

    def rho(self, tau: float, record: bool = True) -> float:
        self.evaluations += 1
        r = self.circ.rho(tau)
        if record:
            self.records.append((float(tau), float(r)))
        return r


def _circulant_threshold(circ, *, tol, bracket, scan, want_vectors, t0):
    """The threshold of a circulant network from its Fourier reduction (`circulant.py`):
    the root of the secular function, and `rho` at the bracket ends `tau (1 -+ 0.45 tol)`
    from the secular equation (exact to rounding, no eigen-solve)."""
    f = _SecularRho(circ)
    if bracket is not None:
        lo, hi = (float(b) for b in bracket)
        if not (0.0 < lo < hi):
            raise InputError(f"bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}")
        rl, rh = f.rho(lo, record=False), f.rho(hi, record=False)
        if not (rl < 1.0 <= rh):
            raise InputError(
                f"bracket ({lo:g}, {hi:g}) does not straddle the threshold: rho = "
                f"{rl:.6g} and {rh:.6g} (need rho(lo) < 1 <= rho(hi))"
            )
    tau, evals, which = circ.threshold()
    delta = max(0.45 * tol * tau, 4.0 * np.spacing(tau))
    lo, hi = tau - delta, tau + delta
    # the side of 1 from rho - 1 itself (no cancellation: exact in sign where 1 + (rho - 1)
    # rounds to 1, as it does for edge probabilities near 0)
    (slo, sc_lo), (shi, sc_hi) = circ.scaled_rho_minus_one(lo), circ.scaled_rho_minus_one(hi)
    dlo, dhi = slo * sc_lo, shi * sc_hi
    f.evaluations += 2
    if not (slo < 0.0 <= shi):
        raise SolverError(
            f"the threshold cannot be resolved in float64: rho - 1 = {dlo:.6g} at "
            f"tau = {lo:.17g} and {dhi:.6g} at {hi:.17g} (need < 0 then >= 0); loosen tol"
        )
    rlo, rhi = 1.0 + dlo, 1.0 + dhi
    note = (
        f"circulant network ({circ.num_offsets} edge offset(s)): rho from the {circ.n - 1} "
        "Fourier modes of T_tau (a diagonal plus a rank-one map), tau_dagger the root of the "
        "secular function"
    )
    if which == "mean":
        note += " (here the mean part's own bound: the edge variance stays below it)"
    if not rlo < 1.0 <= rhi:
        note += f"; rho - 1 at the bracket ends: {dlo:.6g}, {dhi:.6g} (below float64 rounding)"
    pairs, mono = (), None
    if scan:
        pairs, mono, snote = _scan(f, tau, scan)
        note = "; ".join(x for x in (note, snote) if x)
    U = V = None
    if want_vectors:
        U, V = circ.vectors(tau)
    res = ThresholdResult(
        float(tau),
        (float(lo), float(hi)),
        (float(rlo), float(rhi)),
        "circulant",
        "secular",
        evals + f.evaluations,
        0,
        abs(circ.rho_minus_one(tau)),
        mono,
        pairs,
        note,
        time.perf_counter() - t0,
    )
    return res, U, V


def _host_threshold(
    core,
    *,
    method,
    tol,
    bracket,
    scan,
    radius_method,
    radius_tol,
    verify,
    want_vectors=False,
    progress=None,
):
    """Returns `(ThresholdResult, U, V)`: left/right Perron vectors of `T_tau*` when
    `want_vectors` (else `None`; geneig returns `V` always, it comes with the eigenproblem).

    `method="auto"` runs `core.threshold_method`; where that is geneig and its root fails its
    check (`SolverError`: `A` is ill-conditioned when an edge's `q` or weight is tiny and the
    rest of the graph has no spanning tree, and the eigenproblem of `A^{-1} B` then loses its
    digits), or newton on an i.i.d. state or a Markov one of at most `DENSE_FALLBACK_MAX`
    numbers and it fails (a root it cannot resolve to `tol`, an eigen-solve that does not
    converge at a defective eigenvalue, an eigenvalue followed that is not the spectral
    radius), the root is found again by brent on `rho(T_tau)` itself (whose
    bracket widens to what float64 resolves), and the note says so.

    `radius_method` other than `"auto"` is for the methods that compute `rho(T_tau)` with the
    general eigen-solver (geneig, brent, bisect): newton and circulant have their own (a
    warm-started compiled solve, the Fourier reduction). Asked for by name with one, it is
    refused; where `"auto"` would pick one, brent (for newton) or geneig (for circulant) runs
    instead, with a note."""
    t0 = time.perf_counter()
    if radius_method != "auto" and method in ("newton", "circulant"):
        raise InputError(
            f"radius_method={radius_method!r} is for the methods that solve rho(T_tau) with the "
            f"general eigen-solver (geneig, brent, bisect); method={method!r} has its own: "
            "leave radius_method='auto', or choose one of those methods"
        )
    if (
        radius_method != "auto"
        and method == "auto"
        and core.threshold_method in ("newton", "circulant")
    ):
        alt = "brent" if core.threshold_method == "newton" else "geneig"
        res, U, V = _host_threshold(
            core, method=alt, tol=tol, bracket=bracket, scan=scan, radius_method=radius_method,
            radius_tol=radius_tol, verify=verify, want_vectors=want_vectors, progress=progress,
        )  # fmt: skip
        note = (
            f"radius_method={radius_method!r}: {alt} instead of {core.threshold_method} (which "
            "has its own eigen-solver)"
        )
        return dataclasses.replace(res, note="; ".join(x for x in (note, res.note) if x)), U, V
    small = int(np.prod(core.state_shape)) <= DENSE_FALLBACK_MAX
    first = core.threshold_method
    # a failed newton is retried by brent on a small state, and on an i.i.d. one of any size
    # (evaluations of rho only; a large Markov state would take the old default's hours)
    retry = first == "newton" and (small or getattr(core, "kind", None) != "markov")
    if method == "auto" and (first == "geneig" or retry):
        kw = dict(
            tol=tol, bracket=bracket, scan=scan, radius_method=radius_method,
            radius_tol=radius_tol, verify=verify, want_vectors=want_vectors, progress=progress,
        )  # fmt: skip
        # a small Markov mode space also has the quadratic eigenproblem (`geneig_markov`)
        qep = (
            getattr(core, "kind", None) == "markov"
            and qep_state_size(core.n, core.E) <= QEP_MAX_STATE
        )

        def eigenproblem(why: str):
            """The quadratic eigenproblem's result with `why` in its note, or `None` where it
            does not resolve the root either."""
            try:
                alt, U2, V2 = _markov_geneig_threshold(
                    core, tol=tol, scan=scan, want_vectors=want_vectors, t0=t0
                )
            except (SolverError, ModelError):
                return None
            note = (
                f"{why}: found as the first positive root of the quadratic eigenproblem "
                "det((T0 - I) + tau T1 + tau^2 T2) = 0"
            )
            return (
                dataclasses.replace(alt, note="; ".join(x for x in (note, alt.note) if x)),
                U2,
                V2,
            )

        try:
            res, U, V = _host_threshold(core, method=first, **kw)
        except SolverError as exc:  # newton on a small state: whatever failed (an eigen-solve
            # that does not converge at a defective eigenvalue, a root it cannot resolve)
            why = f"{first}'s root failed its check ({' '.join(str(exc).split())})"
            out = eigenproblem(why) if qep else None
            if out is not None:
                return out
            # the i.i.d. eigenproblem next (its largest eigenvalue from a cold start, no root
            # find to follow a branch), then brent on rho itself
            alts = ("geneig", "brent") if first == "newton" and core.has_geneig else ("brent",)
            for k, alt in enumerate(alts):
                try:
                    res, U, V = _host_threshold(core, method=alt, **kw)
                except SolverError as exc2:
                    if k == len(alts) - 1:
                        raise
                    why = f"{why}; {alt}'s failed too ({' '.join(str(exc2).split())})"
                    continue
                how = "brent on rho(T_tau)" if alt == "brent" else "the eigenproblem (geneig)"
                note = "; ".join(x for x in (f"{why}: found by {how}", res.note) if x)
                res = dataclasses.replace(res, note=note, seconds=time.perf_counter() - t0)
                return res, U, V
        # where the root find on rho is in doubt (two eigenvalues crossing near 1: an edge whose
        # recovery probability is tiny), the roots of the eigenproblem decide
        doubt = _markov_doubt(core, res) if qep else None
        if doubt is not None:
            out = eigenproblem(f"{res.method}'s root was in doubt ({doubt})")
            if out is not None:
                return out
        return res, U, V
    if method == "auto":
        method = core.threshold_method
    if method == "circulant":
        circ = core.circulant() if hasattr(core, "circulant") else None
        if circ is None:
            raise InputError(
                "method='circulant' is for an i.i.d. model on a circulant network (every edge "
                "offset i - d -> i present at every node, with one q and one weight per offset, "
                "e.g. a directed cycle): use 'auto'"
            )
        Tracker(progress)  # the argument is checked; a solve this short reports nothing
        return _circulant_threshold(
            circ, tol=tol, bracket=bracket, scan=scan, want_vectors=want_vectors, t0=t0
        )
    if method == "newton":
        if scan is None and core.has_geneig:
            scan = 0  # i.i.d.: the stable set is provably the interval (0, tau_dagger)
        return _newton_threshold(
            core,
            tol=tol,
            bracket=bracket,
            scan=scan,
            radius_tol=radius_tol,
            want_vectors=want_vectors,
            progress=progress,
        )
    if method == "geneig" and getattr(core, "kind", None) == "markov":
        Tracker(progress)  # the argument is checked; one dense eigenproblem reports nothing
        return _markov_geneig_threshold(core, tol=tol, scan=scan, want_vectors=want_vectors, t0=t0)
    if method == "geneig" and not core.has_geneig:
        raise InputError(
            "method='geneig' (tau = 1/rho(A^-1 B)) is for the i.i.d. and the Markov model only"
        )
    U = V = None
    if method == "geneig":
        tracker = Tracker(progress, per_solve=ARNOLDI_NCV + 2)
        tracker.stage(f"real Schur factorisation ({core.n - 1} x {core.n - 1})", planned=2)
        ge = GenEigIID(core)
        size = int(np.prod(ge.state_shape))
        rm = radius_method
        if rm == "auto":
            rm = "dense" if size <= 64 else "arnoldi"
        tracker.stage("eigen-solve of A^-1 B", planned=1)
        app = tracker.wrap(ge.apply)
        dfn = (lambda: _dense_from_apply(app, ge.state_shape)) if rm == "dense" else None
        r = solve_radius(
            app,
            ge.state_shape,
            ge.start(),
            method=rm,
            tol=radius_tol,
            dense_fn=dfn,
            want_vector=True,
        )
        if not r.converged:
            raise not_converged_error(r, "tau_dagger (the eigenproblem of A^-1 B)", radius_tol)
        tracker.solve_done(planned=0 if verify is False else 1)
        mu = r.rho
        if not (np.isfinite(mu) and mu > 0.0):
            raise SolverError(
                f"tau_dagger: rho(A^-1 B) = {mu!r} (the threshold would be 1/rho); the "
                "eigenproblem is degenerate for these parameters: try method='brent'"
            )
        tau = 1.0 / mu
        delta = max(0.5 * tol, 10.0 * r.residual)  # a bracket of relative width tol
        if delta >= 0.5:  # the residual leaves no bracket (an end at or below 0)
            raise SolverError(
                f"tau_dagger: the eigen-solve of A^-1 B left a relative residual of "
                f"{r.residual:.3g} at 1/rho = {tau:.6g}, so no bracket of the root (edge "
                "probabilities or weights close to 0 make A nearly singular): try "
                "method='brent'"
            )
        lo, hi = tau * (1.0 - delta), tau * (1.0 + delta)
        rlo = rhi = float("nan")
        note = (
            f"the bracket is tau (1 -+ {delta:.2g}), from the eigen-solve's residual "
            f"({r.residual:.2g}), wider than tol"
            if delta > tol
            else ""
        )
        iters = r.iterations
        V = ge.to_full(r.vector)  # the right Perron vector comes with the eigenproblem
        if verify is True or (verify is None and core.n <= GENEIG_VERIFY_N):
            rlo, rhi, vnote = _verify_geneig(core, ge, lo, hi, radius_tol)
            note = "; ".join(x for x in (note, vnote) if x)
        elif verify is None:
            # rho at both ends on the sparse forward operator from V: a few applications where
            # T_t has a spectral gap; capped (then nan, and the first-order values below)
            tracker.stage("rho at the bracket ends", planned=0)
            rlo, rhi, apps = forward_bracket_rho(core, lo, hi, V, radius_tol, tracker.wrap)
            iters += apps
            if not np.isnan(rlo) and not np.isnan(rhi) and not rlo < 1.0 <= rhi:
                raise SolverError(
                    f"tau_dagger could not be verified: rho({lo:.12g}) = {rlo:.15g}, "
                    f"rho({hi:.12g}) = {rhi:.15g} on the forward operator (they do not "
                    "straddle 1); try method='brent', a looser tol, or verify=False"
                )
        if want_vectors or (verify is None and np.isnan(rlo)):
            # the left Perron vector: for the gradient, and for rho at the bracket ends to
            # first order, rho(t) = 1 + (t - tau) <U, T'V> / <U, V> (the second-order term is
            # of the order of (t - tau)^2, far below rounding)
            tracker.stage("eigen-solve of the adjoint", planned=0)
            adj = tracker.wrap(ge.adjoint)
            dfa = (lambda: _dense_from_apply(adj, ge.state_shape)) if rm == "dense" else None
            ltol = radius_tol if want_vectors else max(radius_tol, SLOPE_TOL)
            # where the uniform moment is the left vector (a directed cycle) one application
            # finds it; otherwise that application is counted and Arnoldi runs
            l = _uniform_left(adj, ge.start(), mu, ltol) if rm != "dense" else None
            checked = int(rm != "dense")
            if l is None:
                l = solve_radius(
                    adj,
                    ge.state_shape,
                    ge.start(),
                    method=rm,
                    tol=ltol,
                    dense_fn=dfa,
                    want_vector=True,
                    v0=r.vector,  # a close start (equal for a normal operator)
                    ncv=WARM_NCV,
                )
                l = SpectralRadius(
                    l.rho, l.method, l.iterations + checked, l.residual, l.converged, l.vector
                )
            U = ge.to_full(l.vector)
            iters += l.iterations
            if np.isnan(rlo):
                den = float(np.vdot(U, V))
                slope = float(np.vdot(U, core.dtau(V, tau))) / den if den else float("nan")
                rlo, rhi = 1.0 + (lo - tau) * slope, 1.0 + (hi - tau) * slope
                first = (
                    "rho at the bracket ends to first order in (t - tau_dagger), from the Perron "
                    f"pair at tau_dagger (d rho / d tau = {slope:.6g}), not evaluated"
                )
                note = "; ".join(x for x in (note, first) if x)
        mono, pairs = None, ()
        if scan:
            f = _RhoFunction(core, "auto", radius_tol)
            pairs, mono, snote = _scan(f, tau, scan)
            note = "; ".join(x for x in (note, snote) if x)
        tracker.stage("done", planned=0)
        res = ThresholdResult(
            float(tau),
            (float(lo), float(hi)),
            (float(rlo), float(rhi)),
            "geneig",
            r.method,
            1,
            int(iters),
            float(r.residual),
            mono,
            pairs,
            note,
            time.perf_counter() - t0,
        )
        return res, U, V

    rm = radius_method
    if rm == "auto":
        size = int(np.prod(core.state_shape))
        rm = "dense" if size <= core.dense_max else "arnoldi"
    f = _RhoFunction(core, rm, radius_tol)
    if bracket is None:
        lo, hi = _auto_bracket(f, _start_tau(core))
    else:
        lo, hi = (float(b) for b in bracket)
        if not (0.0 < lo < hi):
            raise InputError(f"bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}")
        flo, fhi = f(lo), f(hi)
        if not (flo < 0 <= fhi):
            raise InputError(
                f"bracket ({lo:g}, {hi:g}) does not straddle the threshold: rho = "
                f"{flo + 1:.6g} and {fhi + 1:.6g} (need rho(lo) < 1 <= rho(hi))"
            )
    if method == "bisect":
        while hi - lo > tol * hi:
            mid = 0.5 * (lo + hi)
            if f(mid) < 0:
                lo = mid
            else:
                hi = mid
        tau = 0.5 * (lo + hi)
    elif method == "brent":
        from scipy.optimize import brentq

        # rho at a point already evaluated is taken from the record, not solved again: an
        # iterative solve's rounding can give the other sign at the same tau (a root at the
        # bracket's end, where rho is 1 to rounding), which brentq would refuse
        memo = {t: r - 1.0 for t, r in f.records}

        def g(t):
            if t not in memo:
                memo[t] = f(t)
            return memo[t]

        try:
            tau, info = brentq(
                g, lo, hi, xtol=tol * hi, rtol=8.9e-16, maxiter=200, full_output=True, disp=False
            )
        except ValueError:  # rho(lo) - 1, rho(hi) - 1 changed sign between evaluations: noise
            raise SolverError(
                f"the threshold cannot be resolved in float64: rho(T_tau) - 1 at the bracket "
                f"[{lo:.12g}, {hi:.12g}] is rounding noise (its sign changes between two "
                "evaluations); the edge probabilities are too close to 0"
            ) from None
        if not info.converged:
            raise SolverError(
                f"the threshold root find (Brent) did not converge in {info.iterations} "
                f"iterations ({info.flag}) on [{lo:.12g}, {hi:.12g}]: loosen tol or use "
                "method='bisect'"
            )
    else:
        raise InputError(f"method must be one of {', '.join(THRESHOLD_METHODS)}, got {method!r}")
    (blo, bhi), (rlo, rhi) = _tight_bracket(f.records, tau)
    spread = max(abs(r - 1.0) for _, r in f.records)
    if spread <= 10 * _RESOLVED:  # every evaluation, near or far from the root, is rounding
        raise SolverError(
            f"the threshold cannot be resolved in float64: |rho(T_tau) - 1| <= {spread:.3g} at "
            f"every tau evaluated ({len(f.records)}, from {min(t for t, _ in f.records):.3g} to "
            f"{max(t for t, _ in f.records):.3g}), so its sign is rounding noise; edge "
            f"probabilities or weights are too close to 0 for the {method} root find"
        )
    floor = noise = _rho_noise(f.methods, radius_tol)
    # the rounding the Perron eigenvalue's condition allows, wherever the dense matrix is
    # small enough to form (whether the solves were dense or Arnoldi): a (near-)defective
    # eigenvalue (a directed path of identical edges: a Jordan block) or eigenvalues that
    # nearly coincide (an edge close to 0) are off by far more than a few units of rounding
    noise_at = None
    if hasattr(core, "dense") and int(np.prod(core.state_shape)) <= BRENT_NOISE_DENSE_MAX:
        noise = max(noise, _dense_noise(core, tau))
        noise_at = functools.partial(_dense_noise, core)
    (blo, bhi), (rlo, rhi), rnote = _resolved_bracket(
        f, tau, (blo, bhi), (rlo, rhi), floor if noise_at else noise, tol, noise_at
    )
    if rm != "dense" and _reducible(core):  # warm-started solves (`_check_cold`)

        def solve(v0, tol):
            r = _core_radius(
                core, blo, method=rm, tol=radius_tol if tol is None else tol, want_vector=True,
                v0=v0, throw=False,
            )  # fmt: skip
            return (r.rho, r.vector) if r.converged else (float("nan"), None)

        _check_cold(solve, blo, rlo, floor, method)
    if scan is None:
        scan = 4
    pairs, mono, note = ((), None, "")
    if scan:
        pairs, mono, note = _scan(f, tau, scan, noise)
    note = "; ".join(x for x in (rnote, note) if x)
    evals = len(f.records)
    if want_vectors:
        r = _core_radius(core, tau, method=rm, tol=radius_tol, want_vector=True, v0=f.v)
        l = _core_radius(core, tau, method=rm, tol=radius_tol, want_vector=True, adjoint=True)
        U, V = l.vector, r.vector
    res = ThresholdResult(
        float(tau),
        (float(blo), float(bhi)),
        (float(rlo), float(rhi)),
        method,
        "+".join(sorted(f.methods)),
        evals,
        int(f.iterations),
        float(f.residual),
        mono,
        pairs,
        note,
        time.perf_counter() - t0,
    )
    return res, U, V


def _check_options(method, tol):
    if method not in THRESHOLD_METHODS:
        raise InputError(f"method must be one of {', '.join(THRESHOLD_METHODS)}, got {method!r}")
    if not (isinstance(tol, (int, float)) and 1e-15 <= tol < 0.1):
        raise InputError(f"tol must be a number in [1e-15, 0.1), got {tol!r}")


def _check_solver_options(bracket, scan, radius_method, radius_tol, verify):
    """The other arguments of `tau_dagger`, checked before any work (a method that does not
    use one still refuses a wrong one)."""
    if bracket is not None:
        try:
            lo, hi = (float(b) for b in bracket)
        except (TypeError, ValueError):
            raise InputError(
                f"bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}"
            ) from None
        if not (0.0 < lo < hi < np.inf):
            raise InputError(f"bracket must be (lo, hi) with 0 < lo < hi, got {bracket!r}")
    if scan is not None and (
        isinstance(scan, bool) or not isinstance(scan, (int, np.integer)) or scan < 0
    ):
        raise InputError(f"scan must be an integer >= 0 (or None), got {scan!r}")
    if radius_method not in METHODS:
        raise InputError(
            f"radius_method must be one of {', '.join(METHODS)}, got {radius_method!r}"
        )
    if not (isinstance(radius_tol, (int, float)) and 0.0 < radius_tol < 0.1):
        raise InputError(f"radius_tol must be a number in (0, 0.1), got {radius_tol!r}")
    if verify not in (None, True, False):
        raise InputError(f"verify must be True, False or None, got {verify!r}")


def tau_dagger(
    model,
    *,
    method: str = "auto",
    tol: float = 1e-10,
    bracket: tuple[float, float] | None = None,
    scan: int | None = None,
    radius_method: str = "auto",
    radius_tol: float = 1e-12,
    verify: bool | None = None,
    max_bytes: int | None = None,
    progress=None,
) -> ThresholdResult:
    """The mean-square threshold: `tau_dagger` (i.i.d.) or `tilde_tau_dagger` (Markov).

    Mean-square consensus iff `tau < tau_dagger` (Theorems 2, 3; strict, see docs/theory/errata.md).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` whose graph has a directed spanning tree (else
      `SpanningTreeError`, naming the unreached nodes).
    - `method`: `"auto"` (on a network that is not strongly connected and whose components
      downstream of the source are single nodes, block by block: `"components"` where a node
      sets the threshold, else the source component's own method; the same with components
      of several nodes downstream, each by its grounded block, where the whole operator's
      state is above `components.WHOLE_SMALL_STATE` and each block's at most
      `components.BLOCK_STATE_MAX` (`.radius_method == "block eigenproblem"` where such a
      block sets it); otherwise newton for
      Markov, and for i.i.d. circulant on a circulant network, else newton on graphs of at
      least `FORWARD_MIN_N` nodes and hop radius at most `FORWARD_MAX_HOPS`, geneig otherwise;
      a function of the model only, `.method` says which ran), `"circulant"` (i.i.d. on a
      circulant network, e.g. a directed cycle: the Fourier reduction, `O(N D)` for `D`
      edge offsets, exact to rounding), `"geneig"` (i.i.d.:
      `1 / rho(A^{-1} B)`, `O(N^3)` an application; Markov, up to `QEP_MAX_STATE` numbers
      `2^|E| (N-1)^2`: the first positive root of the quadratic eigenproblem
      `det((T0 - I) + tau T1 + tau^2 T2) = 0`, one dense QZ; `"auto"` takes it where a small
      Markov root find's bracket fails a dense check), `"newton"` (safeguarded Newton with the
      slope from the left/right Perron vectors; Markov: on the compiled operator; i.i.d.: on
      the sparse forward operator, `O(N |E| + N^2)` an application, no scan by default: the
      stable set is an interval), `"brent"`, `"bisect"` (both on the host operator,
      evaluations of `rho` only).
    - `tol`: relative width of the final bracket (`(hi - lo) / tau`; wider, with a note, where
      float64 does not resolve the root that far, or for geneig where the eigen-solve's
      residual is larger).
    - `bracket`: optional `(lo, hi)` with `rho(lo) < 1 <= rho(hi)`; found automatically otherwise.
    - `scan`: number of extra points for the monotonicity scan over `(0, 2 tau]` (default 4
      for the root finders, 0 for geneig and the i.i.d. newton: the i.i.d. stable set is
      provably an interval).
    - `radius_method`: how each `rho` is computed (`"auto"`: dense when tiny, else Arnoldi),
      for geneig, brent and bisect; newton and circulant have their own eigen-solvers and
      refuse another, and under `method="auto"` a `radius_method` other than `"auto"` runs
      brent where newton would run (geneig where circulant would), with a note.
    - `verify`: geneig: `True` evaluates `rho` at both ends of the bracket; `None` (default)
      does so up to `GENEIG_VERIFY_N` nodes and above evaluates it by a capped, warm-started
      solve of the forward operator, or, where that does not converge within its cap, gives it
      to first order from the Perron pair (one more eigen-solve, of the adjoint); `False` skips
      both (`(nan, nan)`).
    - `max_bytes`: memory cap in bytes (default: 80% of the free memory); a problem whose
      working copies need more is refused before any work, with the size it needs.
    - `progress`: `None` (default: silent), `True` (one line on stderr every few seconds, with
      the estimated time left) or a callable taking a `ThresholdProgress`.

    The threshold scales exactly as `1 / a` when every edge weight is multiplied by `a`: the
    weights are divided by the power of two nearest below the largest one before the solve
    (exact), and the result is scaled back.

    **Returns:** a `ThresholdResult` (`.tau`, `.bracket`, `.rho_at_bracket`, `.method`, ...).

    >>> import jaxcons as jc
    >>> round(jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5)).tau, 5)
    1.06886
    """
    _check_options(method, tol)
    _check_solver_options(bracket, scan, radius_method, radius_tol, verify)
    prm, e = weight_rescaled(host_params(model, "tau_dagger"))
    require_spanning_tree(model.graph, "the mean-square threshold")
    split = None
    if method == "auto" and bracket is None and prm.core in (IIDCore, MarkovCore):
        split = downstream_components(prm.n, prm.edges, prm.w)
    if split is not None:
        kw = dict(
            tol=tol, scan=scan, radius_method=radius_method, radius_tol=radius_tol,
            verify=verify, max_bytes=max_bytes, progress=progress,
        )  # fmt: skip
        res = _components_threshold(prm, *split, **kw)
        if res is not None:
            return _unscaled(res, e)
    # an i.i.d. core is the sparse operator only (O(N + |E|), no N x N state): built first to
    # tell a circulant network (O(N D) work, a few N-vectors: no state to check) from the rest
    core = make_core(prm) if _may_be_circulant(prm.core, method) else None
    if core is None or _resolved_method(core, method) != "circulant":
        copies = threshold_copies(prm.core, method)
        prm.core.check_size(prm.n, prm.num_edges, copies, max_bytes, "the mean-square threshold")
        core = make_core(prm) if core is None else core
    if bracket is not None and e:
        bracket = tuple(float(np.ldexp(float(b), e)) for b in bracket)
    res, _, _ = _host_threshold(
        core,
        method=method,
        tol=tol,
        bracket=bracket,
        scan=scan,
        radius_method=radius_method,
        radius_tol=radius_tol,
        verify=verify,
        progress=progress,
    )
    return _unscaled(res, e)


def _components_threshold(prm, root, comps, *, tol, **kw) -> ThresholdResult | None:
    """`tau_dagger` of a model on a network that is not strongly connected (`components.py`;
    `comps`: the nodes of each component downstream of the source): the smallest of the
    downstream blocks' thresholds (a node's: i.i.d. the closed form `2 m_i / s_i`, Markov the
    first root of its small quadratic eigenproblem; a component of several nodes': the first
    root of its grounded block's, `GroundedBlock`) and of the source component's own
    threshold. `None` where a block is not solved on its own (too large, or its root not
    confirmed: the caller then solves the whole operator)."""
    parts = split_blocks(prm.n, prm.edges, prm.w, prm.q, prm.p, comps)
    if parts is None:
        return None
    solved = _components_solve(prm, root, parts[0], tol=tol, blocks=parts[1], **kw)
    return None if solved is None else solved.result


@dataclasses.dataclass(frozen=True)
class _BlockSolve:
    """A block-by-block threshold (`_components_solve`): the result, which block sets it
    (`node`: an index into `others`, or `None` for the source component), every block's own
    threshold (`nodes`, in the order of `others`; `source`: the source component's, `inf` for
    a source of one node), each node's in-edges (`ins`) and the source component's edges
    (`keep`, indices into the model's edges)."""

    result: ThresholdResult
    node: int | None
    nodes: np.ndarray
    source: float
    ins: tuple
    keep: tuple
    #: the thresholds of the components of several nodes (`GroundedBlock`), and which of them
    #: sets it (`node` is then `None` too); none on the structures differentiated by blocks
    blocks: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    block: int | None = None

    @property
    def tied(self) -> bool:
        """Whether another block reaches its threshold inside the result's bracket: the
        eigenvalue at the root is then (to float64's resolution) multiple, and the threshold
        has no derivative there."""
        hi = self.result.bracket[1]
        others = np.concatenate([self.nodes, self.blocks, [self.source]])
        if self.block is not None:
            own = self.blocks[self.block]
        else:
            own = self.source if self.node is None else self.nodes[self.node]
        k = int(np.flatnonzero(others == own)[0])
        return bool(np.any(np.delete(others, k) <= hi))


def _components_solve(prm, root, others, *, tol, blocks=(), **kw) -> _BlockSolve | None:
    """`_components_threshold` with the blocks' own thresholds and which block sets it
    (`others`: the single nodes downstream; `blocks`: the `GroundedBlock`s of the components of
    several nodes)."""
    t0 = time.perf_counter()
    markov = prm.p is not None
    dst = np.array([b for _, b in prm.edges], np.int64)
    ins = tuple(np.flatnonzero(dst == v) for v in others)
    if markov:
        if any(x.size > MARKOV_NODE_MAX_IN for x in ins):
            return None
        nblocks = [markov_node_block(prm.w[x], prm.p[x], prm.q[x]) for x in ins]
        found = [markov_node_threshold(S, Pi) for S, Pi in nblocks]
        if any(t is None for t in found):
            return None
        taus = np.array(found, np.float64)

        def single_rho_at(t):
            return max((markov_node_rho(S, Pi, t) for S, Pi in nblocks), default=0.0)

    else:
        taus = node_thresholds(prm.n, prm.edges, prm.w, prm.q, others)

        def single_rho_at(t):
            return node_rho(prm.n, prm.edges, prm.w, prm.q, others, t) if others.size else 0.0

    # every block's root as its eigenproblem gives it (to tell which binds), the binding one's
    # polished below
    block_taus = np.array([b.threshold(polish=False) for b in blocks], dtype=object)
    if any(t is None for t in block_taus):
        return None
    block_taus = block_taus.astype(np.float64)

    def node_rho_at(t):
        return max([single_rho_at(t)] + [b.rho(t) for b in blocks])

    both = np.concatenate([taus, block_taus])
    i = int(np.argmin(both))
    t_node = float(both[i])
    j = i - taus.size if i >= taus.size else None  # a component of several nodes binds
    if j is not None:
        polished = blocks[j].threshold()
        if polished is None:
            return None
        block_taus[j] = t_node = polished
    # the closed form (a small, well-separated eigenproblem's root) is a few roundings from
    # its value
    d = max(0.5 * tol, 64.0 * float(np.finfo(np.float64).eps))
    lo, hi = t_node * (1.0 - d), t_node * (1.0 + d)
    if j is not None:  # a block's root: as far as its radius's rounding resolves it
        resolved = blocks[j].bracket(t_node, d)
        if resolved is None:
            return None
        lo, hi = resolved
    sub = None
    keep = ()
    t_source = np.inf
    if root.size > 1:
        ks, sub_edges = source_edges(prm.edges, root)
        keep = tuple(int(k) for k in ks)
        g = Graph(root.size, sub_edges, weights=prm.w[ks])
        sub = MarkovModel(g, p=prm.p[ks], q=prm.q[ks]) if markov else IIDModel(g, prm.q[ks])
        rr = tau_dagger(sub, tol=tol, **kw)
        t_source = float(rr.tau)
        lo, hi = min(lo, rr.bracket[0]), min(hi, rr.bracket[1])
        sub_core = make_core(host_params(sub, "tau_dagger"))

    def rho(t):
        r = node_rho_at(t)
        return r if sub is None else max(r, _core_radius(sub_core, t).rho)

    if not rho(lo) < 1.0 <= rho(hi):
        return None
    why = (
        f"the network is not strongly connected: rho(T_tau) is the largest of its source "
        f"component's ({root.size} node{'s' if root.size > 1 else ''}) and of the blocks "
        "downstream: E[(1 - tau S_i)^2] of each single node (S_i: node i's weighted on "
        "in-edges; Markov: on the chains of its in-edges)"
        + (", X -> E[W_CC X W_CC'] of each component C of several nodes" if blocks else "")
    )
    if sub is None or t_node <= rr.tau:
        tau, method, which = t_node, "components", (i if j is None else None)
        evals, iters, resid = 0, 0, 0.0
        if j is not None:
            rmethod = "block eigenproblem"
            c = blocks[j].nodes
            note = (
                f"{why}; the component of nodes {', '.join(str(int(v)) for v in c[:8])}"
                f"{', ...' if c.size > 8 else ''} ({c.size} nodes) sets the threshold, the "
                "first root of its block's eigenproblem"
            )
        else:
            node = int(others[i])
            rmethod = "node eigenproblem" if markov else "closed form"
            how = "the first root of its block's eigenproblem" if markov else "2 E[S_i] / E[S_i^2]"
            note = f"{why}; node {node} sets the threshold, {how}"
    else:
        tau, method, rmethod, which = rr.tau, rr.method, rr.radius_method, None
        evals, iters, resid = rr.evaluations, rr.iterations, rr.residual
        note = "; ".join(x for x in (f"{why}; the source component sets it", rr.note) if x)
    res = ThresholdResult(
        float(tau),
        (float(lo), float(hi)),
        (rho(lo), rho(hi)),
        method,
        rmethod,
        evals,
        iters,
        resid,
        True,  # each block is below 1 on an interval (0, its threshold)
        (),
        note,
        time.perf_counter() - t0,
    )
    return _BlockSolve(
        res, which, np.asarray(taus, np.float64), t_source, ins, keep, block_taus,
        j if method == "components" else None,
    )  # fmt: skip


def _unscaled(res: ThresholdResult, e: int) -> ThresholdResult:
    if not e:
        return res
    with np.errstate(under="ignore"):  # a threshold below 2^-1022 keeps its subnormal digits
        return _unscaled_by(res, e)


def _unscaled_by(res: ThresholdResult, e: int) -> ThresholdResult:
    tau = float(np.ldexp(res.tau, -e))
    if not (np.isfinite(tau) and tau > 0.0):
        raise InputError(
            f"the edge weights (largest 2^{e}) put the threshold at {res.tau:.6g} * 2^{-e}, "
            "outside the float64 range: divide the weights by a common factor (the threshold "
            "scales as 1 / weight)"
        )
    import dataclasses

    def scale(t):
        return float(np.ldexp(t, -e))

    note = f"weights divided by 2^{e} for the solve (the threshold scales as 1 / weight)"
    return dataclasses.replace(
        res,
        tau=tau,
        bracket=(scale(res.bracket[0]), scale(res.bracket[1])),
        scan=tuple((scale(t), r) for t, r in res.scan),
        note="; ".join(x for x in (res.note, note) if x),
    )


def tilde_tau_dagger(model, **kwargs) -> ThresholdResult:
    """`tilde_tau_dagger` of a `MarkovModel` (Theorem 3): `tau_dagger` with a check that the
    model is a `MarkovModel`. Deprecated as `jaxcons.tilde_tau_dagger`: `jaxcons.tau_dagger`
    gives the threshold of either model.

    >>> import jaxcons as jc
    >>> round(jc.tau_dagger(jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9)).tau, 4)
    1.0531
    """

    if not isinstance(model, MarkovModel):
        raise ModelError(
            "tilde_tau_dagger is the Markov threshold: pass a MarkovModel "
            "(use tau_dagger for the i.i.d. model)"
        )
    return tau_dagger(model, **kwargs)


def tau_dagger_value(model, *, method: str = "auto", tol: float = 1e-12):
    """The threshold as a differentiable JAX scalar.

    The value comes from the host solver through `jax.pure_callback`; the derivative from the
    implicit function theorem on `rho(tau, theta) = 1` with the left/right Perron eigenvectors
    `U`, `V` of `T` at the root (`jax.custom_jvp`), never through the iterations:
    `d tau = - <U, (d_theta T) V> / <U, (d_tau T) V>`. Works with `jax.grad`, `jax.jacfwd`,
    `eqx.filter_grad` over the model (w.r.t. `q`, `p`, weights), `jit` and `vmap`.

    Under `method="auto"` the root is checked as in `tau_dagger` (a geneig root that fails the
    check is found again by brent). The derivative is NaN where float64 does not resolve it:
    where its values at the two ends of the threshold's bracket differ by more than
    `GRAD_RTOL` (an edge's `q` or weight close to 0; a multiple eigenvalue at the root, where
    the threshold is not differentiable). A solver error is raised as itself when the call
    runs eagerly (under the caller's `jax.jit`, as JAX's error).

    Needs float64 (`Float64RequiredError` otherwise).

    >>> import jax, jaxcons as jc
    >>> with jax.enable_x64(True):
    ...     d = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(jc.paper4(), q)))(0.5)
    ...     negative = bool(d < 0)  # more reliable links lower the threshold
    >>> negative
    True
    """

    require_x64("tau_dagger_value")
    _check_options(method, tol)
    core, n, edges, w, q, p = model_arrays(model)
    require_spanning_tree(model.graph, "the mean-square threshold")
    _check_derivative_size(core, n, edges, method, "tau_dagger_value")
    with host_errors():
        return block(
            _tau_dagger_jit(w, q, p, core=core, n=n, edges=edges, method=method, tol=float(tol))
        )


#: The implicit derivative is given where its values at the two ends of the threshold's bracket
#: agree to this relative accuracy (plus `GRAD_ATOL` times `tau` and the tangent's size, for
#: a derivative of 0); elsewhere it is NaN (`threshold_gradient` raises `SolverError`).
GRAD_RTOL = 1e-3
GRAD_ATOL = 1e-9


@functools.partial(jax.jit, static_argnames=("core", "n", "edges", "method", "tol"))
def _tau_dagger_jit(w, q, p, *, core, n, edges, method, tol):
    return _tau_dagger_fn(core, n, edges, method, tol)(w, q, p)


def _check_derivative_size(core_cls, n, edges, method, what) -> None:
    """Refuse a structure whose differentiable threshold does not fit: the whole operator's
    working copies, or, taken block by block (`block_split`), the source component's."""
    split = block_split(core_cls, n, edges, method)
    if split is not None:
        n, edges = split[0].size, source_edges(edges, split[0])[1]
        if n == 1:
            return
    core_cls.check_size(n, len(edges), threshold_copies(core_cls, method), None, what)


@functools.lru_cache(maxsize=64)
def block_split(core_cls, n: int, edges: tuple, method: str):
    """`(root, single nodes, components of several nodes)` where the differentiable threshold
    of this structure is taken block by block (`method="auto"`: `structural_split`, else
    `grounded_split`), else `None`."""
    if method != "auto" or core_cls not in (IIDCore, MarkovCore):
        return None
    markov = core_cls is MarkovCore
    split = structural_split(n, edges, markov)
    if split is not None:
        return split[0], split[1], ()
    return grounded_split(n, edges, markov)


def _split_solve(prm, split, **kw) -> _BlockSolve | None:
    """`_components_solve` on a `block_split` (its components of several nodes' blocks built
    at `prm`'s parameters)."""
    root, others, comps = split
    blocks = tuple(grounded_block(prm.n, prm.edges, prm.w, prm.q, prm.p, c) for c in comps)
    if any(b is None for b in blocks):
        return None
    return _components_solve(prm, root, others, blocks=blocks, **kw)


def _block_solve(core_cls, n, edges, split, tol, w, q, p) -> _BlockSolve:
    prm = params_from_arrays(
        core_cls, n, edges, np.asarray(w, np.float64), np.asarray(q, np.float64),
        np.asarray(p, np.float64) if core_cls.uses_p else None,
    )  # fmt: skip
    solved = _split_solve(
        prm, split, tol=tol, scan=None, radius_method="auto", radius_tol=1e-13, verify=None,
        max_bytes=None, progress=None,
    )  # fmt: skip
    if solved is None:
        raise SolverError(
            "the threshold of a downstream block was not confirmed (a chain close to "
            "reducible, or a root float64 does not resolve: an edge's p or q close to 0); its "
            "derivative needs the whole operator: pass method='newton'"
        )
    return solved


def _components_fn(core_cls, n, edges, split, tol):
    """The `custom_jvp` threshold function of a structure taken block by block
    (`block_split`): the value from `_components_solve`; the derivative that of the block
    setting the threshold (a node's closed form or its small block's Perron pair, computed on
    the host; the source component's own `_tau_dagger_fn`), NaN where another block reaches
    its threshold inside the bracket (`_BlockSolve.tied`: no derivative)."""
    import jax.numpy as jnp

    root, others, comps = split
    E = len(edges)
    markov = core_cls is MarkovCore
    dst = np.array([b for _, b in edges], np.int64)
    ins = [np.flatnonzero(dst == v) for v in others]
    keep, sub_edges = source_edges(edges, root)
    sub_f = None
    if root.size > 1:
        sub_f = _tau_dagger_fn(core_cls, int(root.size), sub_edges, "auto", tol)

    def _tau(w, q, p):
        return (_block_solve(core_cls, n, edges, split, tol, w, q, p).result.tau,)

    def _which(w, q, p):
        # -1: the source component; a node's index in `others`; past them, a component's
        s = _block_solve(core_cls, n, edges, split, tol, w, q, p)
        if s.block is not None:
            which = float(len(others) + s.block)
        else:
            which = -1.0 if s.node is None else float(s.node)
        return (s.result.tau, which, float(s.tied))

    def _node_gradient(w, q, p, which, tau):
        g = np.zeros((3, E))
        if int(which) >= len(others):
            x, g[0, x], g[1, x], g[2, x] = grounded_block_threshold_gradient(
                n, edges, w, q, p if markov else None, comps[int(which) - len(others)],
                float(tau),
            )  # fmt: skip
            return (g.ravel(),)
        x = ins[int(which)]
        if markov:
            g[0, x], g[1, x], g[2, x] = markov_node_threshold_gradient(
                np.asarray(w)[x], np.asarray(p)[x], np.asarray(q)[x], float(tau)
            )
        else:
            g[0, x], g[1, x] = node_threshold_gradient(np.asarray(w)[x], np.asarray(q)[x])
        return (g.ravel(),)

    @jax.custom_jvp
    def f(w, q, p):
        return host_call(_tau, ((),), w, q, p)[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        w, q, p = primals
        tau, which, tied = jax.lax.stop_gradient(host_call(_which, ((), (), ()), w, q, p))
        flat = jnp.concatenate([jnp.ravel(t) for t in tangents])

        def node(_):
            g = host_call(_node_gradient, ((3 * E,),), w, q, p, which, tau)[0]
            return jnp.dot(jax.lax.stop_gradient(g), flat)

        def source(_):
            sub = tuple(x[keep] for x in primals)
            return jax.jvp(sub_f, sub, tuple(t[keep] for t in tangents))[1]

        dt = node(None) if sub_f is None else jax.lax.cond(which < 0, source, node, None)
        return tau, dt * jnp.where(tied > 0, jnp.nan, 1.0)

    return f


@functools.lru_cache(maxsize=64)
def _tau_dagger_fn(core_cls, n, edges, method, tol):
    """The `custom_jvp` threshold function for one structure (cached: no retracing)."""
    import jax.numpy as jnp

    split = block_split(core_cls, n, edges, method)
    if split is not None:
        return _components_fn(core_cls, n, edges, split, tol)
    shape = state_shape(core_cls, n, edges)
    T = jax_operator(core_cls, n, edges)
    opts = dict(
        method=method,
        tol=tol,
        bracket=None,
        scan=0,
        radius_method="auto",
        radius_tol=1e-13,
        verify=False,
    )
    # value and derivative at a verified root: under auto, a geneig root that fails its check
    # (an edge close to 0) is found again by brent, as in `tau_dagger`
    if method == "auto":
        opts["verify"] = None

    def _tau(w, q, p):
        core = host_core(core_cls, n, edges, w, q, p)
        return (_host_threshold(core, **opts)[0].tau,)

    def _pairs(w, q, p):
        """The root, its Perron pair, and the pairs at the bracket's ends (the root's own
        where the state is too large for a dense eigen-solve: then not checked)."""
        core = host_core(core_cls, n, edges, w, q, p)
        res, U, V = _host_threshold(core, want_vectors=True, **opts)
        lo, hi = res.bracket
        ends = [lo, hi, U, V, U, V]
        if int(np.prod(core.state_shape)) <= DENSE_MAX and np.isfinite(res.tau):
            for j, t_ in enumerate((lo, hi)):
                _, Ue, Ve = perron_pair(core, t_, method="dense")
                ends[2 + 2 * j], ends[3 + 2 * j] = Ue, Ve
        return (res.tau, U, V, *ends)

    @jax.custom_jvp
    def f(w, q, p):
        return host_call(_tau, ((),), w, q, p)[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        tau, U, V, lo, hi, Ulo, Vlo, Uhi, Vhi = jax.lax.stop_gradient(
            host_call(_pairs, ((), shape, shape, (), (), shape, shape, shape, shape), *primals)
        )
        w0, q0, p0 = primals

        def slope(U, V, t):
            def g(w, q, p, s):
                return jnp.vdot(U, T(w, q, p, s, V))

            _, d_theta = jax.jvp(lambda w, q, p: g(w, q, p, t), primals, tangents)
            _, d_tau = jax.jvp(lambda s: g(w0, q0, p0, s), (t,), (jnp.ones_like(t),))
            return -d_theta / d_tau

        def gradient(U, V, t):  # the whole gradient d tau / d theta of a pair (primal only)
            gth = jax.grad(lambda w, q, p: jnp.vdot(U, T(w, q, p, t, V)), argnums=(0, 1, 2))
            d_tau = jax.grad(lambda s: jnp.vdot(U, T(w0, q0, p0, s, V)))(t)
            return jnp.concatenate([jnp.ravel(x) for x in gth(w0, q0, p0)]) / -d_tau

        # The gradient at the bracket's ends: where they differ, float64 does not resolve the
        # derivative (`GRAD_RTOL`): the root is known only to the bracket and the slope changes
        # fast across it (an edge close to 0: d rho / d tau = O(q)), or the eigenvalue at the
        # root is multiple (parts of the network reaching their thresholds at the same tau),
        # where the threshold has no derivative. Then it is NaN. (A factor of the primal
        # values only: the rule stays linear in the tangents, as reverse mode needs.)
        g_lo, g_hi = gradient(Ulo, Vlo, lo), gradient(Uhi, Vhi, hi)
        ok = jnp.all(
            jnp.abs(g_lo - g_hi)
            <= GRAD_RTOL * (jnp.abs(g_lo) + jnp.abs(g_hi)) + GRAD_ATOL * jnp.abs(tau)
        )
        return tau, slope(U, V, tau) * jax.lax.stop_gradient(jnp.where(ok, 1.0, jnp.nan))

    return f


# ------------------------------------------------------------------------- public gradient


class ThresholdGradient(AbstractResult):
    """The mean-square threshold and its derivatives with respect to every parameter.

    **Attributes:**

    - `tau`: the threshold (`tau_dagger`, or `tilde_tau_dagger` for a Markov model), a float.
    - `d_q`: shape `(E,)`, `d tau / d q_e` (i.i.d.: on-probabilities; Markov: recovery).
    - `d_p`: shape `(E,)`, `d tau / d p_e` (Markov failure probabilities), or `None` for a model
      without `p`.
    - `d_weights`: shape `(E,)`, `d tau / d a_e` (edge weights).

    For a scalar parameter shared by all edges, the derivative with respect to it is the sum
    of the per-edge entries (`d_q.sum()`).
    """

    tau: float
    d_q: np.ndarray
    d_p: np.ndarray | None
    d_weights: np.ndarray

    def to_dict(self) -> dict:
        return {
            "tau": self.tau,
            "d_q": self.d_q.tolist(),
            "d_p": None if self.d_p is None else self.d_p.tolist(),
            "d_weights": self.d_weights.tolist(),
        }

    def columns(self) -> dict[str, np.ndarray]:
        """One row per edge: `edge` (its index), `d_q`, `d_weights`, and `d_p` for a Markov
        model."""
        cols = {"edge": np.arange(len(self.d_q)), "d_q": np.asarray(self.d_q, np.float64)}
        if self.d_p is not None:
            cols["d_p"] = np.asarray(self.d_p, np.float64)
        cols["d_weights"] = np.asarray(self.d_weights, np.float64)
        return cols


VARIANTS = ("plain", "exp")


def threshold_gradient(model, *, variant: str = "plain", method: str = "auto") -> ThresholdGradient:
    """The threshold of `model` and its gradient w.r.t. `q`, `p` and the edge weights.

    The derivative is the implicit one (`d tau = - <U, (d_theta T) V> / <U, (d_tau T) V>` with
    the left/right Perron eigenvectors at the root, as in `tau_dagger_value`), never through the
    solver's iterations. Runs in a scoped `jax.enable_x64(True)`; no global setting is changed.
    On a network that `tau_dagger` takes block by block (`method="auto"`; see there), it is the
    derivative of the block that sets the threshold, which is all that is formed: zero in
    every edge outside that block.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` with concrete parameters, whose graph has a
      directed spanning tree.
    - `variant`: `"plain"` (default): the threshold on the step size `tau`. `"exp"` (Remark 1,
      continuous self-access, step `s = 1 - exp(-tau)`): the threshold on `tau`,
      `-log(1 - s_dagger)`, and its gradient (`inf` with zero gradient when `s_dagger >= 1`).
    - `method`: the threshold method (`"auto"`, `"geneig"`, `"newton"`, `"brent"`,
      `"bisect"`; see `tau_dagger`).

    **Returns:** a `ThresholdGradient` (`.tau`, `.d_q`, `.d_p`, `.d_weights`; per edge).

    **Raises:** `SolverError` where float64 does not resolve the derivative (see
    `tau_dagger_value`), saying why.

    >>> import jaxcons as jc
    >>> g = jc.threshold_gradient(jc.IIDModel(jc.paper4(), 0.5))
    >>> round(g.tau, 5), g.d_q.shape, g.d_p is None, bool(g.d_q.sum() < 0)
    (1.06886, (4,), True, True)
    """

    if variant not in VARIANTS:
        raise InputError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    _check_options(method, 1e-12)
    model = _analysis_model(model)
    w0, q0, p0 = model.analysis_leaves()
    has_p = p0 is not None
    arrs = [np.asarray(concrete_or_fail(x), np.float64) for x in (w0, q0)]
    p_arr = np.asarray(concrete_or_fail(p0), np.float64) if has_p else np.zeros_like(arrs[1])
    core_cls, n, edges = analysis_core(model), model.graph.n, tuple(model.graph.edges)
    require_spanning_tree(model.graph, "threshold_gradient")
    _check_derivative_size(core_cls, n, edges, method, "threshold_gradient")
    with jax.enable_x64(True):
        import jax.numpy as jnp

        args = tuple(jnp.asarray(a) for a in (arrs[0], arrs[1], p_arr))
        fn = _threshold_value_and_grad(core_cls, n, edges, method, variant)
        with host_errors():
            tau, (gw, gq, gp) = block(fn(*args))
        tau = float(tau)
        out = [np.asarray(g, np.float64) for g in (gw, gq, gp)]
    if not np.isfinite(tau):
        out = [np.zeros_like(g) for g in out]
    elif not all(np.all(np.isfinite(g)) for g in out):
        why = _no_derivative_cause(model, tau, method)
        raise SolverError(
            f"the threshold tau_dagger = {tau:.12g} has no derivative that float64 resolves: "
            f"the implicit derivative differs between the two ends of its bracket: {why}"
        )
    return ThresholdGradient(tau, out[1], out[2] if has_p else None, out[0])


def _no_derivative_cause(model, tau: float, method: str = "auto") -> str:
    """Why the implicit derivative at `tau` is not resolved: several eigenvalues of `T_tau` at
    `rho` (a multiple or defective one: no derivative), else the root's resolution (an edge
    close to 0); both where the dense matrix is too large to tell."""
    multiple = (
        "the eigenvalue at the root is multiple or defective (parts of the network reach "
        "their thresholds at the same tau, as on a directed path of equal weights), where the "
        "threshold is not differentiable"
    )
    resolution = (
        "the root is known only to its bracket (an edge's q or weight close to 0) and the "
        "slope changes fast across it"
    )
    prm, e = weight_rescaled(host_params(model, "threshold_gradient"))
    split = block_split(prm.core, prm.n, prm.edges, method)
    if split is not None:
        solved = _split_solve(prm, split, tol=1e-12)
        if solved is not None and solved.tied:
            return multiple
        if solved is not None and (solved.node is not None or solved.block is not None):
            return resolution
    core = make_core(prm)
    if not hasattr(core, "dense") or int(np.prod(core.state_shape)) > DENSE_MAX:
        return f"{resolution}; or {multiple}"
    ev = np.abs(np.linalg.eigvals(core.dense(float(np.ldexp(tau, e)))))
    top = float(ev.max())
    return multiple if int(np.sum(ev >= top * (1.0 - 1e-4))) >= 2 else resolution


@functools.lru_cache(maxsize=64)
def _threshold_value_and_grad(core_cls, n, edges, method, variant):
    """`(w, q, p) -> (tau, (d_w, d_q, d_p))` for one structure, jitted and cached: run eagerly,
    the derivative's operations were each compiled on their own (over a hundred small programs,
    several seconds, on the first call). Called under `jax.enable_x64(True)`."""
    import jax.numpy as jnp

    f = _tau_dagger_fn(core_cls, n, edges, method, 1e-12)

    def value(w, q, p):
        s = f(w, q, p)
        if variant == "plain":
            return s
        return jnp.where(s < 1.0, -jnp.log1p(-jnp.minimum(s, 0.5 + 0.5 * s)), jnp.inf)

    return jax.jit(jax.value_and_grad(value, argnums=(0, 1, 2)))


def concrete_or_fail(x):
    c = concrete(x)
    if c is None:
        raise InputError(
            "threshold_gradient needs concrete parameters (it differentiates itself); inside "
            "jit/grad use tau_dagger_value"
        )
    return c
