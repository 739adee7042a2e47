"""The top Lyapunov exponent of the consensus error, `lambda = lim (1/k) log ||d(k)||`.

`lambda` is the same constant for almost every path
(Furstenberg-Kesten / Oseledets for i.i.d. or ergodic Markov products); `lambda < 0` means almost
sure consensus, `lambda > 0` almost-sure divergence, and Jensen gives `2 lambda <= log rho(T_tau)`.

**Estimator.** Many independent paths, each started from its own random state (standard normal
entries, projected onto `1-perp`: generic, so it has a component along the top Oseledets
direction), run by the path engine with `jaxcons._estimators.lyapunov.LyapunovEstimator`: every
step applies the simulator's kernel and subtracts node 0's value from every entry (so rounding in
the consensus direction cannot swamp `d`); every few steps (`renorm_every`, reduced where a
large `tau` could overflow) the state is projected and rescaled by a power of two `2^-h`, the
integer `h` being added to the path's exponent count: `log ||d(k)|| = h(k) log 2 +
log ||d_scaled(k)||` exactly, and the renormalisation period does not change the trajectory.
The path's exponent is `(log ||d(burn_in + steps)|| - log ||d(burn_in)||) /
steps`. The estimate is the mean over paths and its standard error the spread across paths over
`sqrt(paths)` (paths are independent).

**Exact consensus.** When `d(k)` becomes exactly 0 (finite-time consensus, e.g. `tau = 1` on
`paper4`), the path's exponent is `-inf`. With a random (continuous) initial state a path reaches
`d = 0` only if a finite product of the `W(k)` vanishes on `1-perp`; that event then has positive
probability, so almost every path eventually reaches it and `lambda = -inf` exactly (the
subadditive ergodic theorem: `lambda = inf_k E log||J W(k-1)...W(0)||/k`). The result reports
`-inf`, the fraction of paths that reached consensus and by which steps; never NaN. Whether `d`
is exactly zero is decided without a mean (all entries of `W d` equal), because the mean of equal
floats need not reproduce them exactly and renormalisation would amplify the residue.

**Reproducibility.** Edge draws and initial states come from the engine's counter-based
generator: a pure function of `(seed, global path index, step)`. Each path's numbers are
computed independently and the per-path exponents are combined on the host in path order, so
the estimate is the same for every `chunk_size` and device count. The same
seed at every `tau` (common random numbers) makes `lambda(tau)` smooth in `tau`; `lyapunov_scan`
evaluates all values of `tau` on the same draws in one pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._engine import make_plan, run
from .._engine.core import check_program_size
from .._engine.rng import Threefry, seed_key_words
from .._errors import InputError
from .._estimators.lyapunov import LyapunovEstimator, lyapunov_layout
from .._graph import require_spanning_tree
from .._limits import LYAPUNOV_CHUNK_MAX as CHUNK_MAX
from .._network.base import AbstractNetworkModel, check_concrete_model, check_drawable
from .._overflow import check_model_state_fits
from .._results import AbstractResult
from .._schedule import Schedule
from .._validate import check_float_dtype, check_int

#: Default number of steps between renormalisations (an upper bound: see `_renorm_period`).
RENORM_EVERY = 16
#: Normal quantile of the default two-sided 95% intervals.
Z95 = 1.959963984540054
#: Below this burn-in the result carries a warning: the interval `lambda +- z se` covers the
#: spread across paths, not the start-up transient (a random start is not yet aligned with the
#: top Oseledets direction; the bias is of order 1/steps and the interval does not contain it).
BURN_IN_MIN = 100
#: Above this `s max_i indeg_i eps(dtype)` the result carries a warning: the diagonal entries
#: `1 - s indeg_i` of `W` cancel against `s sum_j a_ij x_j` with a relative rounding error of
#: that order, and the exponent depends on exactly those small differences.
ROUNDING_WARN = 1e-3


# ------------------------------------------------------------------------------------ results
class LyapunovResult(AbstractResult):
    """An estimate of the top Lyapunov exponent at one schedule.

    **Attributes:**

    - `tau`: the sampling intervals (a list: one value for uniform sampling, the period otherwise).
    - `variant`: `"plain"` or `"exp"` (Remark 1).
    - `lyapunov`: the estimate of `lambda` (per step, natural log); `-inf` when some path reached
      exact consensus (see the module docstring).
    - `se`: its standard error (std of the per-path exponents over `sqrt(paths)`); `0.0` when
      `lyapunov = -inf` (then exact, not estimated).
    - `frac_exact_consensus`: the fraction of paths with `d(k) = 0` exactly by the last step.
    - `consensus_steps`: shape `(paths,)` int64: the first step `k` with `d(k) = 0`, `-1` if never.
    - `per_path`: shape `(paths,)` float64: each path's exponent (`-inf` for exact consensus).
    - `lyapunov_finite`, `se_finite`: the mean and standard error over the paths that never reached
      consensus (`None` if all did): a diagnostic when `lyapunov = -inf`.
    - `paths`, `steps`, `burn_in`, `seed`, `renorm_every`, `chunk_size`, `dtype`: how it was run;
      `layout`: the program layout that ran (`jaxcons._estimators.lyapunov.LAYOUTS`, chosen
      from the graph's size and the model type only).
    - `warnings`: why the interval may not be trusted, in words (empty when nothing is known
      against it): a burn-in below `BURN_IN_MIN` (the start-up transient is not in the
      interval), or a step size so large that rounding in the state dtype decides the exponent
      (`s max indeg eps > ROUNDING_WARN`).
    """

    tau: list
    variant: str
    lyapunov: float
    se: float
    frac_exact_consensus: float
    consensus_steps: np.ndarray
    per_path: np.ndarray
    lyapunov_finite: float | None
    se_finite: float | None
    paths: int
    steps: int
    burn_in: int
    seed: int
    renorm_every: int
    chunk_size: int
    dtype: str
    layout: str
    warnings: tuple = ()

    def ci(self, z: float = Z95) -> tuple[float, float]:
        """The interval `lyapunov +- z se` (`(-inf, -inf)` for exact consensus)."""
        if math.isinf(self.lyapunov):
            return (self.lyapunov, self.lyapunov)
        return (self.lyapunov - z * self.se, self.lyapunov + z * self.se)

    def frac_exact_by(self, k) -> np.ndarray:
        """The fraction of paths with `d = 0` exactly by step `k` (scalar or array of steps)."""
        k = np.asarray(k)
        hit = self.consensus_steps
        reached = hit >= 0
        return ((hit[None, :] <= k.reshape(-1, 1)) & reached[None, :]).mean(axis=1).reshape(k.shape)

    @property
    def consensus_step_max(self) -> int | None:
        """The step by which every path that reached exact consensus had reached it."""
        hit = self.consensus_steps[self.consensus_steps >= 0]
        return int(hit.max()) if hit.size else None

    @property
    def consensus_step_median(self) -> float | None:
        hit = self.consensus_steps[self.consensus_steps >= 0]
        return float(np.median(hit)) if hit.size else None

    def to_dict(self) -> dict:
        lo, hi = self.ci()
        return {
            "tau": self.tau if len(self.tau) > 1 else self.tau[0],
            "variant": self.variant,
            "lyapunov": self.lyapunov,
            "se": self.se,
            "ci95": [lo, hi],
            "frac_exact_consensus": self.frac_exact_consensus,
            "consensus_step_median": self.consensus_step_median,
            "consensus_step_max": self.consensus_step_max,
            "lyapunov_finite": self.lyapunov_finite,
            "se_finite": self.se_finite,
            "paths": self.paths,
            "steps": self.steps,
            "burn_in": self.burn_in,
            "seed": self.seed,
            "renorm_every": self.renorm_every,
            "dtype": self.dtype,
            "layout": self.layout,
            "warnings": list(self.warnings),
        }


class LyapunovScan(AbstractResult):
    """`lambda(tau)` on a grid of sampling intervals, all on the same random draws.

    **Attributes:** `taus` shape `(M,)` (uniform sampling) ; `lyapunov`, `se`,
    `frac_exact_consensus` shape `(M,)`; `results` the `M` `LyapunovResult`s.
    """

    taus: np.ndarray
    lyapunov: np.ndarray
    se: np.ndarray
    frac_exact_consensus: np.ndarray
    results: tuple

    def to_dict(self) -> dict:
        return {
            "tau": self.taus.tolist(),
            "lyapunov": self.lyapunov.tolist(),
            "se": self.se.tolist(),
            "frac_exact_consensus": self.frac_exact_consensus.tolist(),
            "variant": self.results[0].variant,
            "paths": self.results[0].paths,
            "steps": self.results[0].steps,
            "burn_in": self.results[0].burn_in,
            "seed": self.results[0].seed,
        }

    def columns(self) -> dict[str, np.ndarray]:
        """One row per sampling interval: `tau`, `lyapunov`, `se`, `frac_exact_consensus`."""
        return {
            "tau": np.asarray(self.taus, np.float64),
            "lyapunov": np.asarray(self.lyapunov, np.float64),
            "se": np.asarray(self.se, np.float64),
            "frac_exact_consensus": np.asarray(self.frac_exact_consensus, np.float64),
        }


# ------------------------------------------------------------------------------------- checks
def _as_schedules(taus, variant: str | None = None) -> list[Schedule]:
    """A list of schedules of the same period and variant, from floats or `Schedule`s.

    Floats become uniform schedules of `variant` (default `"plain"`); a `Schedule` whose variant
    differs from a given `variant` is refused (the two requests contradict each other)."""
    if isinstance(taus, (Schedule, int, float, np.floating, np.integer)):
        taus = [taus]
    elif isinstance(taus, np.ndarray) or hasattr(taus, "__array__"):
        taus = np.asarray(taus, dtype=np.float64).reshape(-1).tolist()
    try:
        items = list(taus)
    except TypeError:
        raise InputError(
            f"tau must be a positive number, a Schedule, or a list of them, got {taus!r}"
        ) from None
    if not items:
        raise InputError("tau: the list of sampling intervals must not be empty")
    scheds = []
    for it in items:
        if isinstance(it, Schedule):
            scheds.append(it)
        elif isinstance(it, bool) or not isinstance(it, (int, float, np.floating, np.integer)):
            raise InputError(f"tau must be positive numbers or Schedules, got {it!r}")
        else:
            with jax.enable_x64(True):  # keep the float64 value of a Python float
                scheds.append(Schedule(float(it), variant or "plain"))  # validates tau > 0
    if variant is not None and any(s.variant != variant for s in scheds):
        bad = next(s.variant for s in scheds if s.variant != variant)
        raise InputError(
            f"variant={variant!r} contradicts a Schedule of variant {bad!r}; give one of them"
        )
    if len({(s.period, s.variant) for s in scheds}) > 1:
        raise InputError("the schedules of one scan must share their period and variant")
    return scheds


def _renorm_period(step_max: float, lap_norm: float, renorm_every: int, dtype) -> int:
    """Steps between renormalisations: at most `renorm_every`, and few enough that the growth
    bound `(1 + s ||L||_F)^r` stays far below the dtype's overflow (1e150 / 1e15)."""
    budget = math.log(1e150) if jnp.dtype(dtype) == jnp.float64 else math.log(1e15)
    per_step = math.log1p(step_max * lap_norm)
    r = renorm_every if per_step <= 0 else max(1, min(renorm_every, int(budget // per_step)))
    return r


def _warnings(g, eff: np.ndarray, burn_in: int, dt) -> list[list[str]]:
    """Per schedule: what is known against the interval (see `LyapunovResult.warnings`)."""
    w = np.abs(np.asarray(g.weights, np.float64))
    deg = float(np.bincount(np.asarray(g.dst), weights=w, minlength=g.n).max())
    eps = float(np.finfo(np.dtype(dt)).eps)
    out = []
    for row in eff:
        notes = []
        if burn_in < BURN_IN_MIN:
            notes.append(
                f"a burn-in of {burn_in} steps (below {BURN_IN_MIN}): the interval covers the "
                "spread across "
                "paths, not the start-up transient (a random start is not yet aligned with the "
                "top Oseledets direction); the estimate may be biased by O(1/steps) beyond it"
            )
        rel = float(np.max(np.abs(row))) * deg * eps
        if rel > ROUNDING_WARN:
            notes.append(
                f"step size {float(np.max(np.abs(row))):.4g}: s max indeg eps({np.dtype(dt).name})"
                f" = {rel:.2g} > {ROUNDING_WARN:g}: rounding in the update I - s L decides the "
                "exponent; the interval does not include that error"
                + ("; use dtype='float64'" if np.dtype(dt) == np.float32 else "")
            )
        out.append(notes)
    return out


def _laplacian_norm(g) -> float:
    """`||L||_F` of the full graph, from the host's float64 weights (never cast to float32)."""
    w = np.asarray(g.weights, np.float64)
    dst, src = np.asarray(g.dst), np.asarray(g.src)
    L = np.zeros((g.n, g.n))
    np.add.at(L, (dst, dst), w)
    np.add.at(L, (dst, src), -w)
    return float(np.linalg.norm(L))


# -------------------------------------------------------------------------------------- driver
def _estimate(
    model,
    scheds,
    *,
    paths,
    steps,
    burn_in,
    seed,
    chunk_size,
    x0,
    renorm_every,
    dtype,
    devices,
    progress=False,
) -> list[LyapunovResult]:
    check_concrete_model(model, "the Lyapunov estimator")
    paths = check_int("paths", paths, 2, 2**31)
    steps = check_int("steps", steps, 1, 2**31)
    burn_in = check_int("burn_in", burn_in, 0, 2**31)
    renorm_every = check_int("renorm_every", renorm_every, 1, 1024)
    if steps + burn_in >= 2**32 - 1:
        raise InputError("steps + burn_in must be below 2^32 - 1")
    key_words = seed_key_words(seed)
    seed = int(seed)
    dt = check_float_dtype(dtype)
    g = model.graph
    n = g.n
    if x0 is None:
        x_init, x0a = "normal", np.zeros(n)
    else:
        x_init = "fixed"
        x0a = np.asarray(x0, dtype=np.float64)
        if x0a.shape != (n,):
            raise InputError(f"x0 must have shape ({n},) (one value per node), got {x0a.shape}")
        if not np.all(np.isfinite(x0a)):
            raise InputError("x0 must be finite")
        if np.all(x0a == x0a[0]):
            raise InputError(
                "x0 is a consensus state (x0 in span(1)): d(k) = 0 for all k and the exponent is "
                "not defined; give x0 with at least two different entries (or x0=None: random)"
            )
    if chunk_size is not None:
        chunk_size = check_int("chunk_size", chunk_size, 1)
    check_drawable(model)
    check_program_size(model, "the Lyapunov exponent")
    require_spanning_tree(g, "the Lyapunov exponent")

    eff = np.stack([np.asarray(s.effective(), np.float64) for s in scheds])  # (M, K)
    # values the state dtype cannot hold are refused (x0 as given); the state is normalised to
    # ||d|| = 1 before the first step, and one step's growth must keep ||d||^2 finite
    check_model_state_fits(model, None, dt, x0=None if x0 is None else x0a, squares=None)
    check_model_state_fits(model, eff, dt, x_init="unit", squares="state")
    if x0 is not None:  # exact power-of-two prescaling: the exponent does not see the scale
        x0a = np.ldexp(x0a, -int(np.frexp(np.max(np.abs(x0a)))[1]))
    lap_norm = _laplacian_norm(g)
    r = _renorm_period(float(eff.max()), lap_norm, renorm_every, dt)
    notes = _warnings(g, eff, burn_in, dt)

    with jax.enable_x64(True):
        est = LyapunovEstimator(
            model=model,
            step_sizes=jnp.asarray(eff, dt),
            x0=jnp.asarray(x0a, dt),
            x_init=x_init,
            dtype=dt,
            steps=steps,
            burn_in=burn_in,
            renorm=r,
            layout=lyapunov_layout(model),
            tables=model.draw_tables(),
        )
    plan = make_plan(est, paths, devices, chunk_size, chunk_max=CHUNK_MAX)
    out_run = run(est, plan, key_words, Threefry(20), progress=progress, desc="lyapunov")
    logsum, hit = out_run.result
    hit = hit.astype(np.int64)
    chunk = plan.chunk

    out = []
    for i, s in enumerate(scheds):
        reached = hit[i] >= 0
        per_path = np.where(reached, -np.inf, logsum[i] / steps)
        fin = per_path[~reached]
        if fin.size >= 2:
            lf, sf = float(np.mean(fin)), float(np.std(fin, ddof=1) / math.sqrt(fin.size))
        elif fin.size == 1:
            lf, sf = float(fin[0]), math.inf
        else:
            lf = sf = None
        if reached.any():
            lam, se = -math.inf, 0.0
        else:
            lam, se = lf, sf
        out.append(
            LyapunovResult(
                tau=np.asarray(s.taus, np.float64).tolist(),
                variant=s.variant,
                lyapunov=lam,
                se=se,
                frac_exact_consensus=float(reached.mean()),
                consensus_steps=hit[i].copy(),
                per_path=per_path,
                lyapunov_finite=lf,
                se_finite=sf,
                paths=paths,
                steps=steps,
                burn_in=burn_in,
                seed=seed,
                renorm_every=r,
                chunk_size=chunk,
                dtype=dt.name,
                layout=est.layout,
                warnings=tuple(notes[i]),
            )
        )
    return out


def lyapunov_exponent(
    model: AbstractNetworkModel,
    schedule_or_tau,
    *,
    paths: int = 2000,
    steps: int = 2000,
    burn_in: int = 200,
    seed: int = 0,
    chunk_size: int | None = None,
    x0=None,
    renorm_every: int = RENORM_EVERY,
    dtype=jnp.float64,
    devices: Sequence | None = None,
    progress: bool = False,
    variant: str | None = None,
) -> LyapunovResult:
    """Estimate the top Lyapunov exponent `lambda = lim (1/k) log ||d(k)||` of the consensus error.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (concrete).
    - `schedule_or_tau`: a sampling interval `tau > 0` or a `Schedule` (periodic or Remark 1's
      variant: the exponent is then per step, averaged over whole periods when `steps` is a
      multiple of the period).
    - `paths`: independent paths (`>= 2`); `steps`: steps averaged per path, after `burn_in`
      steps that are simulated but not counted.
    - `seed`: integer in `[0, 2^64)`: same seed, same numbers, for every `chunk_size`/devices.
    - `chunk_size`: paths per device call; only memory and speed depend on it.
    - `x0`: `None` (default: each path starts from its own standard-normal state, generic) or a
      shape `(N,)` state for every path (not a consensus state).
    - `renorm_every`: steps between renormalisations, at most (reduced automatically where a
      large `tau` could overflow). The numbers do not depend on it (exact power-of-two scaling),
      only the speed.
    - `dtype`: `jnp.float64` (default) or `jnp.float32` for the state; the log-sums are float64.
      Works without the global x64 flag (scoped `jax.enable_x64`).
    - `devices`: the devices to spread the paths over (default `jax.devices()`).
    - `progress`: a tqdm bar over the paths (stderr).
    - `variant`: `"plain"` or `"exp"` (Remark 1: step size `s = 1 - exp(-tau)`) for a number
      `tau`; `None` (default) means `"plain"`, or the variant of a given `Schedule`.

    **Returns:** a `LyapunovResult` (`.lyapunov`, `.se`, `.frac_exact_consensus`, ...).

    **Raises:** `InputError`/`ModelError` on bad input (e.g. `tau <= 0`, `paths < 2`) before any
    heavy work; `SpanningTreeError` when the graph has no directed spanning tree (A1): then
    consensus fails for every schedule and the exponent says nothing.

    >>> import jaxcons as jc
    >>> r = jc.lyapunov_exponent(jc.IIDModel(jc.paper4(), 0.5), 1.0, paths=64, steps=64)
    >>> r.lyapunov, r.frac_exact_consensus
    (-inf, 1.0)
    """
    scheds = _as_schedules(schedule_or_tau, variant)
    if len(scheds) != 1:
        raise InputError("lyapunov_exponent takes one schedule; use lyapunov_scan for several")
    return _estimate(
        model,
        scheds,
        paths=paths,
        steps=steps,
        burn_in=burn_in,
        seed=seed,
        chunk_size=chunk_size,
        x0=x0,
        renorm_every=renorm_every,
        dtype=dtype,
        devices=devices,
        progress=progress,
    )[0]


def lyapunov_scan(
    model: AbstractNetworkModel,
    taus,
    *,
    paths: int = 2000,
    steps: int = 2000,
    burn_in: int = 200,
    seed: int = 0,
    chunk_size: int | None = None,
    x0=None,
    renorm_every: int = RENORM_EVERY,
    dtype=jnp.float64,
    devices: Sequence | None = None,
    progress: bool = False,
    variant: str | None = None,
) -> LyapunovScan:
    """`lambda(tau)` for several sampling intervals, on the same draws (common random numbers).

    All values of `tau` run in one pass over the paths: the edge draws and initial states are
    generated once per path and step and shared, so the curve is smooth in `tau` and costs much
    less than separate calls. The numbers equal those of `lyapunov_exponent` at each `tau` with
    the same seed. Arguments as for `lyapunov_exponent`; `taus` is a sequence of positive
    numbers (or of `Schedule`s sharing period and variant); `variant="exp"` applies Remark 1's
    step size `s = 1 - exp(-tau)` to every number of `taus`.

    **Returns:** a `LyapunovScan`.
    """
    scheds = _as_schedules(taus, variant)
    res = _estimate(
        model,
        scheds,
        paths=paths,
        steps=steps,
        burn_in=burn_in,
        seed=seed,
        chunk_size=chunk_size,
        x0=x0,
        renorm_every=renorm_every,
        dtype=dtype,
        devices=devices,
        progress=progress,
    )
    first = [s.taus[0] for s in scheds]
    return LyapunovScan(
        taus=np.asarray(first, np.float64),
        lyapunov=np.array([r.lyapunov for r in res]),
        se=np.array([r.se for r in res]),
        frac_exact_consensus=np.array([r.frac_exact_consensus for r in res]),
        results=tuple(res),
    )
