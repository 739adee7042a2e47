"""Which guided proposal runs, and the call that draws one step with it.

The choices (`default_sampler`, `default_defense`, `model_sampler`, `guided_generator`) are
functions of the model and the tables only; `draw_iid` is the one call through which the
estimator's step reaches every edge-by-edge sampler (`"edges"`, `"grouped"`, `"nodes"`,
`"chain"`).
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError, ModelError
from .._spectral.operators import make_core
from . import guided_edges, proposals
from .tables import guided_tables_type

#: i.i.d. graphs with `2^|E| N^2` at most this sample by modes (one word per step), larger ones
#: edge by edge. Measured on paper4 (`2^4 * 4^2 = 256`): by modes about 3x faster.
MODES_MAX_WORK = 4096
#: The constant defensive scheme (`defense="constant"`): `delta = DEFENSIVE * (K + 1)` added to
#: the value function in the proposal (`Q ∝ P (V_{k+1} + delta)`): the likelihood ratios are
#: then bounded, `L_k <= 1 + (K + 1) / delta` (see docs/theory/guided.md).
DEFENSIVE = 1.0
#: The decaying defensive scheme (`defense="decay"`): `delta_k = DECAY * r_k` at step k,
#: `r_k = sum_{j > k} w_j m_j` the expected value of the future after step k (`K - k` for the
#: cumulative target), so the defensive share of the proposal stays about `DECAY / (1 + DECAY)`
#: at every step instead of growing to nearly all of it at the last steps (as a constant does).
DECAY = 1.0
#: The terminal scheme (`defense="terminal"`, the default of the i.i.d. modes sampler): the
#: proposal follows the value function of the cumulative target with the last step's weight
#: `w_K` multiplied by `TERMINAL` (`proposal_weights`), and the decaying term
#: `delta_k = TERMINAL_DECAY * r_k` of those weights. Most of the variance of the estimate at
#: k = K comes from the defensive share of the first steps (a path that a model-drawn mode
#: took towards consensus early contributes nearly nothing at K); the weight on the last step
#: steers the proposal towards it, and with it a smaller defensive share keeps the i.i.d.
#: paper4 cases' per-step intervals covering (benchmarks/estimators.py measures the schemes).
TERMINAL = 5.0
TERMINAL_DECAY = 0.4
#: The defensive schemes of `GuidedEstimator.build(defense=...)`.
DEFENSES = ("terminal", "decay", "constant", "none")


def proposal_weights(tables, scheme: str) -> np.ndarray:
    """Shape `(K+1,)` float64: the running-cost weights of the value function the proposal of
    `scheme` follows: `tables.weights`, with `w_K` times `TERMINAL` for `"terminal"`."""
    w = np.array(tables.weights, np.float64)
    if scheme == "terminal":
        w[-1] *= TERMINAL
    return w


def proposal_tables(prm, tables, scheme: str):
    """The tables whose value function the proposal of `scheme` follows: `tables` itself, or
    for `"terminal"` the adjoint recursion again with `proposal_weights` (the same model
    `prm`, step sizes and exact moments `m_k`; the estimates stay those of `tables`)."""
    if scheme != "terminal":
        return tables
    if not getattr(tables, "exact", True):
        raise InputError("defense='terminal' needs the exact tables (guided_tables)")
    w = proposal_weights(tables, scheme)
    s = np.asarray(tables.step_sizes, np.float64)
    m = np.asarray(tables.m, np.float64)
    return type(tables).adjoint_recursion(make_core(prm), w, s, m, tables.init_modes, tables.target)


def defense_terms(tables, scheme: str) -> np.ndarray:
    """Shape `(K,)` float64: the defensive term `delta_k` of each step under `scheme` (one of
    `DEFENSES`), non-increasing in k (what the bound `L_k (V_k + delta_k) <= V_0 + delta_0`
    needs, `V` the value function of `proposal_tables`)."""
    K = tables.steps
    if scheme == "none":
        return np.zeros(K)
    if scheme == "constant":
        return np.full(K, DEFENSIVE * (K + 1))
    if scheme in ("decay", "terminal"):
        wm = proposal_weights(tables, scheme) * np.asarray(tables.m, np.float64)
        after = np.cumsum(wm[::-1])[::-1]  # after[j] = sum_{i >= j} w_i m_i
        r = np.concatenate([after[1:], [0.0]])[:K]  # r_k = sum_{j > k} w_j m_j
        c = DECAY if scheme == "decay" else TERMINAL_DECAY
        return c * np.maximum.accumulate(r[::-1])[::-1]  # non-increasing despite rounding
    raise InputError(f"defense must be one of {', '.join(DEFENSES)}, got {scheme!r}")


#: The Markov surrogate (`"chain"`) on graphs with at least this many nodes reads a float32
#: table (its matrix products pay there), float64 below.
GROUPED_MIN_NODES = 64
#: The samplers of `GuidedEstimator.build(sampler=...)`.
SAMPLERS = ("edges", "grouped", "nodes", "modes", "chain")
#: The grouped sampler's tile holds a few `(E, T)` float64 arrays per step: at most this many
#: edge-path entries per tile (the tile bound; a function of the graph only).
GROUPED_TILE_ENTRIES = 1 << 23
#: The nodes sampler forms each edge's values inside its loop from the `(N, T)` states and
#: updates the `(N, T)` products `H y` after every node: at most this many node-path entries per
#: tile keep those arrays (a few float64 and float32 copies) in a core's cache (the tile bound;
#: the graph only). On er:80 the 512-path tile this gives ran faster per path than 1024 paths.
NODES_TILE_ENTRIES = 1 << 16


def default_defense(tables, sampler: str) -> str:
    """The defensive scheme: with the modes sampler and the cumulative target (small graphs,
    where a few modes reach or nearly reach consensus and, without a defensive term, rare large
    weights skew the per-step estimates) `"terminal"` for the i.i.d. model and `"decay"` for
    the Markov one (the smaller defensive share of `"terminal"` leaves the intervals of its
    middle steps under-covering on the Markov paper4 cases; benchmarks/estimators.py measures
    the schemes side by side). `"none"` for the edge-by-edge samplers (large graphs, where the
    coverage holds without it and a defensive term costs variance) and for `target="last"`
    (whose zero variance needs the exact value function)."""
    if tables.target != "all" or sampler != "modes":
        return "none"
    return "decay" if tables.mode_dependent else "terminal"


def default_sampler(tables_type, n: int, num_edges: int) -> str:
    """`"modes"` where the model's mode depends on the previous one (`tables_type.mode_dependent`:
    the Markov model) and for small i.i.d. graphs (`MODES_MAX_WORK`); every other i.i.d. graph
    `"nodes"` (edge by edge by destination node, each edge's values formed in the loop, `H y`
    kept by matrix products: `proposals.iid_nodes_step`). `"edges"` (one rank-one update of
    `H y` per edge) and `"grouped"` (blocks of destinations: `proposals.iid_grouped_step`) draw
    the same law and are there on request (benchmarks/guided_scale.py compares them)."""
    small = num_edges <= 12 and (1 << num_edges) * n * n <= MODES_MAX_WORK
    if tables_type.mode_dependent or small:
        return "modes"
    return "nodes"


def model_sampler(model) -> str:
    """The sampler `GuidedEstimator.build` takes by default for `model` with the exact tables
    where they are feasible: `"modes"` or `"chain"` (Markov: by modes where all `2^|E|` modes
    fit `MARKOV_MAX_WORK`), else `default_sampler`."""
    tables_type = guided_tables_type(model)
    n, E = model.graph.n, model.graph.num_edges
    if tables_type.mode_dependent:
        return "modes" if (1 << min(E, 62)) * n * n <= MARKOV_MAX_WORK else "chain"
    return default_sampler(tables_type, n, E)


def guided_generator(model) -> str:
    """The generator `rng="auto"` takes for a guided run of `model`: `"threefry2x32-20"` where
    the proposal samples whole modes (one word per path-step), `"xoshiro128++"` where it draws
    edge by edge (one word per edge and path-step: there the words are a large share of the
    step, and xoshiro128++ costs a fraction of Threefry's operations). Either keeps every word
    a function of `(seed, path, step, word)`; a function of the model only."""

    try:
        sampler = model_sampler(model)
    except (AttributeError, ModelError):  # no guided tables: the plain fallback's generator
        return "threefry2x32-20"
    return "threefry2x32-20" if sampler == "modes" else "xoshiro128++"


#: Largest per-path-step work `2^|E| N^2` of the Markov proposal (all modes are evaluated).
MARKOV_MAX_WORK = 1 << 20


def draw_iid(sampler: str, x, table, s, q, a, src: tuple, dst: tuple, words, *, delta, unroll):
    """One step's edge bits from the edge-by-edge `sampler` (`"edges"`, `"grouped"`, `"nodes"`
    or `"chain"`, the last with `q` shape `(E, T)`: each path's Markov on-probabilities) given
    the states `x` `(N, T)`, the step's table `table` `(N, N)` (`H_{k+1}`, its products in the
    table's dtype), step size `s` and the words `(E, T)`.

    **Returns:** `(b, log_ratio)`: shape `(E, T)` bool and `(T,)` float64.
    """
    args = (x, table, s, q, a, np.array(src), np.array(dst), words)
    if sampler == "edges":
        b, lr, _ = guided_edges.iid_edges_step(*args, delta=delta, unroll=unroll)
    elif sampler == "nodes":
        b, lr, _, _ = proposals.iid_nodes_step(*args, delta=delta, gemm_dtype=table.dtype)
    elif sampler in ("grouped", "chain"):
        b, lr, _ = proposals.iid_grouped_step(*args, delta=delta, gemm_dtype=table.dtype)
    else:
        raise InputError(f"draw_iid takes an edge-by-edge sampler, got {sampler!r}")
    return b, lr
