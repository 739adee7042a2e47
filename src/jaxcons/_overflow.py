"""Inputs that overflow the state dtype: refused before any work, with the same words everywhere.

A run whose first numbers are already infinite or NaN in the state dtype cannot say anything, and
the symptoms downstream are misleading (a `lambda = 0`, a `mean_X2 = nan` at `k = 0`, an "exact
consensus" of infinities). `check_state_fits` is the one check that every entry point calls
(`simulate`, `lyapunov_exponent` / `lyapunov_scan` / `tau_as` / `classify`, the almost-sure
bounds) on the host, in float64, before anything is cast or compiled. It refuses:

- a weight, a step size `s_k` or an initial value that is not finite in the state dtype;
- a product `s_k a_e` (an entry of `s L`) that is not finite there;
- one step's growth bound `g = 1 + 2 s_max max_i indeg_i` (`||W||_inf <= g`) applied to the
  largest initial value (`max |x0|`, or `NORMAL_BOUND` for standard-normal states), when that
  overflows;
- where squares are formed (`squares=True`: `||J x||^2` in the state dtype, e.g. the
  renormalised norm of the Lyapunov estimator), `N` times the square of those numbers; where
  the statistics' error bars square it again in float64 (`fourth_powers=True`: `simulate`),
  `N^2` times their fourth power.

With `underflow=True` (`simulate`) it also refuses a fixed `x0` whose numbers vanish: a nonzero
entry below the state dtype's smallest normal number (the kernels flush subnormal numbers to
0), or a disagreement `J x0 != 0` whose fourth power `||J x0||^4` is below float64's (the
error bars square `||J x||^2` in float64; below that they read 0 at `k = 0` already).

It does not refuse runs that overflow or underflow later because the process diverges or
converges: that is a result (reported per step), not an input error.
"""

from __future__ import annotations

import math

import numpy as np

from ._errors import InputError

#: A bound on the entries of standard-normal initial states used for the check (the
#: probability that one entry exceeds it is far below anything a run can draw).
NORMAL_BOUND = 64.0


def _np_dtype(dtype) -> np.dtype:
    try:
        return np.dtype(dtype)  # jnp.float32, np.float64, "float32", a NumPy dtype
    except TypeError:
        return np.dtype(dtype.dtype)  # an array


def dtype_max(dtype) -> float:
    """The largest finite value of a float dtype (`float32`: 3.4e38, `float64`: 1.8e308)."""
    return float(np.finfo(_np_dtype(dtype)).max)


def _name(dtype) -> str:
    return _np_dtype(dtype).name


def _log_abs(x: float) -> float:
    return math.log(abs(x)) if x != 0 else -math.inf


def _advice(dtype) -> str:
    if _name(dtype) == "float32":
        return "use dtype='float64' or smaller values"
    return "use smaller values (the results scale: a weight or a state can be rescaled)"


def check_state_fits(
    dtype,
    *,
    weights=None,
    step_sizes=None,
    in_degree_max: float | None = None,
    x0=None,
    x_init: str = "fixed",
    squares: str | None = "state",
    fourth_powers: bool = False,
    underflow: bool = False,
    names: dict | None = None,
) -> None:
    """Refuse inputs whose first step does not fit the state dtype (see the module docstring).

    **Arguments:**

    - `dtype`: the state dtype (`jnp.float32`, `jnp.float64`, or a NumPy dtype).
    - `weights`: the edge weights `a_e` (shape `(E,)`), or `None`.
    - `step_sizes`: the step sizes `s_k` that multiply `L(k)` (any shape), or `None`.
    - `in_degree_max`: the largest weighted in-degree `max_i sum_e a_e` (for the growth bound).
    - `x0`: the initial state (shape `(N,)`) when `x_init="fixed"`; `x_init="normal"` uses
      `NORMAL_BOUND`, `"uniform"` 1, `"unit"` 1 (an already normalised state).
    - `squares`: where `N |x|^2` of the first step's numbers must be finite: `"state"` (the
      state dtype: `||d||^2` formed there, as by the Lyapunov estimator), `"float64"` (the
      statistics of `simulate`, formed in float64), or `None` (not formed).
    - `fourth_powers`: also require `N^2 |x|^4` to be finite in float64 (the statistics' error
      bars square `||J x||^2` in float64).
    - `underflow`: also refuse a fixed `x0` that vanishes in the state dtype or the fourth
      power of whose disagreement vanishes in float64 (see the module docstring).
    - `names`: how to call the inputs in the message: keys `"weights"`, `"tau"`, `"x0"`
      (defaults: the API's names), and `"square"`: what the square is formed in.

    **Raises:** `InputError` naming the input, the value, the dtype and its range.
    """
    names = {"weights": "weights", "tau": "tau", "x0": "x0", "square": "||J x||^2", **(names or {})}
    top = dtype_max(dtype)
    log_top = math.log(top)
    log_f64 = math.log(dtype_max(np.float64))
    dt = _name(dtype)

    def refuse(what: str, text: str, where: str = "") -> None:
        dtype_txt = f"float64 ({where})" if where else f"the state dtype {dt}"
        limit = f"|x| <= {dtype_max(np.float64 if where else dtype):.4g}"
        raise InputError(f"{what}: {text} overflows {dtype_txt} ({limit}); {_advice(dt)}")

    def check_powers(what: str, log_x: float, text: str, n: int) -> None:
        """`x` itself, and where asked `N x^2` (state dtype) and `N^2 x^4` (float64)."""
        if log_x > log_top:
            refuse(what, text)
        log_sq = log_top if squares == "state" else log_f64
        if squares and 2 * log_x + math.log(n) > log_sq:
            where = "" if squares == "state" else f"in {names['square']}"
            refuse(what, f"N times the square of {text} (in {names['square']})", where)
        if fourth_powers and 4 * log_x + 2 * math.log(n) > log_f64:
            refuse(what, f"the fourth power of {text}", "the error bars of the statistics")

    w = None
    if weights is not None:
        w = np.abs(np.asarray(weights, np.float64)).reshape(-1)
        if w.size:
            k = int(np.argmax(w))
            if not math.isfinite(w[k]) or w[k] > top:
                refuse(names["weights"], f"edge {k} has weight {w[k]:g}, which")
    s_max = None
    if step_sizes is not None:
        s = np.abs(np.asarray(step_sizes, np.float64)).reshape(-1)
        if s.size:
            s_max = float(s.max())
            if not math.isfinite(s_max) or s_max > top:
                refuse(names["tau"], f"the step size {s_max:g}")
            if w is not None and w.size and _log_abs(s_max) + _log_abs(w.max()) > log_top:
                refuse(
                    names["tau"],
                    f"the step size {s_max:g} times the weight {w.max():g} (an entry of s L)",
                )
    n = 1
    if x_init == "fixed" and x0 is not None:
        x = np.abs(np.asarray(x0, np.float64)).reshape(-1)
        n = max(1, x.size)
        k = int(np.argmax(x)) if x.size else 0
        if x.size and (not math.isfinite(x[k]) or x[k] > top):
            refuse(names["x0"], f"index {k} = {x[k]:g}")
        x_big = float(x.max()) if x.size else 0.0
        if x_big > 0:
            check_powers(names["x0"], _log_abs(x_big), f"max |{names['x0']}| = {x_big:g}", n)
        if underflow and x.size:
            _check_no_underflow(dtype, np.asarray(x0, np.float64).reshape(-1), names["x0"])
    else:
        x_big = {"normal": NORMAL_BOUND, "uniform": 1.0}.get(x_init, 1.0)
    if s_max is not None and in_degree_max is not None and x_big > 0:
        growth = 1.0 + 2.0 * s_max * float(in_degree_max)  # ||W||_inf bound
        # the in-degree is weighted: weights above 1 take part in the growth, name them too
        who = names["tau"]
        if w is not None and w.size and float(w.max()) > 1.0:
            who = f"{names['tau']} and {names['weights']}"
        if not math.isfinite(growth):
            refuse(who, f"one step's growth bound 1 + 2 s max indeg = {growth:g}")
        check_powers(
            who,
            _log_abs(growth) + _log_abs(x_big),
            f"one step's bound (1 + 2 s max indeg) max |x| = {growth:.4g} x {x_big:g}",
            n,
        )


def _check_no_underflow(dtype, x: np.ndarray, name: str) -> None:
    """`InputError` for an `x0` whose entries or whose disagreement's square vanish."""
    tiny = float(np.finfo(_np_dtype(dtype)).tiny)
    small = np.flatnonzero((x != 0) & (np.abs(x) < tiny))
    if small.size:
        k = int(small[0])
        raise InputError(
            f"{name}: index {k} = {x[k]:g} underflows the state dtype {_name(dtype)} (nonzero "
            f"|x| >= {tiny:.4g}; smaller numbers are flushed to 0); scale {name} up (the "
            "statistics scale with it)"
        )
    # equal entries: d = 0 exactly (a rounded mean would make it a tiny nonzero)
    d = np.zeros_like(x) if np.ptp(x) == 0 else np.abs(x - x.mean())
    d_big = float(d.max())
    tiny64 = float(np.finfo(np.float64).tiny)
    # ||J x0||^4 <= N^2 max|d_i|^4, in logarithms (the powers themselves would underflow): the
    # error bars square ||J x||^2 in float64
    if d_big > 0 and 4 * math.log(d_big) + 2 * math.log(x.size) < math.log(tiny64):
        raise InputError(
            f"{name}: the fourth power of its disagreement, ||J {name}||^4 <= (N max|{name}_i "
            f"- mean|^2)^2 = ({x.size} x {d_big:g}^2)^2, underflows float64 (smallest normal "
            f"{tiny64:.4g}; the error bars of the statistics square ||J x||^2); scale {name} up "
            "(E||d(k)||^2 scales as its square)"
        )


def check_model_state_fits(
    model, step_sizes, dtype, *, x0=None, x_init="fixed", squares="state", fourth_powers=False,
    underflow=False, names=None,
) -> None:  # fmt: skip
    """`check_state_fits` with the weights and the in-degree read from `model.graph`."""
    g = model.graph
    w = np.asarray(g.weights, np.float64)
    deg = np.bincount(np.asarray(g.dst), weights=np.abs(w), minlength=g.n)
    check_state_fits(
        dtype,
        weights=w,
        step_sizes=step_sizes,
        in_degree_max=float(deg.max()) if deg.size else 0.0,
        x0=x0,
        x_init=x_init,
        squares=squares,
        fourth_powers=fourth_powers,
        underflow=underflow,
        names=names,
    )
