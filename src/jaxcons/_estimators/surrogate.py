"""Guided Markov runs without mode tables: the per-edge chains' proposal and its value function.

Given the current edge states `b`, the next ones are independent, one two-state chain per
edge: `P(b' | b) = prod_e P_e(b_e, b'_e)`. The edge-by-edge proposal (`proposals.
iid_grouped_step` with per-path on-probabilities `P_e(b_e, on)`) then draws `b'` from
`Q(b' | x, b) ∝ P(b' | b) V~_{k+1}(W_{b'} x)` for any quadratic value function
`V~_{k+1}(x) = x' H~_{k+1} x`, and the weights are the exact ratio of the model's law to the
proposal's: the estimator is unbiased whatever `H~` is; only its variance (and the bound
`L_k V_k <= V_0` of the exact value function) depends on it.

`chain_tables` builds `H~` without the `2^|E|` mode tables: the i.i.d. adjoint recursion with
every edge on at step `k` with its marginal probability `r_k(e)` (`r_0` the initial law,
`r_{k+1} = r_k (1 - p) + (1 - r_k) q`; constant from a stationary start), targeting the
cumulative objective with the weights `1 / m~_k` of that surrogate's forward moments. It is
the exact value function where the chains have no memory (`p + q = 1`, i.i.d. edges).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from .._errors import InputError
from .._schedule import as_schedule
from .._spectral.operators import IIDCore, host_params, make_core
from .._spectral.params import centering, params_from_arrays
from .._validate import concrete
from .tables import IIDTables, check_physical_memory, check_table_memory, initial_second_moment


@dataclasses.dataclass(frozen=True)
class ChainTables:
    """The surrogate tables of a guided Markov run (host, float64).

    - `m`: shape `(K+1,)`, the surrogate's forward moments `m~_k` (not `E||d(k)||^2`: the
      weights' scale only).
    - `weights`: shape `(K+1,)`, `1 / m~_k` (or only the last, `target="last"`).
    - `H`: shape `(K+1, N, N)`, `H~_k`.
    - `on_prob`: shape `(K+1, E)`, the marginal on-probabilities `r_k` of every step's edges.
    - `step_sizes`: shape `(K,)`; `init_on`: shape `(E,)`, the initial edge law; `target`.
    """

    m: np.ndarray
    weights: np.ndarray
    H: np.ndarray
    on_prob: np.ndarray
    step_sizes: np.ndarray
    init_on: np.ndarray
    target: str

    mode_dependent: ClassVar[bool] = False  # the proposal draws edges, not modes
    exact: ClassVar[bool] = False  # `m` is not the exact E||d(k)||^2

    @property
    def steps(self) -> int:
        return int(self.m.shape[0] - 1)

    def value0(self, x0) -> float:
        x = np.asarray(x0, np.float64)
        return float(x @ self.H[0] @ x)

    def proposal_inputs(self, prm, sampler: str, dtype=np.float64) -> tuple:
        """`(table, P, init_on)`: `H~_1..H~_K` (`(K, N, N)`, `dtype`), the `(E, 2, 2)`
        transition matrices of the edges (state 0 = off) and the initial on-probabilities."""

        P = make_core(prm).transition_matrices()
        return np.asarray(self.H[1:], dtype), P, np.asarray(self.init_on, np.float64)


def marginal_on_probs(p, q, init_on, steps: int) -> np.ndarray:
    """Shape `(steps+1, E)`: `P(b_e(k) = 1)`, `r_{k+1} = r_k (1 - p) + (1 - r_k) q`."""
    r = np.empty((steps + 1, np.shape(init_on)[0]))
    r[0] = init_on
    for k in range(steps):
        r[k + 1] = r[k] * (1.0 - p) + (1.0 - r[k]) * q
    return r


def chain_tables(
    model, schedule, steps: int, *, x_init: str = "fixed", x0=None, target: str = "all",
    max_bytes: int | None = None,
) -> ChainTables:  # fmt: skip
    """The surrogate tables `ChainTables` of a `MarkovModel` (any number of edges).

    **Arguments:** as `tables.guided_tables`. **Raises:** `ProblemTooLargeError` when the
    `(K+1) N^2` table exceeds the budget or the free memory (before any work), `InputError`
    on bad arguments.
    """
    if target not in ("all", "last"):
        raise InputError(f"target must be one of all, last, got {target!r}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise InputError(f"steps must be an integer >= 1, got {steps!r}")
    steps = int(steps)
    prm = host_params(model, "the guided estimator")
    if prm.p is None:
        raise InputError("chain_tables needs a MarkovModel (per-edge two-state chains)")
    n, E = prm.n, prm.num_edges
    check_physical_memory(check_table_memory(IIDTables, n, E, steps, max_bytes))
    if x_init == "fixed":
        arr = concrete(x0)
        if arr is None or np.shape(arr) != (n,):
            raise InputError(f"x0 must be a concrete array of shape ({n},) for x_init='fixed'")
    S0 = initial_second_moment(x_init, x0, n)
    s = np.asarray(concrete(as_schedule(schedule).step_sizes(steps)), np.float64)
    init_on = np.asarray(concrete(model.initial_on_prob()), np.float64).reshape(E)
    r = marginal_on_probs(prm.p, prm.q, init_on, steps)
    cores: dict = {}

    def core(k):  # the i.i.d. core at step k's marginal law (one for a stationary start)
        key = r[k].tobytes()
        if key not in cores:
            cores[key] = IIDCore(params_from_arrays(IIDCore, n, prm.edges, prm.w, r[k]))
        return cores[key]

    m = np.empty(steps + 1)
    S = core(0).initial_state(S0.copy(), None)
    for k in range(steps + 1):
        m[k] = np.trace(core(k).total(S))
        if k < steps:
            S = core(k).apply(S, float(s[k]))
    with np.errstate(divide="ignore"):
        inv = np.where(m > 0, 1.0 / np.where(m > 0, m, 1.0), 0.0)
    w = inv if target == "all" else np.where(np.arange(steps + 1) == steps, inv, 0.0)
    J = centering(n)
    H = np.empty((steps + 1, n, n))
    H[steps] = w[steps] * J
    for k in range(steps - 1, -1, -1):
        H[k] = w[k] * J + core(k).adjoint(H[k + 1], float(s[k]))
        H[k] = 0.5 * (H[k] + H[k].T)
    return ChainTables(m, w, H, r, s, init_on, target)
