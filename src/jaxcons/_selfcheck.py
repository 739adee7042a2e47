"""The built-in self-check of the Monte Carlo estimates against the exact moments.

Whenever the exact second-moment recursion is feasible, the exact `m_k = E||d(k)||^2` is known,
and every run can check its own estimate of it: `z_k = (mean_d2[k] - m_k) / se_d2[k]`. For plain
Monte Carlo the sample error bar fails from some step on, because one path's `||d(k)||^2` is
heavy-tailed (its relative variance grows geometrically in `k`, docs/theory/guided.md): the
sample mean is then typically far below `m_k` and the sample standard error far too small, and
`|z_k|` grows. The self-check reports `z_k` per step and the **first untrusted step**, the first
`k` with `|z_k| > Z_PLAIN` (3: a correct 95% error bar exceeds it with probability 0.27% per
step). For the guided estimator (whose error bars are honest) a disagreement beyond `Z_GUIDED` is
reported as a failure of the run.

On small graphs (`N <= FOURTH_MAX_N`, few edges) the exact **fourth** moment `E||d(k)||^4` gives
the true standard error of the plain estimator, `sqrt((E||d||^4 - m_k^2) / n)`
(`se_d2_exact`): from `E[d(k)^{⊗4}]`, propagated by `E[(J W)^{⊗4}]` (modes enumerated).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from ._errors import InputError, ModelError
from ._estimators.tables import forward_moments, guided_tables_type, initial_second_moment
from ._network import IIDModel
from ._schedule import as_schedule
from ._spectral.errors import ProblemTooLargeError
from ._spectral.operators import host_params, make_core
from ._spectral.params import disagreement
from ._tail import khat_limit

#: |z| beyond which the plain estimate of E||d(k)||^2 is flagged as untrustworthy.
Z_PLAIN = 3.0
#: |z| beyond which a guided estimate is reported as inconsistent (K up to a few hundred steps:
#: a correct run exceeds 4.5 at some step with probability < 1e-3).
Z_GUIDED = 4.5
#: Largest N for the exact fourth moment (the state has N^4 numbers).
FOURTH_MAX_N = 12
#: Largest `4 modes N^5` (work per step of the tensor recursion) for the exact fourth moment.
FOURTH_MAX_WORK = 2e8
#: Largest float64 numbers of the exact forward recursion's state that `exact="auto"` accepts.
AUTO_MAX_STATE = 1 << 24
#: Largest operations of the exact recursion that `exact="auto"` accepts (a small fraction of
#: any Monte Carlo run worth the name).
AUTO_MAX_WORK = 3e9


def exact_cost(model, steps: int) -> tuple[int, float]:
    """`(state numbers, operations)` of the exact second-moment recursion over `steps` steps."""
    return guided_tables_type(model).exact_cost(model.graph.n, model.graph.num_edges, steps)


def exact_moments(model, schedule, steps: int, *, x_init: str, x0, exact: str):
    """The exact `E||d(k)||^2`, `k = 0..steps`, or `None`, and a note when it was skipped.

    `exact="on"`: compute or raise; `"off"`: `None`; `"auto"`: skip (with a note) when the
    recursion would cost more than `AUTO_MAX_WORK` operations or `AUTO_MAX_STATE` numbers.
    """

    if exact not in ("auto", "on", "off"):
        raise InputError(f"exact must be one of auto, on, off, got {exact!r}")
    if exact == "off":
        return None, None
    numbers, work = exact_cost(model, steps)
    if exact == "auto" and (numbers > AUTO_MAX_STATE or work > AUTO_MAX_WORK):
        return None, (
            f"exact E||d(k)||^2 not computed: the second-moment recursion would need "
            f"{numbers:.3g} numbers and about {work:.2g} operations (exact='on' forces it)"
        )
    prm = host_params(model, "the exact moments")
    core = make_core(prm)
    try:
        guided_tables_type(model).check_exact_memory(core, "the exact moments")
    except ProblemTooLargeError:
        if exact == "on":
            raise
        return None, "exact E||d(k)||^2 not computed: the second-moment state does not fit"
    on_prob = np.asarray(model.initial_on_prob(), np.float64)
    s = np.asarray(as_schedule(schedule).step_sizes(steps), np.float64)
    S0 = initial_second_moment(x_init, x0, prm.n)
    return forward_moments(core, steps, s, S0, on_prob), None


# ------------------------------------------------------------------------ fourth moments
def fourth_feasible(model) -> bool:
    n, E = model.graph.n, model.graph.num_edges
    return n <= FOURTH_MAX_N and E <= 16 and (1 << E) * n**5 * 4 <= FOURTH_MAX_WORK


def _initial_fourth(x_init: str, x0, n: int) -> np.ndarray:
    """`E[d0^{⊗4}]` with `d0 = J x0`, shape `(n,)*4`."""
    J = np.eye(n) - 1.0 / n
    if x_init == "fixed":
        d = disagreement(x0)
        T = np.einsum("i,j,k,l->ijkl", d, d, d, d)
        return T
    mu = {"normal": (0.0, 1.0, 0.0, 3.0), "uniform": (0.5, 1 / 3, 0.25, 0.2)}[x_init]
    T = np.empty((n,) * 4)
    for idx in itertools.product(range(n), repeat=4):
        val = 1.0
        for c in np.bincount(idx, minlength=n):
            if c:
                val *= mu[c - 1]
        T[idx] = val
    for ax in range(4):  # J on every axis
        T = np.moveaxis(np.tensordot(J, T, axes=([1], [ax])), 0, ax)
    return T


def _kron2(A: np.ndarray) -> np.ndarray:
    """`A ⊗ A` of every mode: `A` shape `(M, n, n)`, returns `(M, n^2, n^2)`."""
    m, n = A.shape[0], A.shape[1]
    return (A[:, :, None, :, None] * A[:, None, :, None, :]).reshape(m, n * n, n * n)


#: Modes per batch in `exact_fourth_moment`: batches of at most this many float64
#: numbers (16 MiB).
_FOURTH_BATCH_NUMBERS = 1 << 21


#: The rounding of `E||d||^4 - (E||d||^2)^2` in units of float64's epsilon times `(k + 1)
#: E||d(k)||^4`: both terms are sums over the step's modes carried through `k` steps, and
#: where the variance is far below either their difference is cancellation.
VAR_ULPS = 64.0


def exact_standard_error(m4, m2, n, deterministic: bool = False) -> np.ndarray:
    """`sqrt((E||d||^4 - (E||d||^2)^2) / n)` per step: 0 where the run is deterministic (every
    edge always on or always off, a fixed `x0`), NaN where the variance is within the rounding
    of the difference (`VAR_ULPS`), which would otherwise give a false "understated" warning
    and a standard error off in its leading digits."""
    m4, m2 = np.asarray(m4, np.float64), np.asarray(m2, np.float64)
    if deterministic:
        return np.zeros_like(m4)
    k = np.arange(m4.shape[0], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        var = m4 - m2 * m2
        rounding = VAR_ULPS * float(np.finfo(np.float64).eps) * (k + 1.0) * np.abs(m4)
        se = np.sqrt(np.maximum(var, 0.0) / np.asarray(n, np.float64))
    resolved = (var > rounding) | (m4 == 0.0) | ~np.isfinite(m4)
    return np.where(resolved, se, np.nan)


def _deterministic(model, x_init: str) -> bool:
    """Every edge of an i.i.d. model always on or always off, from a fixed `x0`."""
    if x_init != "fixed" or not isinstance(model, IIDModel):
        return False
    q = np.asarray(host_params(model, "the self-check").q)
    return bool(np.all((q == 0.0) | (q == 1.0)))


def fourth_work(model, steps: int) -> float:
    """Operations of `exact_fourth_moment` over `steps` steps: `4 steps 2^|E| N^6`."""
    n, E = model.graph.n, model.graph.num_edges
    return 4.0 * steps * float(1 << E) * float(n) ** 6


def exact_fourth_moment(model, schedule, steps: int, *, x_init: str = "fixed", x0=None):
    """`E||d(k)||^4`, `k = 0..steps`, shape `(steps+1,)` (small graphs; modes enumerated).

    i.i.d.: `E[d^{⊗4}](k+1) = sum_m P(m) (J W_m)^{⊗4} E[d^{⊗4}](k)`; Markov: mode-conditioned
    tensors `T_t' = sum_s Pi[s, t] (J W_s)^{⊗4} T_s` with `T_s(0)` weighted by the initial law
    (the mode `s` drawn at step `k` acts on `d(k)`). With the tensor held as an `n^2 x n^2`
    matrix `T[(ij), (kl)]`, `A^{⊗4} T` is `B T B'` with `B = A ⊗ A`: matrix products over
    batches of modes, about `fourth_work(model, steps)` operations.
    """

    prm = host_params(model, "the exact fourth moment")
    n, E = prm.n, prm.num_edges
    if not fourth_feasible(model):
        raise InputError(
            f"the exact fourth moment needs N <= {FOURTH_MAX_N} and 2^|E| N^5 small; "
            f"got N = {n}, |E| = {E}"
        )
    core = make_core(prm)
    s = np.asarray(as_schedule(schedule).step_sizes(steps), np.float64)
    modes = np.array(list(itertools.product([0, 1], repeat=E)), dtype=np.float64).reshape(-1, E)
    Le = np.zeros((E, n, n))
    for e, (j, i) in enumerate(prm.edges):
        Le[e, i, i] = prm.w[e]
        Le[e, i, j] = -prm.w[e]
    J = np.eye(n) - 1.0 / n
    Lm = np.einsum("me,eij->mij", modes, Le)  # L of every mode, (M, n, n)
    T0 = _initial_fourth(x_init, x0, n)
    out = np.empty(steps + 1)
    batch = max(1, _FOURTH_BATCH_NUMBERS // n**4)

    def norm4(T):  # ||d||^4 = sum_ij d_i^2 d_j^2
        return float(np.einsum("iijj->", T.reshape(n, n, n, n)))

    def kron_ops(k, sel):  # (J W_m) ⊗ (J W_m) for the modes `sel` at step k
        return _kron2(J @ (np.eye(n) - s[k] * Lm[sel]))

    nn = n * n
    tables_type = guided_tables_type(model)
    law = tables_type.mode_law(prm, core, np.asarray(model.initial_on_prob(), np.float64))
    if not tables_type.mode_dependent:  # the same mode law at every step
        live = np.flatnonzero(law > 0)
        T = T0.reshape(nn, nn)  # symmetric: E[d_i d_j d_k d_l] under any permutation
        for k in range(steps + 1):
            out[k] = norm4(T)
            if k < steps:
                nxt = np.zeros_like(T)
                for b in range(0, live.size, batch):
                    sel = live[b : b + batch]
                    # B_m in the layout (a, m, j): sum_m P_m B_m T B_m' is then two plain matrix
                    # products, U = B T in the layout (c, m, j) (T' = T) and B U'
                    At = (J @ (np.eye(n) - s[k] * Lm[sel])).transpose(1, 0, 2)
                    Bv = (At[:, None, :, :, None] * At[None, :, :, None, :]).reshape(nn, -1, nn)
                    U = (Bv.reshape(-1, nn) @ T).reshape(nn, -1, nn)
                    U *= law[sel][None, :, None]
                    nxt += Bv.reshape(nn, -1) @ U.reshape(nn, -1).T
                T = nxt
        return out
    Pi = tables_type.mode_transition(core)
    Ts = law[:, None, None] * T0.reshape(1, nn, nn)
    every = np.arange(law.shape[0])
    for k in range(steps + 1):
        out[k] = norm4(Ts.sum(0))
        if k < steps:
            A = np.empty_like(Ts)
            for b in range(0, every.size, batch):
                sel = every[b : b + batch]
                B = kron_ops(k, sel)
                A[sel] = np.matmul(np.matmul(B, Ts[sel]), B.transpose(0, 2, 1))
            Ts = np.einsum("st,sac->tac", Pi, A)
    return out


# ------------------------------------------------------------------------------ the check
#: Rounding allowance of the self-check, in units of the state dtype's machine epsilon per step:
#: a path's state carries a relative rounding error of a few `eps` per step, so an estimate can
#: differ from the exact value by about `ROUNDING_ULPS * eps * (k + 1)` (relative) even when its
#: sampling error is nil (the guided estimator is near zero-variance on some small graphs).
ROUNDING_ULPS = 64.0


def z_scores(mean_d2, se_d2, exact_d2, dtype=None) -> np.ndarray:
    """`(mean - exact) / se` per step; 0 where both the error and `se` vanish (e.g. `k = 0`
    with a fixed `x0`), `+-inf` where only `se` does.

    With `dtype` (the state dtype of the run), `se` is widened by the rounding allowance
    `ROUNDING_ULPS * eps(dtype) * (k + 1) * exact_d2[k]` (added in quadrature), so that the
    floating-point error of the paths themselves is not mistaken for a statistical failure."""
    mean_d2, se_d2, exact_d2 = (np.asarray(v, np.float64) for v in (mean_d2, se_d2, exact_d2))
    # the sample variance overflowed, or underflowed (it squares values below sqrt(tiny)):
    # nothing to compare with
    se_over = np.isposinf(se_d2) | se_underflows(exact_d2)
    diff = mean_d2 - exact_d2
    tiny = 1e-9 * np.maximum(np.abs(exact_d2), 1e-300)
    if dtype is not None:
        eps = float(np.finfo(np.dtype(dtype)).eps)
        steps = np.arange(exact_d2.shape[0], dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            allow = ROUNDING_ULPS * eps * (steps + 1.0) * np.abs(exact_d2)
            se_d2 = np.hypot(se_d2, allow)  # no overflow of the squares
    with np.errstate(divide="ignore", invalid="ignore"):
        z = diff / se_d2
    z = np.where(np.abs(diff) <= tiny, 0.0, z)
    z = np.where(np.isnan(z) & np.isfinite(diff), np.copysign(np.inf, diff), z)
    return np.where(exact_unrepresentable(exact_d2, mean_d2) | se_over, np.nan, z)


def se_underflows(exact_d2) -> np.ndarray:
    """Steps where `E||d(k)||^2` is positive but below the square root of the smallest normal
    float64 (shape `(steps+1,)` bool): the sample variance squares numbers of that size, so the
    standard error underflows (reads 0 or loses its digits)."""
    ex = np.abs(np.asarray(exact_d2, np.float64))
    with np.errstate(invalid="ignore"):
        return (ex > 0) & (ex < math.sqrt(np.finfo(np.float64).tiny))


def exact_unrepresentable(exact_d2, mean_d2) -> np.ndarray:
    """Steps where the exact `E||d(k)||^2` is beyond float64 (shape `(steps+1,)` bool): not
    finite (overflow), or below the smallest normal float64 (underflow: subnormal, or 0 while
    the estimate is positive; the paths' squares are flushed to 0 there). There the self-check
    cannot compare, and `z_d2` is NaN. An exact 0 with an estimate of 0 (consensus) compares."""
    ex = np.asarray(exact_d2, np.float64)
    mean = np.asarray(mean_d2, np.float64)
    tiny = np.finfo(np.float64).tiny
    with np.errstate(invalid="ignore"):
        under = (np.abs(ex) < tiny) & ((ex != 0) | (np.nan_to_num(mean, nan=1.0) != 0))
        return ~np.isfinite(ex) | under


def first_untrusted(z: np.ndarray, limit: float) -> int | None:
    bad = np.flatnonzero(~(np.abs(np.nan_to_num(z, nan=np.inf)) <= limit))
    return int(bad[0]) if bad.size else None


def check(estimator: str, mean_d2, se_d2, exact_d2, se_exact=None, dtype=None) -> dict:
    """The self-check of one run: `z_d2`, `first_untrusted_step` and its warnings.

    **Arguments:** `estimator` (`"plain"` or `"guided"`), the estimates `mean_d2`, `se_d2`,
    the exact `exact_d2` (all shape `(steps+1,)`), optionally the plain estimator's true
    standard error `se_exact` (from the exact fourth moment), and the run's state `dtype` (for
    the rounding allowance of `z_scores`).

    **Returns:** `{"z_d2", "first_untrusted_step", "warnings"}`.
    """
    z = z_scores(mean_d2, se_d2, exact_d2, dtype)
    limit = Z_PLAIN if estimator == "plain" else Z_GUIDED
    first = first_untrusted(z, limit)
    warns = []
    if first is not None:
        k = first
        ratio = mean_d2[k] / exact_d2[k] if exact_d2[k] > 0 else math.nan
        if estimator == "plain":
            warns.append(
                f"self-check: from step {k} on, the plain Monte Carlo estimate of E||d(k)||^2 "
                f"disagrees with the exact value (z = {z[k]:.3g} at step {k}: estimate / exact = "
                f"{ratio:.3g}); its error bars cannot be trusted there (heavy tails). Use "
                'estimator="guided" (--estimator guided on the command line)'
            )
        else:
            warns.append(
                f"self-check failed: the guided estimate of E||d(k)||^2 at step {k} is "
                f"{abs(z[k]):.3g} standard errors from the exact value (estimate / exact = "
                f"{ratio:.3g}); please report this run"
            )
    if se_exact is not None and estimator == "plain":
        with np.errstate(divide="ignore", invalid="ignore"):
            under = np.asarray(se_exact) / np.asarray(se_d2)
        big = np.flatnonzero(np.nan_to_num(under, nan=0.0) > 3.0)
        if big.size:
            k = int(big[0])
            warns.append(
                f"self-check: from step {k} on, the sample standard error of E||d(k)||^2 "
                f"understates the true one (exact fourth moment: se_d2_exact) by {under[k]:.3g}x "
                f"or more"
            )
    return {"z_d2": z, "first_untrusted_step": first, "warnings": warns}


def effective_sample_size(n, mean_d2, se_d2) -> np.ndarray:
    """The effective sample size of the estimate of `E||d(k)||^2`, per step.

    `(sum_i c_i)^2 / sum_i c_i^2` over the paths' contributions `c_i` (`||d(k)||^2` for plain
    Monte Carlo, `L ||d(k)||^2` for the guided estimator), from the sample mean and standard
    error: `n mean^2 / (mean^2 + (n - 1) se^2)`. It equals `n` when all contributions are
    equal and falls towards 1 when a single path carries the sum (heavy tails). Where the mean
    and the spread both vanish (exact consensus), or `n <= 1`, it is `n`.
    """
    n = np.asarray(n, np.float64)
    m = np.asarray(mean_d2, np.float64)
    se = np.nan_to_num(np.asarray(se_d2, np.float64), nan=0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        den = m * m + (n - 1.0) * se * se
        ess = np.where(den > 0, n * m * m / den, n)
    return np.where(np.isfinite(ess), ess, 0.0)


# ------------------------------------------------------------------------ the trust status
CHECKED, DIAGNOSED, UNRELIABLE = "checked", "diagnosed", "unreliable"


def trust_status(
    *, estimator, paths, n_finite, mean_d2, se_d2, mean_X2, se_X2, mean_X, se_X, k_hat,
    exact_d2=None, z=None, n_nodes=1,
) -> dict:  # fmt: skip
    """The trust status of every step's estimates of `E||d||^2`, `E[X^2]` and `E[X]`.

    **The rule.** A step's estimate of a statistic is

    - `"unreliable"` if any path is non-finite there (the estimate is conditional on the
      finite paths), if the tail diagnostic fails (`k_hat` above `khat_limit(paths)`, or no fit:
      fewer than `MIN_TAIL` tail values; the tail of `X^2` has the shape of the tail of
      `||d||^2`, which is within a factor `2N` of it, and that of `X` half of it), or if an exact
      reference exists and disagrees;
    - else `"checked"` where an exact reference exists and agrees: `E||d||^2` within
      `Z_PLAIN` (plain) or `Z_GUIDED` (guided) standard errors (`z_d2`), and for `E[X^2]` and
      `E[X]` the exact bounds `E||d||^2 / N <= E[X^2] <= 2 E||d||^2` and `E[X] <=
      sqrt(2 E||d||^2)` met within the same number of standard errors;
    - else `"diagnosed"`: no exact reference (not computed, or beyond float64 there), and the
      tail diagnostic says the interval is reliable.

    `k_hat = -inf` (the largest contributions all equal: no tail) passes the tail test, and so
    does a step at which the exact value, the estimate and its standard error are all 0 (every
    path and the truth at consensus: nothing random to judge; all contributions 0 otherwise
    give `k_hat = NaN`).

    **Returns:** `{"d2", "X2", "X"}`, each an array of shape `(steps+1,)` of the strings.
    """

    limit = khat_limit(int(paths))
    zlim = Z_PLAIN if estimator == "plain" else Z_GUIDED
    steps1 = np.asarray(mean_d2).shape[0]
    kh = np.full(steps1, np.nan) if k_hat is None else np.asarray(k_hat, np.float64)
    finite = np.asarray(n_finite) >= int(paths)
    tail_ok = np.where(np.isnan(kh), False, kh <= limit)
    tail_ok_x = np.where(np.isnan(kh), False, kh / 2.0 <= limit)
    out = {}
    if exact_d2 is None:
        has = np.zeros(steps1, bool)
        ok = {q: np.ones(steps1, bool) for q in ("d2", "X2", "X")}
    else:
        ex = np.asarray(exact_d2, np.float64)
        zz = np.asarray(z, np.float64)
        has = ~np.isnan(zz)
        with np.errstate(invalid="ignore", over="ignore"):
            m2, s2 = np.asarray(mean_X2, np.float64), np.nan_to_num(np.asarray(se_X2), nan=0.0)
            m1, s1 = np.asarray(mean_X, np.float64), np.nan_to_num(np.asarray(se_X), nan=0.0)
            ok = {
                "d2": np.abs(zz) <= zlim,
                "X2": (m2 + zlim * s2 >= ex / n_nodes * (1 - 1e-9))
                & (m2 - zlim * s2 <= 2.0 * ex * (1 + 1e-9)),
                "X": m1 - zlim * s1 <= np.sqrt(2.0 * ex) * (1 + 1e-9),
            }
    if exact_d2 is not None:
        with np.errstate(invalid="ignore"):
            still = (ex == 0) & (np.asarray(mean_d2) == 0) & (np.nan_to_num(se_d2, nan=1.0) == 0)
        tail_ok, tail_ok_x = tail_ok | still, tail_ok_x | still
    for q, tail in (("d2", tail_ok), ("X2", tail_ok), ("X", tail_ok_x)):
        good = finite & tail & np.where(has, ok[q], True)
        st = np.where(has, CHECKED, DIAGNOSED)
        out[q] = np.where(good, st, UNRELIABLE).astype(str)
    return out


def first_unreliable(trust: dict) -> int | None:
    """The first step at which any statistic is `"unreliable"`, or None."""
    bad = np.zeros(np.asarray(trust["d2"]).shape[0], bool)
    for v in trust.values():
        bad |= np.asarray(v) == UNRELIABLE
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


#: A step whose exact E||d(k)||^2 is below `(STATE_ROUNDING_ULPS eps)^2` times E||d(0)||^2 is
#: at the resolution of the states (`eps` of their dtype): the states' rounding, not the
#: estimator, sets what a run can say there.
STATE_ROUNDING_ULPS = 1e3


def _below_state_rounding(result, k: int, dtype: str) -> bool:
    eps = {"float32": 2.0**-23, "float64": 2.0**-52}.get(dtype)
    ex = result.exact_d2
    if eps is None or ex is None or not ex[0] > 0:
        return False
    return bool(ex[k] < (STATE_ROUNDING_ULPS * eps) ** 2 * ex[0])


def trust_warning(result, trust: dict, first: int, z=None) -> str:
    """The one warning naming the first unreliable step, why, and what to do."""

    k = first
    names = {"d2": "mean_d2", "X2": "mean_X2", "X": "mean_X"}
    which = [names[q] for q in ("d2", "X2", "X") if trust[q][k] == UNRELIABLE]
    paths = result.paths
    why = []
    nonfinite = int(result.n_finite[k]) < paths
    if nonfinite:
        why.append("some paths are non-finite there")
    kh = None if result.k_hat is None else float(result.k_hat[k])
    limit = khat_limit(paths)
    if kh is None or math.isnan(kh):
        why.append(
            "nothing checked it: no exact value and too few paths for the tail diagnostic"
            if z is None or math.isnan(float(z[k]))
            else "too few paths for the tail diagnostic"
        )
    elif kh > limit or kh / 2.0 > limit:
        why.append(f"heavy tail: k_hat = {kh:.3g} > {limit:.3g} at {paths} paths")
    z_failed = False
    if z is not None and not math.isnan(float(z[k])):
        zlim = Z_PLAIN if result.estimator == "plain" else Z_GUIDED
        if not abs(float(z[k])) <= zlim:
            z_failed = True
            ratio = result.mean_d2[k] / result.exact_d2[k] if result.exact_d2[k] > 0 else math.nan
            why.append(
                f"the estimate of E||d(k)||^2 disagrees with the exact value (z = {z[k]:.3g}, "
                f"estimate / exact = {ratio:.3g})"
            )
    if not why and result.exact_d2 is not None:
        z_failed = True
        why.append("the estimate of E[X^2] or E[X] violates its exact bounds")
    dtype = str((result.metadata or {}).get("dtype") or "")
    if nonfinite:  # overflow explains any disagreement: the means are over the finite paths
        hint = "the states overflow there" + (
            " (float64 states, dtype=float64 / --dtype float64, reach further)"
            if dtype == "float32"
            else ""
        )
    elif _below_state_rounding(result, k, dtype):
        rel = float(result.exact_d2[k] / result.exact_d2[0])
        hint = (
            f"E||d(k)||^2 has fallen to {rel:.2g} of its start there, where rounding the "
            f"{dtype} states leaves a disagreement of the order of their epsilon times the "
            "states: "
            + (
                "float64 states reach further (dtype=float64 / --dtype float64)"
                if dtype == "float32"
                else "no state dtype resolves it (a shorter horizon does)"
            )
        )
    elif result.estimator == "plain":
        hint = (
            'use estimator="guided" (--estimator guided), whose error bars stay honest where '
            "the exact recursion runs"
            if result.exact_d2 is not None
            else "more paths raise the limit only slowly under heavy tails; the guided "
            'estimator (estimator="guided") needs the exact recursion (exact="on")'
        )
    elif z_failed:
        hint = "please report this run (a guided run's error bars are meant to be honest)"
    else:  # only the tail diagnostic or a non-finite path: not a failure of the weights
        hint = "a run with more paths gives the tail diagnostic more to judge"
    return (
        f"trust: from step {k} on, {', '.join(which)} and its error bar cannot be trusted "
        f"({'; '.join(why)}); {hint}. See trust_d2 / trust_X2 / trust_X per step"
    )


def attach(result, model, schedule, *, x_init: str, x0, exact: str):
    """`result` with the exact columns, the self-check and its warnings filled in.

    The exact `E||d(k)||^2` comes from the result (guided runs carry it) or from the recursion
    (`exact_moments`: skipped with a note under `exact="auto"` when costly, never under
    `"off"`); for plain runs on small graphs the exact fourth moment adds `se_d2_exact`.
    """
    import dataclasses

    steps = int(result.k.shape[0] - 1)
    notes = list(result.warnings)
    dtype = (result.metadata or {}).get("dtype")
    if x_init == "fixed" and x0 is not None and dtype:  # x0 as the kernels hold it
        x0 = np.asarray(np.asarray(x0, dtype), np.float64)
    ex = result.exact_d2
    if ex is None:
        try:
            # a diverging recursion overflows to inf: the steps beyond float64 are flagged below
            with np.errstate(over="ignore", invalid="ignore"):
                ex, note = exact_moments(model, schedule, steps, x_init=x_init, x0=x0, exact=exact)
        except (ModelError, NotImplementedError) as exc:  # a model without the analysis
            if exact != "auto":
                raise
            ex, note = None, f"exact E||d(k)||^2 not computed: {exc}"
        if note:
            notes.append(note)
    fields = {"ess": effective_sample_size(result.n_finite, result.mean_d2, result.se_d2)}
    if ex is None:
        return _with_trust(dataclasses.replace(result, warnings=tuple(notes), **fields), None)
    N = model.graph.n
    fields.update(exact_d2=ex, exact_X2_lo=ex / N, exact_X2_hi=2.0 * ex)
    se_exact = None
    fourth = result.estimator == "plain" and exact != "off" and fourth_feasible(model)
    if fourth and exact == "auto" and fourth_work(model, steps) > AUTO_MAX_WORK:
        fourth = False
        notes.append(
            f"exact standard error se_d2_exact not computed: the fourth-moment recursion would "
            f"take about {fourth_work(model, steps):.2g} operations (exact='on' forces it)"
        )
    if fourth:
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging run overflows to inf
            m4 = exact_fourth_moment(model, schedule, steps, x_init=x_init, x0=x0)
        se_exact = exact_standard_error(m4, ex, result.n_finite, _deterministic(model, x_init))
        if x_init == "fixed" and se_exact.size:
            se_exact[0] = 0.0  # ||d(0)||^2 is a number
        fields["se_d2_exact"] = se_exact
    chk = check(result.estimator, result.mean_d2, result.se_d2, ex, se_exact, dtype)
    # the z-score's own warning gives way to the trust warning (one for the first bad step);
    # the fourth moment's note on the sample standard error stays
    notes.extend(
        w for w in chk["warnings"] if w.startswith("self-check: from step") and "understates" in w
    )
    beyond = np.flatnonzero(
        exact_unrepresentable(ex, result.mean_d2)
        | np.isposinf(np.asarray(result.se_d2))
        | se_underflows(ex)
    )
    if beyond.size:
        notes.append(
            f"self-check: the exact E||d(k)||^2 or the estimate's standard error is beyond "
            f"float64 (overflow or underflow) from step {int(beyond[0])} on ({beyond.size} "
            "steps): z_d2 is NaN there, not checked"
        )
    fields.update(z_d2=chk["z_d2"])
    return _with_trust(dataclasses.replace(result, warnings=tuple(notes), **fields), chk["z_d2"])


def _with_trust(result, z):
    """`result` with its trust statuses, `first_untrusted_step` and the trust warning."""
    import dataclasses

    trust = trust_status(
        estimator=result.estimator, paths=result.paths, n_finite=result.n_finite,
        mean_d2=result.mean_d2, se_d2=result.se_d2, mean_X2=result.mean_X2,
        se_X2=result.se_X2, mean_X=result.mean_X, se_X=result.se_X, k_hat=result.k_hat,
        exact_d2=result.exact_d2 if z is not None else None, z=z,
        n_nodes=int(result.metadata["graph"]["n"]),
    )  # fmt: skip
    first = first_unreliable(trust)
    notes = list(result.warnings)
    if first is not None:
        notes.append(trust_warning(result, trust, first, z))
    return dataclasses.replace(
        result,
        trust_d2=trust["d2"],
        trust_X2=trust["X2"],
        trust_X=trust["X"],
        first_untrusted_step=first,
        warnings=tuple(notes),
    )
