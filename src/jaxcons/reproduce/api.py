"""The public analysis functions the experiments call, in one place.

Every experiment goes through these thin wrappers so that the reproduction uses the public
`jaxcons` API only and reads each result the same way. This module is part of the lazily loaded
`jaxcons.reproduce` subpackage: `jaxcons` is fully imported before it is.
"""

from __future__ import annotations

import inspect
import math

import numpy as np

import jaxcons as jc

#: The per-step series of a `SimulationResult` that the experiments keep (when present).
SERIES = ("k", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_nonfinite", "max_X2")
#: The estimator-related per-step series of a result (guided importance sampling and the
#: self-check against the exact second moment; see docs/theory/guided.md).
ESTIMATOR_SERIES = ("ess", "exact_d2", "exact_X2_lo", "exact_X2_hi", "z_d2")


def as_float(x) -> float:
    return float(np.asarray(x))


def finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------------- Monte Carlo
def has_guided() -> bool:
    """Whether this build's `jaxcons.simulate` takes `estimator=` (the guided estimator)."""
    return "estimator" in inspect.signature(jc.simulate).parameters


def simulate(
    model,
    tau,
    x0,
    *,
    paths: int,
    steps: int,
    seed: int,
    keep_paths: int = 0,
    float64: bool = False,
    estimator: str = "plain",
):
    """`jc.simulate` without a progress bar (float32 states unless `float64`), with the given
    `estimator` (`"plain"` or `"guided"`; the result's `estimator` field says which ran)."""
    import jax.numpy as jnp

    kw = {}
    if has_guided():
        kw["estimator"] = estimator
    elif estimator != "plain":
        raise NotImplementedError("this build of jaxcons.simulate has no guided estimator")
    return jc.simulate(
        model,
        tau,
        x0,
        paths=paths,
        steps=steps,
        seed=seed,
        keep_paths=keep_paths,
        progress=False,
        dtype=jnp.float64 if float64 else jnp.float32,
        **kw,
    )


def mc_series(res) -> dict:
    """The per-step series of a `SimulationResult` that the figures draw and the report cites:
    the moments, the estimator's name and, where the run computed them, the effective sample size,
    the exact columns and the self-check (`z_d2`, `first_untrusted_step`)."""
    out = {name: np.asarray(getattr(res, name)) for name in SERIES}
    out["paths"] = int(res.paths)
    out["estimator"] = str(getattr(res, "estimator", "plain"))
    for name in ESTIMATOR_SERIES:
        v = getattr(res, name, None)
        if v is not None:
            out[f"run_{name}"] = np.asarray(v, np.float64)
    fu = getattr(res, "first_untrusted_step", None)
    out["first_untrusted_step"] = None if fu is None else int(fu)
    out["warnings"] = list(res.warnings)
    return out


def outside_bracket(mean, lo, hi) -> int | None:
    """The first step `k` whose estimate `mean[k]` lies outside the exact bracket `[lo[k], hi[k]]`
    (a non-finite estimate counts as outside), or `None` if every step lies inside."""
    m, lo, hi = (np.asarray(a, np.float64) for a in (mean, lo, hi))
    bad = ~(np.isfinite(m) & (m >= lo) & (m <= hi))
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def moment_runs(
    model,
    tau,
    x0,
    *,
    steps: int,
    seed: int,
    plain_paths: int,
    guided_paths: int,
    keep_paths: int = 0,
    float64: bool = False,
    results: list | None = None,
) -> dict:
    """`E[X²(k)]` and `E||d(k)||²`, `k = 0..steps`, three ways: the guided estimator, plain Monte
    Carlo (beside it, to show the difference; it also keeps `keep_paths` real trajectories) and
    the exact second-moment recursion. `float64` applies to the plain run (its kept paths are
    drawn on a log scale, where float32 states round to 0); the guided run keeps float32 states
    (its statistics are float64 either way), which also lets runs that differ only in `tau`
    share one compilation.

    **Returns:** a dict with `tau`, `seed`, `rho`, `k`, `exact_d2`, `exact_X2_lo`, `exact_X2_hi`,
    `guided` and `plain` (each `mc_series` of its run, or `guided = None` where this build has no
    guided estimator), `kept_X` (`X(k)` of the kept plain paths, `(steps+1, keep)`, when kept),
    and the comparison with the exact bracket: `plain_outside_at` / `guided_outside_at` (the
    first `k` whose estimate of `E[X²(k)]` leaves `[E||d||²/N, 2 E||d||²]`, or `None`) and
    `guided_max_abs_z` (the largest `|mean_d2 - exact_d2| / se_d2` over `k >= 1`). The raw
    `SimulationResult`s are appended to `results` (guided first) when given.
    """
    ex = exact_d2(model, tau, x0, steps)
    run: dict = {"tau": tau, "seed": seed, "rho": rho(model, tau), **ex}
    plain = simulate(
        model,
        tau,
        x0,
        paths=plain_paths,
        steps=steps,
        seed=seed,
        keep_paths=keep_paths,
        float64=float64,
        estimator="plain",
    )
    run["k"] = np.asarray(plain.k)
    run["plain"] = mc_series(plain)
    if keep_paths:
        run["kept_X"] = kept_X(plain)
    guided = None
    if has_guided():
        guided = simulate(
            model,
            tau,
            x0,
            paths=guided_paths,
            steps=steps,
            seed=seed,
            estimator="guided",
        )
        run["guided"] = mc_series(guided)
    else:
        run["guided"] = None
    if results is not None:
        results.extend(r for r in (guided, plain) if r is not None)
    lo, hi = ex["exact_X2_lo"], ex["exact_X2_hi"]
    run["plain_outside_at"] = outside_bracket(run["plain"]["mean_X2"], lo, hi)
    if run["guided"] is not None:
        g = run["guided"]
        run["guided_outside_at"] = outside_bracket(g["mean_X2"], lo, hi)
        with np.errstate(divide="ignore", invalid="ignore"):  # se = 0 where no path varies
            z = (np.asarray(g["mean_d2"]) - ex["exact_d2"]) / np.asarray(g["se_d2"])
        run["guided_max_abs_z"] = float(np.nanmax(np.abs(z[1:]))) if z.size > 1 else 0.0
    else:
        run["guided_outside_at"] = run["guided_max_abs_z"] = None
    return run


def best(run: dict) -> dict:
    """The series a figure or table leads with: the guided one where it ran, else the plain."""
    return run["guided"] if run.get("guided") is not None else run["plain"]


def kept_X(res) -> np.ndarray:
    """`X(k)` of the kept trajectories: shape `(steps+1, keep)`."""
    tr = np.asarray(res.trajectories, np.float64)  # (steps+1, N, keep)
    return tr.max(axis=1) - tr.min(axis=1)


# ---------------------------------------------------------------------- mean-square
def tau_dagger(model) -> dict:
    """The mean-square threshold (tau_dagger, or tilde_tau_dagger for a Markov model)."""
    fn = jc.tau_dagger
    r = fn(model)
    return {"value": as_float(r.tau), "method": str(getattr(r, "method", ""))}


def rho(model, tau) -> float:
    """The spectral radius of the second-moment operator at `tau`."""
    fn = jc.spectral_radius
    return as_float(fn(model, float(tau)).rho)


def exact_d2(model, tau, x0, steps: int) -> dict:
    """Exact `E||d(k)||^2` and the bracket of `E[X^2(k)]`, `k = 0..steps`: dict of `(steps+1,)`
    arrays `exact_d2`, `exact_X2_lo`, `exact_X2_hi`."""
    fn = jc.exact_second_moments
    r = fn(model, float(tau), x0, steps, return_matrices=False)
    return {
        "exact_d2": np.asarray(r.d2, np.float64),
        "exact_X2_lo": np.asarray(r.X2_lo, np.float64),
        "exact_X2_hi": np.asarray(r.X2_hi, np.float64),
    }


# ---------------------------------------------------------------------- almost sure
def bounds(model) -> dict:
    """The paper's certified almost-sure bounds: name -> (value, method, reason)."""
    b = jc.almost_sure_bounds(model)
    out = {}
    for name in ("tau_lemma1", "tau_indegree", "tau_sharp", "tau_flat", "tau_natural"):
        bd = getattr(b, name, None)
        if bd is not None:
            out[name] = {"value": float(bd.value), "method": bd.method, "reason": bd.reason}
    return out


def lyapunov_scan(model, taus, *, paths: int, steps: int, burn_in: int, seed: int) -> dict:
    """lambda(tau) on a grid (common random numbers): arrays `tau`, `lyapunov`, `se`, `frac`."""
    fn = jc.lyapunov_scan
    s = fn(model, list(taus), paths=paths, steps=steps, burn_in=burn_in, seed=seed)
    return {
        "tau": np.asarray(s.taus),
        "lyapunov": np.asarray(s.lyapunov),
        "se": np.asarray(s.se),
        "frac_exact_consensus": np.asarray(s.frac_exact_consensus),
    }


def tau_as(model, *, paths: int, steps: int, burn_in: int, seed: int, grid: int, levels: int):
    """The almost-sure threshold with its interval: dict `tau_as`, `lo`, `hi`, `seconds`."""
    fn = jc.tau_as
    r = fn(model, paths=paths, steps=steps, burn_in=burn_in, seed=seed, grid=grid, levels=levels)
    return {
        "tau_as": float(r.tau_as),
        "lo": float(r.tau_as_lo),
        "hi": float(r.tau_as_hi),
        "slope": float(r.slope),
        "seconds": float(r.seconds),
        "jensen_holds": all(bool(j["holds"]) for j in r.jensen) if r.jensen else None,
    }


def classify(model, tau, *, paths: int, steps: int, burn_in: int, seed: int) -> dict:
    """The regime table at `tau`: dict `tau`, `summary`, `consistent`, `numbers` (rho, lambda,
    se, ...), `verdicts` (each row of `jc.classify`: `regime`, `holds`, `status`, `how`)."""
    fn = jc.classify
    r = fn(model, float(tau), paths=paths, steps=steps, burn_in=burn_in, seed=seed)
    return _classification_dict(r, float(tau))


def _classification_dict(r, tau: float) -> dict:
    return {
        "tau": float(r.tau),
        "summary": str(r.summary),
        "consistent": bool(r.consistent),
        "numbers": dict(r.numbers),
        "verdicts": [
            {"regime": v.regime, "holds": v.holds, "status": v.status, "how": v.how}
            for v in r.verdicts
        ],
    }


# ------------------------------------------------------------------------ design
DESIGN_LEARNING_RATE = 0.05


def design_reliabilities(graph, budget: float, *, steps: int) -> dict:
    """Per-edge q_e with sum `budget` maximizing tau_dagger: dict `q`, `history`, `method`,
    `tau_dagger`, `tau_dagger_uniform` (as the design run reports them)."""
    import optax

    fn = jc.design_reliabilities
    r = fn(
        jc.IIDModel(graph, budget / graph.num_edges),
        budget,
        steps=steps,
        optimizer=optax.adam(DESIGN_LEARNING_RATE),
    )
    return {
        "q": np.asarray(r.values, np.float64),
        "history": np.asarray(r.history, np.float64),
        "method": f"optax.adam({DESIGN_LEARNING_RATE})",
        "tau_dagger": float(r.tau_dagger),
        "tau_dagger_uniform": float(r.tau_dagger_uniform),
    }
