"""The almost-sure threshold `tau_as`: where the top Lyapunov exponent changes sign.

`lambda(tau)` is estimated on grids of `tau` with common random numbers (the same seed at every
`tau`, all values in one pass: `lyapunov_scan`), so the estimated curve is smooth and its errors
are strongly correlated across `tau`. A coarse grid brackets the first sign change from `-` to
`+`; finer grids inside the bracket narrow it; a weighted linear fit of `lambda` on the last grid
gives the root. The interval is the set of `tau` where the confidence interval of `lambda(tau)`
contains 0 (test inversion): `[tau_lo, tau_hi]` solve `lambda(tau) + z se(tau) = 0` and
`lambda(tau) - z se(tau) = 0` on the fitted line.

Jensen's inequality `2 lambda(tau) <= log rho(T_tau)` (docs/theory/almost-sure.md) is checked at
every evaluated `tau` where the mean-square spectral radius is available (`jaxcons._spectral`),
as a diagnostic; it implies `tau_as >= tau_dagger`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from .._errors import InputError, SolverError
from .._graph import require_spanning_tree
from .._results import AbstractResult
from .._spectral import spectral_radius, tau_dagger
from .bounds import tau_indegree
from .lyapunov import Z95, lyapunov_scan


# ------------------------------------------------------------- bridge to the mean-square module
def spectral_radius_or_none(model, tau: float) -> tuple[float | None, str]:
    """`(rho(T_tau), "")` from `jaxcons._spectral`, or `(None, why)` where it is unavailable."""
    res, why = radius_result_or_none(model, tau)
    return (None, why) if res is None else (float(res.rho), "")


def radius_result_or_none(model, tau: float):
    """`(SpectralRadius, "")` (its `.rounding` included), or `(None, why)`."""
    try:
        res = spectral_radius(model, float(tau))
    except (ValueError, MemoryError, SolverError) as exc:  # e.g. too large for the state
        return None, f"rho not computed: {exc}"
    return res, ""


def tau_dagger_or_none(model) -> tuple[float | None, str]:
    """`(tau_dagger, "")` from `jaxcons._spectral`, or `(None, why)`."""
    td, _, why = tau_dagger_bracket_or_none(model)
    return td, why


def tau_dagger_bracket_or_none(model) -> tuple[float | None, tuple[float, float] | None, str]:
    """`(tau_dagger, (lo, hi), "")`: the threshold and the solver's bracket, `rho(lo) < 1 <=
    rho(hi)` (the side of `tau_dagger` is not decided strictly inside it); or
    `(None, None, why)`."""

    try:
        res = tau_dagger(model)
    except (ValueError, MemoryError, SolverError) as exc:
        return None, None, f"tau_dagger not computed: {exc}"
    lo, hi = (float(v) for v in res.bracket)
    return float(res.tau), (min(lo, hi), max(lo, hi)), ""


# ------------------------------------------------------------------------------------ result
class TauAsResult(AbstractResult):
    """The almost-sure threshold with its interval and the evidence behind it.

    **Attributes:**

    - `tau_as`: the estimated root of `lambda(tau)` (first sign change from `-` to `+`).
    - `tau_as_lo`, `tau_as_hi`: where the `z`-interval of `lambda` contains 0 (default 95%).
    - `slope`: `d lambda / d tau` at the root (from the fit).
    - `taus`, `lyapunov`, `se`: every evaluated point, shape `(M,)`, in evaluation order.
    - `fit_taus`: the points of the final fit.
    - `jensen`: a list of `{tau, two_lambda, log_rho, holds}` where `rho` was available (`holds`:
      `2 lambda <= log rho + 3 * 2 se`), else empty; `jensen_note` says why it is empty.
    - `tau_dagger`: the mean-square threshold if available (`tau_as >= tau_dagger` by Jensen).
    - `sign_changes`: sign changes seen on the coarse grid (more than 1: `lambda` is not monotone
      there and `tau_as` is the first).
    - `seconds`: wall time; `paths`, `steps`, `burn_in`, `seed`, `z`: settings.
    - `variant`: `"plain"` or `"exp"` (Remark 1: step size `s = 1 - exp(-tau)`); every `tau`
      above (`tau_as`, `taus`, `tau_dagger`) is a sampling interval of this variant.
    - `note`: `""`, or why there is no almost-sure boundary: with `variant="exp"` every step
      size is below 1, and where a certificate (Lemma 1, or `rho(T_s) < 1` for all `s < 1`)
      gives consensus for every `s < 1`, `tau_as = tau_as_lo = tau_as_hi = inf` and nothing was
      estimated.
    """

    tau_as: float
    tau_as_lo: float
    tau_as_hi: float
    slope: float
    taus: np.ndarray
    lyapunov: np.ndarray
    se: np.ndarray
    fit_taus: np.ndarray
    jensen: list
    jensen_note: str
    tau_dagger: float | None
    sign_changes: int
    seconds: float
    paths: int
    steps: int
    burn_in: int
    seed: int
    z: float
    variant: str = "plain"
    note: str = ""

    def to_dict(self) -> dict:
        return {
            "tau_as": self.tau_as,
            "tau_as_lo": self.tau_as_lo,
            "tau_as_hi": self.tau_as_hi,
            "slope": self.slope,
            "tau_dagger": self.tau_dagger,
            "sign_changes": self.sign_changes,
            "scan": {
                "tau": self.taus.tolist(),
                "lyapunov": self.lyapunov.tolist(),
                "se": self.se.tolist(),
            },
            "fit_tau": self.fit_taus.tolist(),
            "jensen": self.jensen,
            "jensen_note": self.jensen_note,
            "seconds": self.seconds,
            "paths": self.paths,
            "steps": self.steps,
            "burn_in": self.burn_in,
            "seed": self.seed,
            "z": self.z,
            "variant": self.variant,
            "note": self.note,
        }

    def columns(self) -> dict[str, np.ndarray]:
        """The scan, one row per sampling interval: `tau`, `lyapunov`, `se`."""
        return {
            "tau": np.asarray(self.taus, np.float64),
            "lyapunov": np.asarray(self.lyapunov, np.float64),
            "se": np.asarray(self.se, np.float64),
        }


# ---------------------------------------------------------------------------------- search
def _first_crossing(lam: np.ndarray) -> tuple[int | None, int]:
    """Index `i` of the first `lam[i] < 0 <= lam[i+1]` (non-finite `-inf` counts as negative)."""
    neg = np.where(np.isnan(lam), False, lam < 0)
    changes = [i for i in range(len(lam) - 1) if neg[i] and not neg[i + 1]]
    return (changes[0] if changes else None), len(changes)


def _fit_root(taus, lam, se, z):
    """Weighted linear fit of `lam` on `taus` (finite points); root and CI-inversion interval."""
    ok = np.isfinite(lam) & np.isfinite(se)
    t, y, s = taus[ok], lam[ok], se[ok]
    if t.size < 2:
        raise InputError("tau_as: fewer than two finite Lyapunov estimates near the crossing")
    # a standard error of 0 (identical paths: q = 1) weighs as the most precise other point
    # (all 0: equal weights); 1 / 1e-300^2 overflowed to inf and the fit failed
    pos = s[s > 0]
    w = 1.0 / np.maximum(s, pos.min() if pos.size else 1.0) ** 2
    # the weighted fit in closed form about the weighted means: a least-squares solver's rank
    # cut-off dropped the slope where one point's error is at rounding level (a tau at which
    # every path has lambda = 0 exactly) and its weight dwarfs the others'
    w = w / w.max()
    t0 = float(np.average(t, weights=w))
    alpha = float(np.average(y, weights=w))
    sxx = float(np.sum(w * (t - t0) ** 2))
    beta = float(np.sum(w * (t - t0) * (y - alpha)) / sxx) if sxx > 0 else math.nan
    if not beta > 0:
        raise InputError(
            "tau_as: lambda(tau) is not increasing across the bracket (slope <= 0); widen "
            "tau_range or raise paths/steps"
        )
    root = t0 - alpha / beta
    # se(tau) near the root: linear interpolation of the per-point errors, and at least the
    # fit's lack of fit (the rms residual about the line), which the errors do not hold: a
    # curved lambda(tau) with tiny errors (q = 1: identical paths) gave a zero-width interval
    # beside the root
    order = np.argsort(t)
    se_at = float(np.interp(root, t[order], s[order]))
    if t.size > 2:
        resid = y - (alpha + beta * (t - t0))
        se_at = max(se_at, float(np.sqrt(np.sum(resid**2) / (t.size - 2))))
    return root, root - z * se_at / beta, root + z * se_at / beta, beta


def tau_as(
    model,
    *,
    tau_range: Sequence[float] | None = None,
    grid: int = 11,
    levels: int = 2,
    paths: int = 2000,
    steps: int = 2000,
    burn_in: int = 200,
    seed: int = 0,
    z: float = Z95,
    jensen: bool = True,
    chunk_size: int | None = None,
    dtype=jnp.float64,
    devices=None,
    max_doublings: int = 8,
    variant: str = "plain",
) -> TauAsResult:
    """Estimate the almost-sure threshold `tau_as` (root of the top Lyapunov exponent).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel`.
    - `tau_range`: `(lo, hi)` with `lambda(lo) < 0 < lambda(hi)`; default: `lo` is `tau_dagger`
      (or the in-degree bound where `tau_dagger` is unavailable), and `hi = 2 lo`, doubled until
      `lambda(hi) > 0` (at most `max_doublings` times).
    - `grid`: points per grid (`>= 3`); `levels`: refinements of the bracket after the first grid.
    - `paths`, `steps`, `burn_in`, `seed`, `chunk_size`, `dtype`, `devices`: as for
      `lyapunov_exponent` (the same seed at every `tau`: common random numbers).
    - `z`: normal quantile of the intervals (default 1.96: 95%).
    - `jensen`: check `2 lambda <= log rho` at the evaluated points when `rho` is available.
    - `variant`: `"plain"` (default) or `"exp"`: Remark 1's step size `s = 1 - exp(-tau) < 1`.
      The search then runs on `tau` with that step size; `tau_range` and the result are
      sampling intervals. Where every `s < 1` is certified to give consensus (`1 <= 1/max
      indeg`, or `1 <= tau_dagger` of the step size) there is no boundary: the result has
      `tau_as = inf` and says why in `note`, and no Lyapunov exponent is estimated.

    **Returns:** a `TauAsResult` (`tau_as`, `tau_as_lo`, `tau_as_hi`, the evaluated curve, ...).
    `tau_as` is the estimated root; it says nothing about `tau` outside the searched range.

    **Raises:** `SpanningTreeError` if the graph has no directed spanning tree; `InputError` if
    no sign change is found in the range.
    """
    t_start = time.perf_counter()
    require_spanning_tree(model.graph, "tau_as")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 3:
        raise InputError(f"grid must be an integer >= 3, got {grid!r}")
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 0:
        raise InputError(f"levels must be an integer >= 0, got {levels!r}")
    if not (isinstance(z, (int, float)) and math.isfinite(z) and z > 0):
        raise InputError(f"z must be a finite number > 0, got {z!r}")
    if variant not in ("plain", "exp"):
        raise InputError(f"variant must be 'plain' or 'exp', got {variant!r}")
    kw = dict(
        paths=paths,
        steps=steps,
        burn_in=burn_in,
        seed=seed,
        chunk_size=chunk_size,
        dtype=dtype,
        devices=devices,
    )
    settings = dict(paths=int(paths), steps=int(steps), burn_in=int(burn_in), seed=int(seed))
    td_s = tau_dagger_or_none(model)[0] if jensen or tau_range is None or variant == "exp" else None
    step = _step_of(variant)
    if variant == "exp":
        why = _no_exp_boundary(model, td_s)
        if why:  # every step size s = 1 - exp(-tau) < 1 is certified: nothing to estimate
            nothing = np.zeros(0)
            return TauAsResult(
                tau_as=math.inf, tau_as_lo=math.inf, tau_as_hi=math.inf, slope=math.nan,
                taus=nothing, lyapunov=nothing, se=nothing, fit_taus=nothing, jensen=[],
                jensen_note="no boundary: nothing estimated", tau_dagger=math.inf,
                sign_changes=0, seconds=time.perf_counter() - t_start, z=float(z),
                variant=variant, note=why, **settings,
            )  # fmt: skip
    # tau_dagger as a sampling interval of this variant (s = 1 - exp(-tau) < 1 for "exp")
    td = td_s if td_s is None or variant == "plain" else -math.log1p(-td_s)
    all_t, all_l, all_s = [], [], []

    def scan(ts):
        res = lyapunov_scan(model, np.asarray(ts, np.float64), variant=variant, **kw)
        all_t.extend(res.taus.tolist())
        all_l.extend(res.lyapunov.tolist())
        all_s.extend(res.se.tolist())
        return res

    if tau_range is not None:
        try:
            lo, hi = (float(v) for v in tau_range)
        except (TypeError, ValueError):
            raise InputError(f"tau_range must be a pair (lo, hi), got {tau_range!r}") from None
        if not (0 < lo < hi and math.isfinite(hi)):
            raise InputError(f"tau_range must satisfy 0 < lo < hi < inf, got ({lo:g}, {hi:g})")
        res = scan(np.linspace(lo, hi, grid))
        i, nchg = _first_crossing(res.lyapunov)
        if i is None:
            raise InputError(
                f"tau_as: lambda(tau) does not change sign from - to + on [{lo:g}, {hi:g}] "
                f"(lambda = {res.lyapunov[0]:.4g} .. {res.lyapunov[-1]:.4g}); widen tau_range"
            )
    else:
        if td is not None:
            lo = td
        else:  # below the in-degree bound consensus is certain (Lemma 1)
            ind = tau_indegree(model).value
            lo = ind if variant == "plain" else -math.log1p(-ind)  # ind < 1 here
        hi = 2.0 * lo
        below = td is not None  # lambda(tau_dagger) >= 0 gets one search from below it
        for _ in range(max_doublings + 1):
            res = scan(np.linspace(lo, hi, grid))
            i, nchg = _first_crossing(res.lyapunov)
            if i is not None:
                break
            if res.lyapunov[0] >= 0 and below:
                # 2 lambda <= log rho(T_tau) (Jensen) makes lambda(tau_dagger) <= 0, and < 0
                # below it: an estimate >= 0 at tau_dagger puts the root there (q = 1, where
                # the paths are deterministic, has tau_as = tau_dagger); search from below
                lo, hi, below = lo / 2.0, lo, False
                continue
            if res.lyapunov[0] >= 0:
                raise InputError(
                    f"tau_as: lambda({lo:g}) = {res.lyapunov[0]:.4g} >= 0 at the lower end of "
                    "the search; give tau_range explicitly"
                )
            lo, hi = hi, 2.0 * hi
        else:
            raise InputError(
                f"tau_as: lambda(tau) < 0 up to tau = {hi / 2:g}; no sign change found "
                "(give tau_range)"
            )
    taus = res.taus
    a, b = float(taus[i]), float(taus[i + 1])
    last = res
    for _ in range(levels):
        last = scan(np.linspace(a, b, grid))
        j, _ = _first_crossing(last.lyapunov)
        if j is None:  # the finer grid is all one sign: keep the bracket, stop refining
            break
        a, b = float(last.taus[j]), float(last.taus[j + 1])
    root, tlo, thi, beta = _fit_root(last.taus, last.lyapunov, last.se, float(z))

    checks, note = [], ""
    if jensen:
        pts = zip(last.taus.tolist(), last.lyapunov.tolist(), last.se.tolist(), strict=True)
        for t_, l_, s_ in pts:
            rho, why = spectral_radius_or_none(model, step(t_))
            if rho is None:
                note = why
                checks = []
                break
            logrho = math.log(rho) if rho > 0 else -math.inf
            two = 2 * l_
            checks.append(
                {
                    "tau": t_,
                    "two_lambda": two,
                    "log_rho": logrho,
                    "holds": bool(two <= logrho + 3 * 2 * s_),
                }
            )
    else:
        note = "not requested"
    return TauAsResult(
        tau_as=float(root),
        tau_as_lo=float(tlo),
        tau_as_hi=float(thi),
        slope=float(beta),
        taus=np.asarray(all_t),
        lyapunov=np.asarray(all_l),
        se=np.asarray(all_s),
        fit_taus=np.asarray(last.taus),
        jensen=checks,
        jensen_note=note,
        tau_dagger=td,
        sign_changes=int(nchg),
        seconds=time.perf_counter() - t_start,
        z=float(z),
        variant=variant,
        note="",
        **settings,
    )


def _step_of(variant: str):
    """`tau -> s`, the step size that multiplies `L(k)` (Remark 1 for `"exp"`)."""
    if variant == "exp":
        return lambda t: -math.expm1(-t)
    return lambda t: t


def _no_exp_boundary(model, td_s: float | None) -> str:
    """Why Remark 1's variant has no almost-sure boundary on `model` (`""`: it may have one).

    Its step sizes `s = 1 - exp(-tau)` fill `(0, 1)`. Consensus is certain for every `s < 1`
    when `1 <= 1/max indeg` (Lemma 1: every `W(k)` is stochastic with a positive diagonal), or
    when `1 <= tau_dagger` of the step size (`rho(T_s) < 1` for `s < tau_dagger` gives
    mean-square, hence almost-sure, consensus: Theorems 3(i)/6(i))."""
    ind = tau_indegree(model).value
    if ind >= 1.0:
        return (
            f"with the exp variant every step size s = 1 - exp(-tau) is below 1 <= 1/max indeg = "
            f"{ind:.6g}, so every W(k) is stochastic with a positive diagonal and consensus "
            "holds almost surely at every tau (Lemma 1): there is no almost-sure boundary"
        )
    if td_s is not None and td_s >= 1.0:
        return (
            f"with the exp variant every step size s = 1 - exp(-tau) is below 1 <= tau_dagger = "
            f"{td_s:.6g} (of the step size), so rho(T_s) < 1 and consensus holds in mean "
            "square, hence almost surely, at every tau (Theorems 3(i)/6(i)): there is no "
            "almost-sure boundary"
        )
    return ""
