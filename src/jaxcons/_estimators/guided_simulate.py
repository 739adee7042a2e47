"""What `simulate` asks of the guided estimator: whether it can run (`guided_feasible`), which
estimator runs (`choose`), and the result of a guided run (`guided_result`)."""

from __future__ import annotations

import numpy as np

from .._errors import InputError, ModelError
from .._simulation_result import SimulationResult
from .._spectral.errors import ProblemTooLargeError
from . import guided_dispatch as dispatch
from .guided import GuidedEstimator
from .guided_moments import GuidedMoments
from .surrogate import chain_tables
from .tables import IIDTables, check_table_memory, guided_tables, guided_tables_type


def guided_feasible(
    model, steps: int, *, keep: int, x_init: str, x0, exact: str = "auto", chain: bool = False
):
    """`None` if the guided estimator can run, else the reason why not (one sentence); a
    function of the arguments only (`MARKOV_MAX_WORK`, `tables.TABLE_BUDGET_BYTES`).

    `chain=True`: the Markov model guided edge by edge with the surrogate value function
    (`surrogate.chain_tables`: `(K+1) N^2` numbers, no mode tables)."""

    if keep:
        return "keep_paths > 0 asks for real sample paths (the guided paths are weighted)"
    if exact == "off":
        return "exact='off' rules out the exact recursion the guided estimator is built on"

    try:
        tables_type = guided_tables_type(model)
    except (AttributeError, ModelError):
        return f"the guided estimator supports IIDModel and MarkovModel, not {type(model).__name__}"
    n, E = model.graph.n, model.graph.num_edges
    if chain:
        if not tables_type.mode_dependent:
            return "the surrogate-guided proposal is for MarkovModel"
        tables_type = IIDTables  # the surrogate's table: one N x N matrix per step
    if tables_type.mode_dependent and (1 << min(E, 62)) * n * n > dispatch.MARKOV_MAX_WORK:
        return (
            f"the Markov proposal evaluates all 2^|E| modes per path and step: 2^{E} * {n}^2 = "
            f"{(1 << min(E, 62)) * n * n:.3g} operations, more than {dispatch.MARKOV_MAX_WORK}"
        )
    try:
        check_table_memory(tables_type, n, E, steps)
    except ProblemTooLargeError as exc:
        return str(exc)
    if x_init == "fixed":
        x = np.asarray(x0, np.float64)
        if np.ptp(x) == 0:
            return "x0 is a consensus state (every moment is 0 at every step)"
    return None


def choose(model, schedule, steps, *, estimator, exact, x_init, x0, eps, dtype, keep):
    """The estimator `simulate` runs: `(GuidedEstimator or None, name, notes, tables)`.

    `estimator="auto"`: guided wherever `guided_feasible` says it can run, plain otherwise (with
    the reason in the notes); `"guided"`: guided or an `InputError` with the reason; `"plain"`:
    `None` (the caller builds the plain estimator).
    """

    if estimator == "plain":
        return None, "plain", [], None
    kw = dict(keep=keep, x_init=x_init, x0=x0, exact=exact)
    why = guided_feasible(model, steps, **kw)
    chain = False
    if why is not None and guided_feasible(model, steps, chain=True, **kw) is None:
        chain, modes_why = True, why  # Markov, mode tables infeasible: the per-edge chains
        why = None
    if why is not None:
        if estimator == "guided":
            raise InputError(f"estimator='guided' cannot run here: {why}; use estimator='plain'")
        return None, "plain", [f"estimator: plain Monte Carlo (auto): {why}"], None
    if x_init == "fixed":  # the initial state as the kernels hold it (state dtype)
        x0 = np.asarray(np.asarray(x0, dtype), np.float64)
    if chain:
        tables = chain_tables(model, schedule, steps, x_init=x_init, x0=x0)
        note = (
            "estimator: guided importance sampling, Markov edges drawn edge by edge with a "
            f"surrogate value function (the exact mode tables are infeasible: {modes_why}); "
            "unbiased, but its error bars are not bounded by an exact value function"
        )
    else:
        tables = guided_tables(model, schedule, steps, x_init=x_init, x0=x0)
        note = (
            "estimator: guided importance sampling (auto: the exact second-moment recursion is "
            "feasible here, and the guided error bars stay honest at every step)"
            if estimator == "auto"
            else "estimator: guided importance sampling"
        )
    est = GuidedEstimator.build(model, tables, x_init=x_init, x0=x0, eps=eps, dtype=dtype)
    return est, "guided", [note], tables


def guided_result(acc: GuidedMoments, paths: int, metadata: dict, notes, m):
    """The `SimulationResult` of a guided run; `m` the exact `E||d(k)||^2` (the tables')."""

    out = acc.summary(paths)
    n = out["n_finite"]
    nonfinite = paths - n
    bad = np.flatnonzero(nonfinite > 0)
    first = int(bad[0]) if bad.size else None
    warns = list(notes)
    if first is not None:
        warns.append(
            f"non-finite states (overflow) from step {first} on; at the last step "
            f"{int(nonfinite[-1])} of the {paths} paths are non-finite. mean_* and se_* "
            "at those steps are over the finite paths only (see n_finite)"
        )
    # m None: a surrogate-guided run, whose tables are not the exact moments (the self-check
    # computes them where it can)
    m = None if m is None else np.asarray(m, np.float64)
    N = int(metadata["graph"]["n"])
    return SimulationResult(
        k=np.arange(n.shape[0]),
        mean_X=out["mean_X"],
        se_X=out["se_X"],
        mean_X2=out["mean_X2"],
        se_X2=out["se_X2"],
        mean_d2=out["mean_d2"],
        se_d2=out["se_d2"],
        frac_below_eps=out["frac_below_eps"],
        n_finite=n.astype(np.int64),
        frac_nonfinite=nonfinite / paths,
        first_nonfinite_step=first,
        max_X2=out["max_X2"],
        max_d2=out["max_d2"],
        trajectories=None,
        warnings=tuple(warns),
        metadata=metadata,
        estimator="guided",
        ess=out["ess"],
        exact_d2=m,
        exact_X2_lo=None if m is None else m / N,
        exact_X2_hi=None if m is None else 2.0 * m,
        se_frac_below_eps=out["se_frac_below_eps"],
        k_hat=None if acc.tail is None else acc.tail.khat(acc.tail.keep - 1),
    )
