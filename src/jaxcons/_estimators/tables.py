"""Exact tables of the guided estimator: the forward second moments and the adjoint recursion.

Notation (docs/theory/guided.md): `m_k = E||d(k)||^2` (exact, forward), the running cost
`c_k(x) = w_k ||J x||^2` with `w_k = 1 / m_k` (`target="all"`, the weighted cumulative objective
`F = sum_k ||d(k)||^2 / m_k`) or `w_k = [k = K] / m_K` (`target="last"`: only the last step), and
the value function `V_k(x) = E[sum_{j >= k} c_j(x_j) | x_k = x] = x' H_k x`:

- i.i.d.: `H_K = w_K J`, `H_k = w_k J + E[W_k' H_{k+1} W_k]`, in closed form
  `E[W'HW] = H - s (Lq'H + H Lq) + s^2 (Lq'H Lq + sum_e q_e (1 - q_e) L_e'H L_e)`, `N x N` each.
- Markov: one `H_k^s` per mode `s` (the graph used by `W_k`):
  `H_k^s = w_k J + U_k^s`, `U_k^s = W_s' (sum_t Pi(s, t) H_{k+1}^t) W_s` (the value of the
  future after step `k`), `U_K^s = 0`; the table stores `U_k^s`, shape `(M, N, N)` per step.

`s_k` are the schedule's step sizes (`Schedule.step_sizes`: periodic schedules and the `exp`
variant). Everything here is host side, NumPy float64. The tables need `(K+1) N^2` numbers
(i.i.d.) or `(K+1) 2^|E| N^2` (Markov); `check_table_memory` refuses before any work when that
does not fit and says what it needs. The model says which tables it has
(`guided_tables_type(model)`): `IIDTables` or `MarkovTables`.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import ClassVar

import numpy as np

from .._errors import InputError, ModelError
from .._network import IIDModel, MarkovModel
from .._schedule import as_schedule
from .._spectral.errors import ProblemTooLargeError
from .._spectral.memory import available_bytes, check_markov_memory
from .._spectral.operators import host_params, make_core
from .._spectral.params import centering, disagreement
from .._validate import concrete

#: Initial-state laws and their second moments `E[x0 x0']` (only `J E[x0 x0'] J` matters).
X_INITS = ("fixed", "normal", "uniform")
TARGETS = ("all", "last")


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


#: The guided estimator's table budget (bytes): a fixed constant, so that whether a run is
#: guided (`estimator="auto"`) depends on its arguments only, never on the machine's free memory.
TABLE_BUDGET_BYTES = 4 << 30
#: The dtype of the i.i.d. table the grouped sampler reads (`H_{k+1}` for its matrix products):
#: half the memory of float64; the likelihood ratios stay exact whatever the table's precision.
GROUPED_TABLE_DTYPE = np.float32


def default_table_bytes() -> int:
    """The default table budget, `TABLE_BUDGET_BYTES` (a constant, not the free memory)."""
    return TABLE_BUDGET_BYTES


def table_bytes(tables_type, n: int, num_edges: int, steps: int) -> int:
    """Bytes of the guided estimator's tables over `steps` steps (`check_table_memory`)."""
    need = 8 * tables_type.table_numbers(n, num_edges, steps)
    return need + 8 * tables_type.work_numbers(n, num_edges)


def check_table_memory(tables_type, n: int, num_edges: int, steps: int, max_bytes=None) -> int:
    """Raise `ProblemTooLargeError` (before any work) when the `H_k` table of `tables_type`
    (`IIDTables`, `MarkovTables`: `guided_tables_type(model)`) exceeds the budget `max_bytes`
    (default `TABLE_BUDGET_BYTES`). A function of the arguments only: the free memory is
    checked where the tables are built (`check_physical_memory`).

    **Returns:** the bytes the table needs.
    """
    need = table_bytes(tables_type, n, num_edges, steps)
    limit = default_table_bytes() if max_bytes is None else int(max_bytes)
    cap = "TABLE_BUDGET_BYTES" if max_bytes is None else max_bytes
    if need > limit:
        raise ProblemTooLargeError(
            f"the guided estimator's table H_k needs {tables_type.size_text(n, num_edges, steps)} "
            f"float64 numbers, about {_gib(need)}, more than the {_gib(limit)} allowed "
            f"(max_bytes={cap}); use fewer steps{tables_type.smaller_hint}, or estimator='plain'"
        )
    return need


def check_physical_memory(need: int, what: str = "the guided estimator's tables") -> None:
    """Raise `ProblemTooLargeError` when `need` bytes exceed this machine's free memory: an
    error that says what is needed, never a different estimator."""
    have = available_bytes()
    if need > have:
        raise ProblemTooLargeError(
            f"{what} need about {_gib(need)} of memory and this machine has {_gib(have)} free; "
            "free memory, use fewer steps, or estimator='plain'"
        )


def initial_second_moment(x_init: str, x0, n: int) -> np.ndarray:
    """`J E[x0 x0'] J`, shape `(n, n)`: fixed `x0`; `"normal"` (`E[x0 x0'] = I`);
    `"uniform"` (`I/12 + 11'/4`)."""
    J = centering(n)
    if x_init == "fixed":
        d = disagreement(x0)
        return np.outer(d, d)
    if x_init == "normal":
        return J.copy()
    if x_init == "uniform":
        return J / 12.0
    raise InputError(f"x_init must be one of {', '.join(X_INITS)}, got {x_init!r}")


@dataclasses.dataclass(frozen=True)
class GuidedTables:
    """The exact tables of the guided estimator (host, float64); the model says which kind it
    has (`guided_tables_type(model)`: `IIDTables` or `MarkovTables`), and the subclass carries
    what differs between them (table size, the adjoint recursion, the proposal's inputs).

    **Attributes:**

    - `m`: shape `(K+1,)`, the exact `E||d(k)||^2` (forward recursion).
    - `weights`: shape `(K+1,)`, the running-cost weights `w_k` (`1/m_k`, or only `w_K`).
    - `H`: i.i.d. only (else `None`), shape `(K+1, N, N)`, the `H_k`.
    - `U`: Markov only (else `None`), shape `(K+1, M, N, N)`, the `U_k^s = H_k^s - w_k J`, modes
      `s` in binary order (edge 0 is the most significant bit of the mode index; 1 = on).
    - `step_sizes`: shape `(K,)`, the `s_k` of `W_k = I - s_k L(k)`.
    - `init_modes`: Markov only, shape `(M,)`, the law of the first mode (else `None`).
    - `target`: `"all"` or `"last"`.

    **Class attributes:** `mode_dependent` (whether the law of a step's graph depends on the
    previous one: the proposal then samples whole modes, conditioned on the previous mode),
    `smaller_hint` (the memory message's advice besides fewer steps).
    """

    m: np.ndarray
    weights: np.ndarray
    H: np.ndarray | None
    U: np.ndarray | None
    step_sizes: np.ndarray
    init_modes: np.ndarray | None
    target: str

    mode_dependent: ClassVar[bool] = False
    smaller_hint: ClassVar[str] = ""

    @property
    def steps(self) -> int:
        return int(self.m.shape[0] - 1)

    @staticmethod
    def table_numbers(n: int, num_edges: int, steps: int) -> int:
        """Float64 numbers of the table over `steps` steps."""
        raise NotImplementedError

    @staticmethod
    def work_numbers(n: int, num_edges: int) -> int:
        """Float64 numbers of the recursion's working copies (besides the table)."""
        return 0

    @staticmethod
    def size_text(n: int, num_edges: int, steps: int) -> str:
        """The table's size as a formula with its numbers (for messages)."""
        raise NotImplementedError

    @staticmethod
    def initial_modes(core, on_prob) -> np.ndarray | None:
        """The law of the first mode, shape `(M,)`, where the recursion needs it (else `None`)."""
        return None

    @staticmethod
    def exact_cost(n: int, num_edges: int, steps: int) -> tuple[int, float]:
        """`(state numbers, operations)` of the exact second-moment recursion over `steps`."""
        raise NotImplementedError

    @staticmethod
    def check_exact_memory(core, what: str) -> None:
        """Raise `ProblemTooLargeError` where the exact recursion's working state does not fit."""

    @staticmethod
    def mode_law(prm, core, on_prob) -> np.ndarray:
        """Shape `(2^|E|,)`: the law of the first step's mode (edge 0 the most significant bit;
        small graphs only), for the enumeration of the modes (the exact fourth moment)."""
        raise NotImplementedError

    @staticmethod
    def mode_transition(core) -> np.ndarray:
        """Shape `(2^|E|, 2^|E|)`: `Pi[s, t]`, the law of a step's mode given the previous one
        (`mode_dependent` models only; small graphs)."""
        raise NotImplementedError

    @classmethod
    def adjoint_recursion(cls, core, w, s, m, init_modes, target) -> GuidedTables:
        """The tables from the forward moments `m`, the weights `w` and the step sizes `s`."""
        raise NotImplementedError

    def H_at(self, k: int) -> np.ndarray:
        """`H_k`: shape `(N, N)` (i.i.d.) or `(M, N, N)` (Markov, `H_k^s = U_k^s + w_k J`)."""
        raise NotImplementedError

    def value0(self, x0) -> float:
        """`V_0(x0)` (Markov: `sum_s mu(s) V_0^s(x0)`); `K + 1` on average over `x0`."""
        raise NotImplementedError

    def proposal_inputs(self, prm, sampler: str) -> tuple:
        """`(table, P, init)` of the guided proposal with `sampler` (`"edges"` or `"modes"`):
        the per-step table (`(K, N, N)` `H_{k+1}` or `(K, M, N, N)` values of the modes), the
        `(E, 2, 2)` transition matrices of the modes (or `None`) and the first mode's law."""
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class IIDTables(GuidedTables):
    """The tables of the i.i.d. model: one `H_k`, `N x N`, per step."""

    @staticmethod
    def table_numbers(n: int, num_edges: int, steps: int) -> int:
        # the float64 H_k, and the proposal's copy of H_1..H_K (float64 for the edge-by-edge
        # sampler; float32 on the host and on the device for the grouped one)
        return (2 * steps + 1) * n * n

    @staticmethod
    def size_text(n: int, num_edges: int, steps: int) -> str:
        return f"(K+1) N^2 + K N^2 = {2 * steps + 1} * {n}^2"

    @staticmethod
    def exact_cost(n: int, num_edges: int, steps: int) -> tuple[int, float]:
        return n * n, float(steps) * (2.0 * n * num_edges + 6.0 * n * n)

    @staticmethod
    def mode_law(prm, core, on_prob) -> np.ndarray:
        modes = np.array(list(itertools.product([0, 1], repeat=prm.num_edges)), dtype=np.float64)
        return np.prod(np.where(modes == 1, prm.q, 1 - prm.q), 1)

    @classmethod
    def adjoint_recursion(cls, core, w, s, m, init_modes, target) -> IIDTables:
        steps, n = m.shape[0] - 1, core.n
        J = centering(n)
        H = np.empty((steps + 1, n, n))
        H[steps] = w[steps] * J
        for k in range(steps - 1, -1, -1):
            H[k] = w[k] * J + core.adjoint(H[k + 1], float(s[k]))
            H[k] = 0.5 * (H[k] + H[k].T)
        return cls(m, w, H, None, s, init_modes, target)

    def H_at(self, k: int) -> np.ndarray:
        return self.H[k]

    def value0(self, x0) -> float:
        x = np.asarray(x0, np.float64)
        return float(x @ self.H[0] @ x)

    def proposal_inputs(self, prm, sampler: str) -> tuple:
        if sampler == "edges":
            return np.asarray(self.H[1:], np.float64), None, None
        if sampler in ("grouped", "nodes"):
            return np.asarray(self.H[1:], GROUPED_TABLE_DTYPE), None, None
        # by modes: U_k^t = W_t' H_{k+1} W_t for every mode t; the prior P(t) at every step
        E = prm.num_edges
        modes = ((np.arange(1 << E)[:, None] >> (E - 1 - np.arange(E))) & 1).astype(float)
        Le = np.zeros((E, prm.n, prm.n))
        Le[np.arange(E), prm.dst, prm.dst] = prm.w
        Le[np.arange(E), prm.dst, prm.src] = -prm.w
        Lm = np.einsum("me,eab->mab", modes, Le)
        W = np.eye(prm.n) - self.step_sizes[:, None, None, None] * Lm[None]  # (K,M,N,N)
        table = np.einsum("kmai,kab,kmbj->kmij", W, self.H[1:], W)
        P = np.zeros((E, 2, 2))  # unused: the prior is the same law at every step
        init = np.prod(np.where(modes == 1, prm.q, 1 - prm.q), 1)
        return table, P, init


@dataclasses.dataclass(frozen=True)
class MarkovTables(GuidedTables):
    """The tables of the Markov model: one `U_k^s`, `N x N`, per step and mode."""

    mode_dependent: ClassVar[bool] = True
    smaller_hint: ClassVar[str] = " or a graph with fewer edges"

    @staticmethod
    def table_numbers(n: int, num_edges: int, steps: int) -> int:
        return (steps + 1) * (n * n * (1 << num_edges))

    @staticmethod
    def work_numbers(n: int, num_edges: int) -> int:
        return 4 * (1 << num_edges) * n * n  # working copies of the recursion

    @staticmethod
    def size_text(n: int, num_edges: int, steps: int) -> str:
        return f"(K+1) 2^|E| N^2 = {steps + 1} * 2^{num_edges} * {n}^2"

    @staticmethod
    def initial_modes(core, on_prob) -> np.ndarray:
        return core.mode_probs(on_prob).reshape(-1)

    @staticmethod
    def exact_cost(n: int, num_edges: int, steps: int) -> tuple[int, float]:
        M = 1 << num_edges
        return M * n * n, float(steps) * M * n * n * (4.0 * num_edges + 6.0)

    @staticmethod
    def check_exact_memory(core, what: str) -> None:
        check_markov_memory(core.E, core.n, 6, None, what)

    @staticmethod
    def mode_law(prm, core, on_prob) -> np.ndarray:
        return core.mode_probs(on_prob).reshape(-1)

    @staticmethod
    def mode_transition(core) -> np.ndarray:
        return core.pi_matrix()

    @classmethod
    def adjoint_recursion(cls, core, w, s, m, init_modes, target) -> MarkovTables:
        steps, n, E = m.shape[0] - 1, core.n, core.E
        J = centering(n)
        M = core.num_modes
        U = np.empty((steps + 1, M, n, n))
        U[steps] = 0.0
        for k in range(steps - 1, -1, -1):
            nxt = (U[k + 1] + w[k + 1] * J).reshape((2,) * E + (n, n))
            cur = core.adjoint(nxt, float(s[k])).reshape(M, n, n)
            U[k] = 0.5 * (cur + np.swapaxes(cur, -1, -2))
        return cls(m, w, None, U, s, init_modes, target)

    def H_at(self, k: int) -> np.ndarray:
        n = self.U.shape[-1]
        return self.U[k] + self.weights[k] * centering(n)

    def value0(self, x0) -> float:
        x = np.asarray(x0, np.float64)
        return float(self.init_modes @ np.einsum("i,sij,j->s", x, self.H_at(0), x))

    def proposal_inputs(self, prm, sampler: str) -> tuple:
        table = np.asarray(self.U[: self.steps], np.float64)
        P = make_core(prm).transition_matrices()
        return table, P, np.asarray(self.init_modes, np.float64)


def forward_moments(core, steps, s, S0, on_prob=None) -> np.ndarray:
    """`E||d(k)||^2`, `k = 0..steps`, from `J E[x0 x0'] J = S0` (the linear recursion; the
    core says how the model's state starts from `S0` and the initial edge law `on_prob`)."""
    state = core.initial_state(S0.copy(), on_prob)
    m = np.empty(steps + 1)
    for k in range(steps + 1):
        m[k] = np.trace(core.total(state))
        if k < steps:
            state = core.apply(state, float(s[k]))
    return m


def guided_tables(
    model,
    schedule,
    steps: int,
    *,
    x_init: str = "fixed",
    x0=None,
    target: str = "all",
    max_bytes: int | None = None,
) -> GuidedTables:
    """The exact forward moments `m_k` and the adjoint table `H_k` of the guided estimator.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (concrete parameters; Markov uses its `init` law).
    - `schedule`: a `Schedule` or a step size / periodic sequence of them.
    - `steps`: `K >= 1`.
    - `x_init`: `"fixed"` (then `x0`, shape `(N,)`), `"normal"` or `"uniform"`.
    - `target`: `"all"` (every step weighted by `1/m_k`: bounded relative variance at every
      step) or `"last"` (`H_K = J`, no running term: zero variance for `E||d(K)||^2` alone).
    - `max_bytes`: the table budget (default `TABLE_BUDGET_BYTES`, a constant).

    **Returns:** `GuidedTables`.

    **Raises:** `ProblemTooLargeError` when the table exceeds the budget or the free memory
    (before any work),
    `InputError` on bad arguments.
    """
    if target not in TARGETS:
        raise InputError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise InputError(f"steps must be an integer >= 1, got {steps!r}")
    steps = int(steps)
    sched = as_schedule(schedule)
    prm = host_params(model, "the guided estimator")
    tables_type = guided_tables_type(model)
    n, E = prm.n, prm.num_edges
    check_physical_memory(check_table_memory(tables_type, n, E, steps, max_bytes))
    if x_init == "fixed":
        arr = concrete(x0)
        if arr is None or np.shape(arr) != (n,):
            raise InputError(f"x0 must be a concrete array of shape ({n},) for x_init='fixed'")
    S0 = initial_second_moment(x_init, x0, n)
    core = make_core(prm)
    s = np.asarray(concrete(sched.step_sizes(steps)), np.float64)
    on_prob = np.asarray(concrete(model.initial_on_prob()), np.float64)
    m = forward_moments(core, steps, s, S0, on_prob)
    with np.errstate(divide="ignore"):
        inv = np.where(m > 0, 1.0 / np.where(m > 0, m, 1.0), 0.0)
    w = inv if target == "all" else np.where(np.arange(steps + 1) == steps, inv, 0.0)
    init_modes = tables_type.initial_modes(core, on_prob)
    return tables_type.adjoint_recursion(core, w, s, m, init_modes, target)


#: The exact guided tables of each model type (`guided_tables_type`); a new model type with an
#: exact second-moment recursion registers its tables class here (`register_guided_tables`).
GUIDED_TABLES: dict[type, type] = {IIDModel: IIDTables, MarkovModel: MarkovTables}


def register_guided_tables(model_type: type, tables: type) -> None:
    """Make `tables` (a `GuidedTables` subclass) the exact tables of `model_type`."""
    if not (isinstance(tables, type) and issubclass(tables, GuidedTables)):
        raise InputError(f"tables must be a GuidedTables subclass, got {tables!r}")
    GUIDED_TABLES[model_type] = tables


def guided_tables_type(model) -> type:
    """The `GuidedTables` class of `model` (the registry entry of its type or of the nearest
    registered base class); `ModelError` for a model without an exact recursion."""
    for t in type(model).__mro__:
        if t in GUIDED_TABLES:
            return GUIDED_TABLES[t]
    raise ModelError(
        f"{type(model).__name__} has no guided estimator (no exact second-moment recursion)"
    )
