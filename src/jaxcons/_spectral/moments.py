"""Exact second moments `E[d(k) d(k)']` and `E||d(k)||^2`, `k = 0..K`, from the linear recursions.

- i.i.d.: `S(k+1) = J E[W_k S(k) W_k'] J` with `W_k = I - s_k L(k)` (matrix-free, `O(N|E| + N^2)`
  per step), `S(0) = J x0 x0' J`.
- Markov: `Q_{s'}(k+1) = sum_s Pi[s, s'] J W_s(k) Q_s(k) W_s(k)' J`, `Q_s(0) = P(sigma(0) = s)
  J x0 x0' J` (the model's initial law), `E[d d'](k) = sum_s Q_s(k)`; the state has `2^|E| N^2`
  numbers.

`s_k` are the schedule's step sizes (`Schedule.step_sizes`: periodic sequences and the `exp`
variant included). Host side, NumPy float64.
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError
from .._graph import require_spanning_tree
from .._results import AbstractResult
from .._schedule import as_schedule
from .._validate import concrete
from .errors import ProblemTooLargeError
from .operators import host_params, make_core
from .params import disagreement


class SecondMoments(AbstractResult):
    """Exact second moments along a schedule.

    **Attributes:**

    - `d2`: shape `(steps + 1,)`, `E||d(k)||^2` for `k = 0..steps`.
    - `dd`: shape `(steps + 1, n, n)`, `E[d(k) d(k)']`, or `None` (`return_matrices=False`).
    - `X2_lo`, `X2_hi`: shape `(steps + 1,)`, the bracket `E||d||^2 / N <= E[X^2] <= 2 E||d||^2`.
    """

    d2: np.ndarray
    dd: np.ndarray | None
    X2_lo: np.ndarray
    X2_hi: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        """One row per step: `k`, `d2`, `X2_lo`, `X2_hi` (`dd` is in `to_dict()` only)."""
        k = np.arange(len(self.d2))
        return {"k": k, "d2": self.d2, "X2_lo": self.X2_lo, "X2_hi": self.X2_hi}


def _x0_array(x0, n):
    arr = concrete(x0)
    if arr is None:
        raise InputError("x0 must be a concrete array of shape (n,), not a traced value")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape != (n,):
        raise InputError(f"x0 must have shape ({n},) (one value per node), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("x0 must be finite")
    return arr


def _check_steps(steps):
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise InputError(f"steps must be an integer >= 0, got {steps!r}")
    return int(steps)


def exact_second_moments(
    model, schedule, x0, steps: int, *, return_matrices: bool = True, max_bytes: int | None = None
) -> SecondMoments:
    """Exact `E[d(k) d(k)']` and `E||d(k)||^2` for `k = 0..steps` (no sampling).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (concrete parameters; Markov uses `model.init`).
    - `schedule`: a `Schedule` or a step size / sequence of step sizes.
    - `x0`: the initial state, shape `(n,)`.
    - `steps`: the number of steps `K >= 0`.
    - `return_matrices`: also return the `(K+1, n, n)` matrices (default `True`).
    - `max_bytes`: memory cap (`ProblemTooLargeError` before any work if exceeded).

    **Returns:** `SecondMoments` (`.d2`, `.dd`, `.X2_lo`, `.X2_hi`). A divergent recursion that
    overflows float64 gives `d2 = inf` (never `nan`) from the first step that overflows on
    (`dd` is `nan` after that step).

    **Raises:** `SpanningTreeError` if the graph has no directed spanning tree (like every
    analysis: consensus is impossible there).

    >>> import jaxcons as jc
    >>> m = jc.exact_second_moments(jc.IIDModel(jc.paper4(), 0.5), 1.0, [5.0, 2, 1, 1], 2)
    >>> m.d2.shape, round(float(m.d2[0]), 6)
    ((3,), 10.75)
    """
    steps = _check_steps(steps)
    sched = as_schedule(schedule)
    prm = host_params(model, "exact_second_moments")
    x = _x0_array(x0, prm.n)
    require_spanning_tree(model.graph, "exact_second_moments")
    core = make_core(prm)
    n = prm.n
    core.check_memory(6, max_bytes, "exact_second_moments")
    s = np.asarray(concrete(sched.step_sizes(max(steps, 1))), np.float64)
    d = disagreement(x)
    S0 = np.outer(d, d)
    state = core.initial_state(S0, concrete(model.initial_on_prob()))
    d2 = np.empty(steps + 1)
    dd = np.empty((steps + 1, n, n)) if return_matrices else None
    overflow = False
    for k in range(steps + 1):
        if overflow:  # E||d||^2 = inf from here on (a finite nonnegative sum that overflowed)
            d2[k] = np.inf
            if dd is not None:
                dd[k] = np.nan
            continue
        cur = core.total(state)
        d2[k] = np.trace(cur)
        if dd is not None:
            dd[k] = cur
        if not np.all(np.isfinite(cur)):
            overflow = True
            d2[k] = np.inf
            continue
        if k < steps:
            with np.errstate(over="ignore", invalid="ignore"):
                state = core.apply(state, float(s[k]))
    return SecondMoments(d2, dd, d2 / n, 2.0 * d2)


def exact_columns(model, schedule, x0, steps: int, max_bytes: int = 1 << 30) -> dict | None:
    """The exact columns for `jaxcons simulate`, or `None` when the analysis is infeasible.

    Returns `{"exact_d2": E||d(k)||^2, "exact_X2_lo": E||d||^2 / N, "exact_X2_hi": 2 E||d||^2}`,
    each a float64 array of shape `(steps + 1,)` for `k = 0..steps`. `None` when `x0` is not a
    concrete `(n,)` array (e.g. a random initial state), the parameters are traced, or the
    Markov state `2^|E| N^2` would need more than `max_bytes` (default 1 GiB).
    """

    try:
        prm = host_params(model, "exact_columns")
        arr = concrete(x0)
        if arr is None or np.shape(arr) != (prm.n,):
            return None
        if make_core(prm).memory_bytes(4) > max_bytes:
            return None
        m = exact_second_moments(
            model, schedule, arr, steps, return_matrices=False, max_bytes=max_bytes
        )
    except (ProblemTooLargeError, InputError):
        return None
    return {"exact_d2": m.d2, "exact_X2_lo": m.X2_lo, "exact_X2_hi": m.X2_hi}
