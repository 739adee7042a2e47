"""The mean-square thresholds `tau_dagger` (i.i.d., Theorem 2) and `tilde_tau_dagger` (Markov,
Theorem 3): roots of `rho(T_tau) = 1`, and their derivatives by implicit differentiation.

Methods:

- `"geneig"` (i.i.d. only, the default there): `tau_dagger = 1 / rho(A^{-1} B)` (MATH.md), with
  one real Schur factorisation of `V' Lq V` reused for every Lyapunov solve (Bartels–Stewart,
  blocked) and Arnoldi on `A^{-1} B`. No bisection.
- `"brent"` (the default for Markov): a smooth, safeguarded root finder (secant / inverse
  quadratic interpolation with bisection fallback, `scipy.optimize.brentq`) on `rho(tau) - 1`,
  each `rho` warm-started from the previous eigenvector.
- `"bisect"`: plain bisection on `rho(tau) - 1`.

Bracket: `rho(0) = 1` is degenerate, so the search starts at `0.5 / max_i indeg_i` (where every
`W(k)` is row stochastic, Lemma 1) and halves until `rho < 1`, then doubles until `rho >= 1`.
A scan over `(0, 2 tau*]` then checks that `rho - 1` changes sign once (for the i.i.d. model
the stable set is provably an interval `(0, tau_dagger)`: the LMI is convex in `tau` and holds at
`tau = 0`; for the Markov model this is checked, not assumed). Mean-square consensus holds iff
`tau < tau_dagger` (at `tau_dagger` itself `rho = 1`, MATH.md).

Float policy: the solvers run on the host in NumPy/SciPy float64 whatever `jax_enable_x64`
says (model parameters are read as float64; a model built with x64 off carries float32-rounded
parameters). `tau_dagger_value`, the differentiable JAX entry point, needs float64 enabled
(globally or with `with jax.enable_x64(True):`) and raises `Float64RequiredError` otherwise.
"""

from __future__ import annotations

import functools
import time

import equinox as eqx
import jax
import numpy as np

from .._errors import InputError, ModelError
from .operators import GenEigIID, host_params, make_core
from .radius import (
    DENSE_MAX,
    DENSE_MAX_MARKOV,
    SOLVER_COPIES,
    _core_radius,
    check_memory,
    host_core,
    jax_operator,
    model_arrays,
    solve_radius,
    state_shape,
)

THRESHOLD_METHODS = ("auto", "geneig", "brent", "bisect")


class ThresholdResult(eqx.Module):
    """A mean-square threshold with its provenance.

    **Attributes:**

    - `tau`: the threshold (`tau_dagger` or `tilde_tau_dagger`).
    - `bracket`: `(lo, hi)` with `rho(lo) < 1 <= rho(hi)` (geneig: from the eigenvalue residual).
    - `rho_at_bracket`: `(rho(lo), rho(hi))`, or `(nan, nan)` when not evaluated (geneig on
      large graphs; pass `verify=True`).
    - `method`: `"geneig"`, `"brent"` or `"bisect"`; `radius_method`: how each `rho` was found.
    - `evaluations`: spectral-radius evaluations (geneig: 1, the eigenproblem of `A^{-1} B`).
    - `iterations`: operator applications in total; `residual`: of the last eigenproblem.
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
        r = _core_radius(
            self.core, tau, method=self.method, tol=self.tol, want_vector=True, v0=self.v
        )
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


def _auto_bracket(f: _RhoFunction, start: float):
    lo = start
    for _ in range(60):
        if f(lo) < 0:
            break
        lo /= 2.0
    else:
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


def _scan(f: _RhoFunction, tau, points: int):
    grid = [t for t in np.linspace(0.0, 2.0 * tau, points + 2)[1:-1] if abs(t - tau) > 0.02 * tau]
    pairs = tuple((float(t), float(f.rho(t, record=False))) for t in grid)
    every = sorted(set(pairs) | set(f.records))
    bad = [(t, r) for t, r in every if (t < tau and r >= 1.0) or (t > tau and r < 1.0)]
    note = ""
    if bad:
        note = (
            "non-monotone crossing: rho(tau) - 1 has the wrong sign at "
            + ", ".join(f"tau={t:.6g} (rho={r:.6g})" for t, r in bad[:5])
            + f"; {tau:.10g} is a root of rho = 1 but the stable set is not the interval "
            "(0, tau)"
        )
    return pairs, not bad, note


def _host_threshold(
    core, *, method, tol, bracket, scan, radius_method, radius_tol, verify, want_vectors=False
):
    """Returns `(ThresholdResult, U, V)`: left/right Perron vectors of `T_tau*` when
    `want_vectors` (else `None`; geneig returns `V` always, it comes with the eigenproblem)."""
    t0 = time.perf_counter()
    if method == "auto":
        method = "geneig" if core.kind == "iid" else "brent"
    if method == "geneig" and core.kind != "iid":
        raise InputError(
            "method='geneig' (tau = 1/rho(A^-1 B)) is for the i.i.d. model only; "
            "use 'brent' or 'bisect' for the Markov model"
        )
    U = V = None
    if method == "geneig":
        ge = GenEigIID(core)
        size = int(np.prod(ge.state_shape))
        rm = radius_method
        if rm == "auto":
            rm = "dense" if size <= 64 else "arnoldi"
        dfn = (lambda: _dense_from_apply(ge.apply, ge.state_shape)) if rm == "dense" else None
        r = solve_radius(
            ge.apply,
            ge.state_shape,
            ge.start(),
            method=rm,
            tol=radius_tol,
            dense_fn=dfn,
            want_vector=True,
        )
        mu = r.rho
        tau = 1.0 / mu
        delta = max(tol, 10.0 * r.residual)
        lo, hi = tau * (1.0 - delta), tau * (1.0 + delta)
        if verify is None:
            verify = core.n <= 40
        rlo = rhi = float("nan")
        note = ""
        if verify:
            rlo = _core_radius(core, lo, tol=radius_tol).rho
            rhi = _core_radius(core, hi, tol=radius_tol).rho
            if not (rlo < 1.0 <= rhi):
                note = (
                    f"verification failed: rho({lo:.12g}) = {rlo:.15g}, "
                    f"rho({hi:.12g}) = {rhi:.15g} do not straddle 1"
                )
        mono, pairs = None, ()
        if scan:
            f = _RhoFunction(core, "auto", radius_tol)
            pairs, mono, snote = _scan(f, tau, scan)
            note = "; ".join(x for x in (note, snote) if x)
        iters = r.iterations
        V = ge.to_full(r.vector)  # the right Perron vector comes with the eigenproblem
        if want_vectors:
            dfa = (lambda: _dense_from_apply(ge.adjoint, ge.state_shape)) if rm == "dense" else None
            l = solve_radius(
                ge.adjoint,
                ge.state_shape,
                ge.start(),
                method=rm,
                tol=radius_tol,
                dense_fn=dfa,
                want_vector=True,
            )
            U = ge.to_full(l.vector)
            iters += l.iterations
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
        rm = (
            "dense"
            if size <= (DENSE_MAX if core.kind == "iid" else DENSE_MAX_MARKOV)
            else "arnoldi"
        )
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

        tau = brentq(f, lo, hi, xtol=tol * hi, rtol=8.9e-16, maxiter=200)
    else:
        raise InputError(f"method must be one of {', '.join(THRESHOLD_METHODS)}, got {method!r}")
    (blo, bhi), (rlo, rhi) = _tight_bracket(f.records, tau)
    if scan is None:
        scan = 4
    pairs, mono, note = ((), None, "")
    if scan:
        pairs, mono, note = _scan(f, tau, scan)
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
) -> ThresholdResult:
    """The mean-square threshold: `tau_dagger` (i.i.d.) or `tilde_tau_dagger` (Markov).

    Mean-square consensus iff `tau < tau_dagger` (Theorems 2, 3; strict, see MATH.md).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` whose graph has a directed spanning tree (else
      `SpanningTreeError`, naming the unreached nodes).
    - `method`: `"auto"` (geneig for i.i.d., brent for Markov), `"geneig"`, `"brent"`, `"bisect"`.
    - `tol`: relative width of the final bracket.
    - `bracket`: optional `(lo, hi)` with `rho(lo) < 1 <= rho(hi)`; found automatically otherwise.
    - `scan`: number of extra points for the monotonicity scan over `(0, 2 tau]` (default 4
      for the root finders, 0 for geneig).
    - `radius_method`: how each `rho` is computed (`"auto"`: dense when tiny, else Arnoldi).
    - `verify`: geneig: also evaluate `rho` at both ends of the bracket (default: `n <= 40`).
    - `max_bytes`: Markov memory cap; refused before any work if the state does not fit.

    **Returns:** a `ThresholdResult` (`.tau`, `.bracket`, `.rho_at_bracket`, `.method`, ...).

    >>> import jaxcons as jc
    >>> round(jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5)).tau, 5)
    1.06886
    """
    _check_options(method, tol)
    model.graph.require_spanning_tree("the mean-square threshold")
    core = make_core(host_params(model, "tau_dagger"))
    check_memory(core, max_bytes, "the Markov threshold")
    res, _, _ = _host_threshold(
        core,
        method=method,
        tol=tol,
        bracket=bracket,
        scan=scan,
        radius_method=radius_method,
        radius_tol=radius_tol,
        verify=verify,
    )
    return res


def tilde_tau_dagger(model, **kwargs) -> ThresholdResult:
    """`tilde_tau_dagger` of a `MarkovModel` (Theorem 3); see `tau_dagger` for the options.

    >>> import jaxcons as jc
    >>> round(jc.tilde_tau_dagger(jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9)).tau, 4)
    1.0531
    """
    if getattr(model, "kind", None) != "markov":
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

    Needs float64 (`Float64RequiredError` otherwise).

    >>> import jax, jaxcons as jc
    >>> with jax.enable_x64(True):
    ...     d = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(jc.paper4(), q)))(0.5)
    ...     negative = bool(d < 0)  # more reliable links lower the threshold
    >>> negative
    True
    """
    from .errors import require_x64

    require_x64("tau_dagger_value")
    _check_options(method, tol)
    model.graph.require_spanning_tree("the mean-square threshold")
    kind, n, edges, w, q, p = model_arrays(model)
    if kind == "markov":
        from .operators import check_markov_memory

        check_markov_memory(len(edges), n, SOLVER_COPIES, None, "tau_dagger_value")
    return _tau_dagger_jit(w, q, p, kind=kind, n=n, edges=edges, method=method, tol=float(tol))


@functools.partial(jax.jit, static_argnames=("kind", "n", "edges", "method", "tol"))
def _tau_dagger_jit(w, q, p, *, kind, n, edges, method, tol):
    return _tau_dagger_fn(kind, n, edges, method, tol)(w, q, p)


@functools.lru_cache(maxsize=64)
def _tau_dagger_fn(kind, n, edges, method, tol):
    """The `custom_jvp` threshold function for one structure (cached: no retracing)."""
    import jax.numpy as jnp

    shape = state_shape(kind, n, edges)
    T = jax_operator(kind, n, edges)
    f64 = jnp.float64
    sds = jax.ShapeDtypeStruct
    opts = dict(
        method=method,
        tol=tol,
        bracket=None,
        scan=0,
        radius_method="auto",
        radius_tol=1e-13,
        verify=False,
    )

    def _tau(w, q, p):
        core = host_core(kind, n, edges, w, q, p)
        return np.float64(_host_threshold(core, **opts)[0].tau)

    def _triple(w, q, p):
        core = host_core(kind, n, edges, w, q, p)
        res, U, V = _host_threshold(core, want_vectors=True, **opts)
        return np.float64(res.tau), U.astype(np.float64), V.astype(np.float64)

    @jax.custom_jvp
    def f(w, q, p):
        return jax.pure_callback(_tau, sds((), f64), w, q, p, vmap_method="sequential")

    @f.defjvp
    def f_jvp(primals, tangents):
        tau, U, V = jax.pure_callback(
            _triple,
            (sds((), f64), sds(shape, f64), sds(shape, f64)),
            *primals,
            vmap_method="sequential",
        )
        U, V = jax.lax.stop_gradient(U), jax.lax.stop_gradient(V)
        t = jax.lax.stop_gradient(tau)
        w0, q0, p0 = primals

        def g(w, q, p, s):
            return jnp.vdot(U, T(w, q, p, s, V))

        _, d_theta = jax.jvp(lambda w, q, p: g(w, q, p, t), primals, tangents)
        _, d_tau = jax.jvp(lambda s: g(w0, q0, p0, s), (t,), (jnp.ones_like(t),))
        return tau, -d_theta / d_tau

    return f
