"""The paper's certified almost-sure conditions: Lemma 1, Theorems 1/4, 5 and 7.

Every bound is a :class:`Bound`: its value, whether it certifies consensus below it or divergence
above it, and how it was computed (closed form, enumeration of subgraphs, or a proof that the value
is infinite). All of this is NumPy in float64 on concrete parameters: the bounds are closed forms or
small eigenvalue problems, not traced computations.

Theorem numbers follow docs/theory/almost-sure.md. In the LaTeX source the i.i.d. theorem is
labelled ``thm:thm3-as-consensus-iid`` and the Markov one ``thm:thm3-as-consensus-markov``.

- **Lemma 1 / Theorems 1, 4**: for `tau < 1/(N-1)` every `W(k)` is row stochastic with a positive
  diagonal; expectation, mean-square and almost-sure consensus coincide and hold (any network
  model). The proof only needs `1 - tau indeg_i > 0`, so `tau < 1/max_i indeg_i` is equally valid.
- **Theorem 5** (i.i.d.): almost-sure divergence for `tau > tau_natural = max(tau_sharp, tau_flat)`.
- **Theorem 7** (Markov, complete graphs only): the same with `tilde_tau_flat`.

For `N >= 3`, `tau_sharp = inf` for every graph whose single-edge subgraphs can occur
(docs/theory/almost-sure.md): the divergence certificates of Theorems 5 and 7 are then vacuous
(`inf`), and we say so.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import numpy as np

from .._errors import GraphError, InputError, ModelError
from .._graph import Graph
from .._limits import MAX_ENUMERATED_EDGES as MAX_ENUMERATED_EDGES
from .._network import AbstractNetworkModel, IIDModel, MarkovModel
from .._overflow import check_state_fits
from .._results import AbstractResult
from .._spectral.errors import ProblemTooLargeError
from .._validate import concrete

#: The single-edge confirmation of `tau_sharp = inf` costs `E N^3`; above this it is skipped
#: (the proof for `N >= 3` does not need it).
MAX_CONFIRM_WORK = 2e9
#: The largest N for dense per-subgraph eigenproblems (each `O(N^3)`, `N^2` memory).
MAX_DENSE_NODES = 3000

_CHUNK = 4096


class Bound(AbstractResult):
    """One of the paper's thresholds on the sampling interval, with how it was obtained.

    **Attributes:**

    - `name`: `"tau_lemma1"`, `"tau_indegree"`, `"tau_sharp"`, `"q_star"`, `"tau_flat"`,
      `"tau_natural"` or `"tilde_tau_natural"`.
    - `value`: the threshold (a Python float; `inf` where the condition can never hold).
    - `certifies`: `"consensus below"` (holds for `0 < tau < value`), `"divergence above"` (holds
      for `tau > value`), or `"ingredient"` (a part of another bound: `tau_sharp`, `q_star`).
    - `method`: how the value was computed, in words.
    - `reason`: why the value is what it is (in particular why it is `inf`); `""` if nothing to add.
    - `details`: a dictionary of the numbers behind the value (JSON-serialisable).
    """

    name: str = eqx.field(static=True)
    value: float = eqx.field(static=True)
    certifies: str = eqx.field(static=True)
    method: str = eqx.field(static=True)
    reason: str = eqx.field(static=True)
    details: dict

    @property
    def is_finite(self) -> bool:
        return math.isfinite(self.value)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "value": self.value,
            "certifies": self.certifies,
            "method": self.method,
            "reason": self.reason,
            "details": self.details,
        }


def _bound(name, value, certifies, method, reason="", **details) -> Bound:
    return Bound(name, float(value), certifies, method, reason, dict(details))


# ------------------------------------------------------------------------------ input handling
def _graph_of(obj, what: str) -> Graph:
    if isinstance(obj, Graph):
        return _fits(obj)
    if isinstance(obj, AbstractNetworkModel):
        return _fits(obj.graph)
    raise InputError(
        f"{what}: expected a jaxcons.Graph or a network model, got {type(obj).__name__}"
    )


def _fits(g: Graph) -> Graph:
    """The bounds form `L'JL` (squares of the weights, N terms) in float64: refuse weights whose
    squares overflow there (every bound scales as `1/c` when all weights are multiplied by `c`)."""
    if isinstance(g.weights, np.ndarray) or concrete(g.weights) is not None:
        check_state_fits(np.float64, x0=_np(g.weights), names={"x0": "weights", "square": "L'JL"})
    return g


def _model_of(obj, what: str) -> AbstractNetworkModel:
    if isinstance(obj, AbstractNetworkModel):
        _fits(obj.graph)
        return obj
    raise InputError(
        f"{what}: expected a network model (IIDModel or MarkovModel), got {type(obj).__name__}"
    )


def _np(x) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except Exception:  # a tracer
        raise InputError(
            "the almost-sure bounds need concrete parameters (not traced inside jit/grad/vmap)"
        ) from None


def _weights(g: Graph) -> np.ndarray:
    return _np(g.weights)


def edge_laplacians(g: Graph) -> np.ndarray:
    """Shape `(E, n, n)` float64: the single-edge Laplacians `L_e = a_e e_i (e_i - e_j)'`."""
    w = _weights(g)
    out = np.zeros((g.num_edges, g.n, g.n))
    e = np.arange(g.num_edges)
    out[e, g.dst, g.dst] = w
    out[e, g.dst, g.src] = -w
    return out


# ------------------------------------------------------------------- Lemma 1 and its refinement
def tau_lemma1(model_or_graph) -> Bound:
    """Lemma 1 / Theorems 1 and 4: all consensus notions hold for `0 < tau < 1/(N-1)`.

    **Arguments:**

    - `model_or_graph`: a `Graph` or a network model (any kind: the bound does not depend on the
      edge probabilities).

    **Returns:** a `Bound` certifying consensus below `1/(N-1)` (for a weighted graph
    `1/((N-1) max_e a_e)`, which bounds every weighted in-degree by `(N-1) max_e a_e`).

    **Raises:** `SpanningTreeError` if the graph has no directed spanning tree (A1).

    >>> from jaxcons import paper4
    >>> tau_lemma1(paper4()).value
    0.3333333333333333
    """
    g = _graph_of(model_or_graph, "tau_lemma1")
    g.require_spanning_tree("the Lemma 1 / Theorem 1 bound")
    amax = float(_weights(g).max())
    value = 1.0 / ((g.n - 1) * amax)
    method = "closed form 1/(N-1)" if amax == 1.0 else "closed form 1/((N-1) max_e a_e)"
    return _bound(
        "tau_lemma1",
        value,
        "consensus below",
        method,
        "for tau < 1/(N-1) every W(k) is row stochastic with a positive diagonal, so expectation, "
        "mean-square and almost-sure consensus coincide and hold (Lemma 1, Theorems 1 and 4)",
        n=g.n,
        max_weight=amax,
        interval="open",
    )


def tau_indegree(model_or_graph) -> Bound:
    """The graph-aware form of Lemma 1: consensus for `0 < tau < 1/max_i indeg_i` (weighted).

    The proof of Lemma 1 only needs `1 - tau indeg_i > 0` for every node, so this bound
    is valid and at least as large as `tau_lemma1`.

    **Raises:** `SpanningTreeError` if the graph has no directed spanning tree (A1).

    >>> from jaxcons import paper4
    >>> tau_indegree(paper4()).value
    0.5
    """
    g = _graph_of(model_or_graph, "tau_indegree")
    g.require_spanning_tree("the in-degree bound (Lemma 1)")
    deg = g.in_degree(weighted=True)
    dmax = float(deg.max())
    return _bound(
        "tau_indegree",
        1.0 / dmax,
        "consensus below",
        "closed form 1/max_i indeg_i",
        "for tau < 1/max indeg every row of W(k) = I - tau L(k) is a convex combination, whichever "
        "edges are on (the proof of Lemma 1 only needs 1 - tau indeg_i > 0)",
        max_in_degree=dmax,
        argmax_node=int(np.argmax(deg)),
        interval="open",
    )


# --------------------------------------------------------------------------------- tau_sharp
def subgraph_laplacians(g: Graph, masks) -> np.ndarray:
    """Shape `(M, n, n)`: `L = sum_e b_e L_e` for each row `b` of `masks` (shape `(M, E)`)."""
    masks = np.asarray(masks, dtype=np.float64)
    if masks.ndim != 2 or masks.shape[1] != g.num_edges:
        raise InputError(
            f"masks must have shape (M, {g.num_edges}) (one on/off pattern per row), "
            f"got {masks.shape}"
        )
    return np.einsum("me,eab->mab", masks, edge_laplacians(g))


def sharp_thresholds(laplacians) -> np.ndarray:
    """`inf{tau >= 0 : tau L'JL - JL - L'J >= 0}` for each Laplacian (shape `(M, n, n)` -> `(M,)`).

    With `A = L'JL = (JL)'(JL)` (PSD) and `B = JL + L'J`, `tau A - B` is nondecreasing in `tau`.
    On `ker A = ker JL` the form of `B` vanishes, so `tau A - B >= 0` for some `tau` iff
    `B v = L'J v = 0` for every `v` in `ker JL`; if so the threshold is the largest generalized
    eigenvalue of `(B, A)` on the range of `A` (at least 0), else it is `inf`.
    """
    Ls = np.asarray(laplacians, dtype=np.float64)
    M, n, _ = Ls.shape
    out = np.empty(M)
    for start in range(0, M, _CHUNK):
        L = Ls[start : start + _CHUNK]
        JL = L - L.sum(axis=1, keepdims=True) / n
        B = JL + np.swapaxes(JL, 1, 2)
        _, s, vt = np.linalg.svd(JL)  # JL = U diag(s) Vt; rows of Vt: right singular vectors
        scale = np.maximum(1.0, np.abs(L).sum(axis=(1, 2)))
        tol = 1e-10 * scale[:, None]
        rank = s > tol
        # ker JL: rows of vt with s <= tol. Feasibility: (JL)' v = L'J v = 0 there.
        kern = np.where(rank[:, :, None], 0.0, vt)  # (M, n, n), kernel rows kept
        resid = np.linalg.norm(np.einsum("mab,mka->mkb", JL, kern), axis=(1, 2))
        feasible = resid <= 1e-8 * scale
        sinv = np.where(rank, 1.0 / np.where(rank, s, 1.0), 0.0)
        C = np.einsum("mia,mab,mjb->mij", vt, B, vt) * sinv[:, :, None] * sinv[:, None, :]
        lam = np.linalg.eigvalsh(C)[:, -1]
        out[start : start + len(L)] = np.where(feasible, np.maximum(lam, 0.0), np.inf)
    return out


def tau_sharp_subgraphs(model_or_graph, masks=None) -> np.ndarray:
    """The per-subgraph generalized eigenvalue behind `tau_sharp` (Theorem 5's `s(tau) >= 0`).

    **Arguments:**

    - `model_or_graph`: a `Graph` or a model (its graph is used; no spanning tree needed).
    - `masks`: `None` (all `2^E` subgraphs, `E <= 20`, in the order of the models' modes:
      row `m` has edge `e` iff bit `e` of `m` is set, as in `model.modes()`) or a boolean array
      of shape `(M, E)`.

    **Returns:** shape `(M,)` float64: for each subgraph Laplacian `L`,
    `inf{tau >= 0 : lambda_min(tau L'JL - JL - L'J) >= 0}` (`inf` when no `tau` works).

    >>> from jaxcons import Graph
    >>> tau_sharp_subgraphs(Graph(2, [(0, 1)])).tolist()
    [0.0, 2.0]
    """
    g = _graph_of(model_or_graph, "tau_sharp_subgraphs")
    if masks is None:
        _check_enumerable(g.num_edges, "tau_sharp_subgraphs")
        m = np.arange(1 << g.num_edges)
        masks = ((m[:, None] >> np.arange(g.num_edges)[None, :]) & 1).astype(bool)
    return sharp_thresholds(subgraph_laplacians(g, masks))


def _check_dense_nodes(n: int, what: str) -> None:
    if n > MAX_DENSE_NODES:
        raise ProblemTooLargeError(
            f"{what}: each subgraph needs a dense N x N eigenproblem (N^2 = {n * n:.3g} numbers, "
            f"{8 * n * n * 6 / 2**30:.3g} GiB with its work arrays, about {n**3 / 1e10:.3g} s "
            f"of O(N^3) work each); this is limited to N <= {MAX_DENSE_NODES}"
        )


def _check_enumerable(num: int, what: str) -> None:
    if num > MAX_ENUMERATED_EDGES:
        raise InputError(
            f"{what}: exact enumeration of the 2^{num} subgraphs is limited to at most "
            f"{MAX_ENUMERATED_EDGES} random edges (got {num}); for N >= 3 use method='auto', "
            "which proves tau_sharp = inf without enumeration"
        )


def _support(model_or_graph) -> tuple[np.ndarray, np.ndarray]:
    """(sure, random) edge masks: edges that are always on (i.i.d. q_e = 1) and the others."""
    if isinstance(model_or_graph, IIDModel):
        q = _np(model_or_graph.q)
        sure = q >= 1.0
    else:
        sure = np.zeros(_graph_of(model_or_graph, "tau_sharp").num_edges, bool)
    return sure, ~sure


def tau_sharp(model_or_graph, *, method: str = "auto") -> Bound:
    """Theorem 5's `tau_sharp = max_L inf{tau : lambda_min(tau L'JL - JL - L'J) >= 0}`.

    The maximum runs over the subgraphs `L` that can occur: all `2^E` of them for a Markov model
    or an i.i.d. model with every `q_e < 1`; for an i.i.d. model the edges with `q_e = 1` are always
    on (for `q = 1` the only subgraph is the graph itself).

    **Arguments:**

    - `model_or_graph`: a network model, or a `Graph` (then every subgraph can occur).
    - `method`: `"auto"` (default): for `N >= 3` with every single-edge subgraph possible the value
      is `inf` by the argument of docs/theory/almost-sure.md (confirmed on the `E` single-edge
      subgraphs where that is cheap); otherwise exact enumeration. `"enumerate"`: always
      enumerate (up to 20 random edges), stopping at the
      first subgraph where no `tau` works.

    **Returns:** a `Bound` (`certifies="ingredient"`); `details` names the subgraph attaining the
    maximum (`argmax_edges_on`, a list of edge indices).

    **Raises:** `SpanningTreeError` without a directed spanning tree (A1); `InputError` for more
    than 20 random edges with `method="enumerate"` (or when the shortcut does not apply).

    >>> from jaxcons import Graph, complete
    >>> tau_sharp(Graph(2, [(0, 1), (1, 0)])).value
    2.0
    >>> tau_sharp(complete(3)).value
    inf
    """
    if method not in ("auto", "enumerate"):
        raise InputError(f"method must be 'auto' or 'enumerate', got {method!r}")
    g = _graph_of(model_or_graph, "tau_sharp")
    g.require_spanning_tree("tau_sharp (Theorem 5)")
    sure, rand = _support(model_or_graph)
    E = g.num_edges
    if method == "auto" and g.n >= 3 and not sure.any():
        confirm = float(E) * float(g.n) ** 3 <= MAX_CONFIRM_WORK
        if confirm:
            vals = sharp_thresholds(subgraph_laplacians(g, np.eye(E, dtype=bool)))
        if not confirm or np.all(np.isinf(vals)):
            j, i = g.edges[0]
            k = next(v for v in range(g.n) if v not in (i, j))
            how = (
                "confirmed on the single-edge subgraphs"
                if confirm
                else f"the numerical confirmation (E N^3 = {float(E) * g.n**3:.3g}) skipped"
            )
            return _bound(
                "tau_sharp",
                math.inf,
                "ingredient",
                f"proof for N >= 3 (docs/theory/almost-sure.md), {how}",
                f"for N = {g.n} >= 3 a single-edge subgraph e = (j, i) gives the quadratic form "
                "tau c^2 (1 - 1/N) - 2 c (v_i - mean(v)) with c = v_i - v_j, negative for small "
                "c > 0 when v_i - mean(v) > 0 (e.g. v = -e_k + c e_i, k not in {i, j}); so "
                "lambda_min(tau L'JL - JL - L'J) < 0 for every tau and no tau satisfies "
                "Theorem 5's condition s(tau) >= 0",
                witness_edge=[int(j), int(i)],
                witness_node_k=int(k),
                subgraphs_checked=int(E) if confirm else 0,
                argmax_edges_on=[0],
            )
    nr = int(rand.sum())
    _check_enumerable(nr, "tau_sharp")
    _check_dense_nodes(g.n, "tau_sharp")
    idx_rand = np.flatnonzero(rand)
    best, best_mask = 0.0, np.flatnonzero(sure)
    checked = 0
    total = 2**nr
    for start in range(0, total, _CHUNK):
        codes = np.arange(start, min(total, start + _CHUNK))
        bits = ((codes[:, None] >> np.arange(nr)[::-1]) & 1).astype(bool)
        masks = np.tile(sure, (len(codes), 1))
        masks[:, idx_rand] = bits
        vals = sharp_thresholds(subgraph_laplacians(g, masks))
        checked += len(codes)
        k = int(np.argmax(vals))
        if vals[k] > best:
            best, best_mask = float(vals[k]), np.flatnonzero(masks[k])
        if math.isinf(best):
            break
    if math.isinf(best):
        reason = (
            f"the subgraph with edges {best_mask.tolist()} on has lambda_min(tau L'JL - JL - L'J) "
            "< 0 for every tau (L'J v != 0 for some v in ker JL), so Theorem 5's condition "
            "s(tau) >= 0 never holds"
        )
    else:
        reason = f"attained on the subgraph with edges {best_mask.tolist()} on"
    return _bound(
        "tau_sharp",
        best,
        "ingredient",
        f"exact enumeration of the subgraphs that can occur ({checked} of {total} checked; "
        "largest generalized eigenvalue of (JL + L'J, L'JL) per subgraph)",
        reason,
        subgraphs_checked=checked,
        subgraphs_total=total,
        argmax_edges_on=best_mask.tolist(),
    )


# ----------------------------------------------------------------------- q_star and tau_flat
def _event_probabilities(model: IIDModel) -> tuple[np.ndarray, np.ndarray]:
    """Per edge `e = (j, i)`: `prod (1 - q_e')` over edges into `i` or `j` (the paper's `q_*`
    term), and `P(D_e)`: `e` on, the other edges into `i` off, the edges into `j` off."""
    g = model.graph
    q = _np(model.q)
    dst = g.dst
    if g.num_edges > 4096:  # O(E) by per-node products (the loop below is O(E^2))
        return _event_probabilities_by_node(g, q)
    qstar_e = np.empty(g.num_edges)
    prob_e = np.empty(g.num_edges)
    for e, (j, i) in enumerate(g.edges):
        into = (dst == i) | (dst == j)
        others = into.copy()
        others[e] = False
        qstar_e[e] = float(np.prod(1.0 - q[into]))
        prob_e[e] = float(q[e] * np.prod(1.0 - q[others]))  # no division: q_e = 1 is fine
    return qstar_e, prob_e


def _event_probabilities_by_node(g: Graph, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_event_probabilities` in O(N + E): the edges into `i` and into `j` are disjoint, so
    the product over both is `P_i P_j` with `P_v = prod over edges into v of (1 - q_e)`;
    `P(D_e) = q_e P_i P_j / (1 - q_e)`, taken as `q_e` times the product without `e`."""
    dst, src = np.asarray(g.dst), np.asarray(g.src)
    one_minus = 1.0 - q
    sure = one_minus == 0.0
    with np.errstate(divide="ignore"):
        logs = np.where(sure, 0.0, np.log(np.where(sure, 1.0, one_minus)))
    log_p = np.bincount(dst, weights=logs, minlength=g.n)
    zeros = np.bincount(dst, weights=sure.astype(float), minlength=g.n)  # edges with q_e = 1
    both_log = log_p[dst] + log_p[src]
    both_zeros = zeros[dst] + zeros[src]
    qstar_e = np.where(both_zeros > 0, 0.0, np.exp(both_log))
    others_zeros = both_zeros - sure
    others_log = both_log - logs
    prob_e = q * np.where(others_zeros > 0, 0.0, np.exp(others_log))
    return qstar_e, prob_e


def q_star(model) -> Bound:
    """Theorem 5's `q_* = min over edges (j, i) of (1-q)^{|N_i| + |N_j|}` and `a = q_* q / (1-q)`.

    For per-edge `q_e` the same construction gives `q_* = min_e prod (1 - q_e')` over the edges
    `e'` into `i` or `j`, and `a = min_e P(D_e)` with `D_e` the event "edge `e` on, the other
    edges into `i` off, the edges into `j` off" (for one `q`, `P(D_e) = q (1-q)^{|N_i|+|N_j|-1}`
    and the minimum is `q_* q / (1 - q)`). `a` is computed as that probability, never as `0/0`:
    with `q = 1`, `a = 1` if some edge `(j, i)` has `N_i = {j}` and `N_j` empty, else `a = 0`.

    **Returns:** a `Bound` with `value = q_*` and `details["a"]`.

    **Raises:** `InputError` unless `model` is an `IIDModel`.
    """
    model = _model_of(model, "q_star")
    if not isinstance(model, IIDModel):
        raise ModelError(
            "q_star (Theorem 5) is defined for the i.i.d. model; for the Markov model Theorem 7 "
            "uses q~ = min(1 - p, q) (see tau_flat)"
        )
    qs, pe = _event_probabilities(model)
    a = float(pe.min())
    return _bound(
        "q_star",
        float(qs.min()),
        "ingredient",
        "closed form: min over edges (j, i) of prod (1 - q_e') over the edges into i or j",
        "",
        a=a,
        a_argmin_edge=list(model.graph.edges[int(np.argmin(pe))]),
        per_edge_event_probability=pe.tolist(),
    )


def _flat_closed_form(n: int, a: float, w_min: float = 1.0) -> float:
    """`(1 + (N-1) (2N)^{(1-a)/a}) / w_min`: the root of
    `m(tau) = a log((w_min tau - 1)/(N-1)) - (1-a) log(2N)`."""
    if a <= 0.0:
        return math.inf
    try:
        return (1.0 + (n - 1) * float(2 * n) ** ((1.0 - a) / a)) / w_min
    except OverflowError:
        return math.inf


def m_function(model, tau) -> np.ndarray:
    """Theorem 5's `m(tau) = a log((tau-1)/(N-1)) + (1-a) log(1/(2N))` for `tau > 1` (i.i.d.), or
    Theorem 7's `q~ log((tau-1)/(N-1)) + (1-q~) log(1/(2N))` (Markov).

    On a weighted graph `tau - 1` becomes `w_min tau - 1`, `w_min` the smallest edge weight: on
    the event behind the bound the edge `(j, i)` that carries the largest difference is the
    only one into `i`, and `x_i - x_j` is multiplied by `1 - tau a_ji`, of modulus at least
    `w_min tau - 1` once `w_min tau > 1` (for equal weights `w` this is the unit-weight bound
    at `w tau`, exactly).

    `m(tau) > 0` certifies (with `s(tau) >= 0`) almost-sure divergence; `tau_flat` is its root.
    """
    model = _model_of(model, "m_function")
    tau = np.asarray(tau, dtype=np.float64)
    a = _flat_rate(model)
    n = model.graph.n
    w_min = float(_weights(model.graph).min())
    with np.errstate(divide="ignore", invalid="ignore"):
        return a * np.log((w_min * tau - 1.0) / (n - 1)) + (1.0 - a) * np.log(1.0 / (2 * n))


def _flat_rate(model) -> float:
    if isinstance(model, IIDModel):
        return float(_event_probabilities(model)[1].min())
    _require_complete(model.graph, "Theorem 7 (tilde_tau_flat)")
    return float(min(np.min(1.0 - _np(model.p)), np.min(_np(model.q))))


def _is_complete(g: Graph) -> bool:
    return g.num_edges == g.n * (g.n - 1)


def _require_complete(g: Graph, what: str) -> None:
    if not _is_complete(g):
        raise GraphError(
            f"{what} applies to complete graphs only (all N(N-1) = {g.n * (g.n - 1)} directed "
            f"edges); this graph has N = {g.n} and {g.num_edges} edges. Use the Lyapunov "
            "exponent (lyapunov_exponent, tau_as) for the almost-sure boundary on other graphs"
        )


def tau_flat(model) -> Bound:
    """`tau_flat`, the root of `m(tau)`, in closed form: `1 + (N-1) (2N)^{(1-a)/a}`, divided by
    the smallest edge weight `w_min` on a weighted graph (see `m_function`; for equal weights
    `w`, `W(k) = I - tau L(k)` is the unit-weight update at `w tau`, so the bound is exactly the
    unit-weight one over `w`).

    i.i.d. (Theorem 5): `a = q_* q / (1-q)` (see `q_star`). Markov (Theorem 7, complete graphs
    only): `a = q~ = min(1-p, q)` (minimum over edges), giving `tilde_tau_flat`.
    `a = 0` (possible only with `q_e = 1`) gives `inf`: the event behind the bound never occurs.

    **Raises:** `SpanningTreeError` without (A1); `GraphError` for a Markov model on a graph that
    is not complete.

    >>> from jaxcons import IIDModel, paper4
    >>> tau_flat(IIDModel(paper4(), 0.5)).value == 1 + 3 * 8**7
    True
    """
    model = _model_of(model, "tau_flat")
    g = model.graph
    if isinstance(model, MarkovModel):
        _require_complete(g, "Theorem 7 (tilde_tau_flat)")
    g.require_spanning_tree("tau_flat (Theorems 5, 7)")
    a = _flat_rate(model)
    w_min = float(_weights(g).min())
    value = _flat_closed_form(g.n, a, w_min)
    over = "" if w_min == 1.0 else ", over w_min = min_e a_e"
    if isinstance(model, IIDModel):
        name_a = "a = q_* q / (1 - q)"
        method = f"closed form 1 + (N-1)(2N)^((1-a)/a){over}, a = q_* q/(1-q) (Theorem 5)"
    else:
        name_a = "q~ = min(1 - p, q)"
        method = f"closed form 1 + (N-1)(2N)^((1-q~)/q~){over}, q~ = min(1-p, q) (Theorem 7)"
    if a <= 0.0:
        reason = (
            f"{name_a} = 0: with q_e = 1 no edge (j, i) has i hearing only j while j hears nobody, "
            "so m(tau) = log(1/(2N)) < 0 for every tau and the bound never applies"
        )
    elif math.isinf(value):
        reason = f"{name_a} = {a:g} is so small that (2N)^((1-a)/a) overflows a float64"
    elif w_min == 1.0:
        reason = "m(tau) = a log((tau-1)/(N-1)) + (1-a) log(1/(2N)) > 0 exactly for tau > tau_flat"
    else:
        reason = (
            f"m(tau) = a log((w_min tau - 1)/(N-1)) + (1-a) log(1/(2N)) > 0 exactly for "
            f"tau > tau_flat (w_min = {w_min:g}: the edge that carries the largest difference "
            "multiplies it by 1 - tau a_e, of modulus >= w_min tau - 1)"
        )
    return _bound("tau_flat", value, "divergence above", method, reason, a=a, n=g.n, w_min=w_min)


# ------------------------------------------------------------------------------- tau_natural
def tau_natural(model, *, method: str = "auto") -> Bound:
    """Theorem 5 (i.i.d.) / Theorem 7 (Markov, complete graphs): a.s. divergence for
    `tau > tau_natural = max(tau_sharp, tau_flat)`.

    For `N >= 3` this is `inf` (`tau_sharp = inf`, docs/theory/almost-sure.md): the theorem
    certifies nothing, which the result says. For a Markov model this is Theorem 7's
    `tilde_tau_natural`.

    **Raises:** `SpanningTreeError` without (A1); `GraphError` for a Markov model on a graph that
    is not complete.

    >>> from jaxcons import IIDModel, paper4
    >>> tau_natural(IIDModel(paper4(), 0.5)).value
    inf
    """
    model = _model_of(model, "tau_natural")
    if isinstance(model, MarkovModel):
        return tilde_tau_natural(model, method=method)
    return _natural(model, "tau_natural", "Theorem 5", method)


def tilde_tau_natural(model, *, method: str = "auto") -> Bound:
    """Theorem 7: a.s. divergence of the Markov model on a complete graph for
    `tau > max(tau_sharp, tilde_tau_flat)`, `tilde_tau_flat = 1 + (N-1)(2N)^{(1-q~)/q~}`.

    **Raises:** `ModelError` unless `model` is a `MarkovModel`; `GraphError` unless its graph is
    complete.
    """
    model = _model_of(model, "tilde_tau_natural")
    if not isinstance(model, MarkovModel):
        raise ModelError("tilde_tau_natural (Theorem 7) is for MarkovModel; use tau_natural")
    _require_complete(model.graph, "Theorem 7 (tilde_tau_natural)")
    return _natural(model, "tilde_tau_natural", "Theorem 7", method)


def _natural(model, name: str, thm: str, method: str) -> Bound:
    flat = tau_flat(model)
    sharp = tau_sharp(model, method=method)
    value = max(sharp.value, flat.value)
    which = []
    if math.isinf(sharp.value):
        which.append(f"tau_sharp = inf ({sharp.reason})")
    if math.isinf(flat.value):
        which.append(f"tau_flat = inf ({flat.reason})")
    if which:
        reason = f"{thm} certifies nothing: " + "; ".join(which)
    else:
        reason = f"{thm}: max(tau_sharp = {sharp.value:.6g}, tau_flat = {flat.value:.6g})"
    return _bound(
        name,
        value,
        "divergence above",
        f"max(tau_sharp, tau_flat) ({thm})",
        reason,
        tau_sharp=sharp.value,
        tau_flat=flat.value,
        a=flat.details["a"],
    )


# ------------------------------------------------------------------------------- all of them
class AlmostSureBounds(AbstractResult):
    """All of the paper's almost-sure thresholds for one model.

    **Attributes:** `tau_lemma1`, `tau_indegree`, `tau_sharp`, `tau_flat`, `tau_natural`, `q_star`:
    each a `Bound`, or `None` where the theorem does not apply (then `notes[name]` says why).
    """

    tau_lemma1: Bound
    tau_indegree: Bound
    tau_sharp: Bound | None
    tau_flat: Bound | None
    tau_natural: Bound | None
    q_star: Bound | None
    notes: dict

    def to_dict(self) -> dict:
        out: dict[str, Any] = {}
        details: dict[str, Any] = {}
        names = ("tau_lemma1", "tau_indegree", "tau_sharp", "tau_flat", "tau_natural", "q_star")
        for name in names:
            b = getattr(self, name)
            out[name] = None if b is None else b.value
            details[name] = b.to_dict() if b is not None else {"not_applicable": self.notes[name]}
        out["details"] = details
        return out

    def columns(self) -> dict[str, list]:
        """One row per bound of the paper (`name`, `value`, `certifies`, `method`, `reason`;
        `value` is `None` where the bound does not apply)."""
        names = ("tau_lemma1", "tau_indegree", "tau_sharp", "tau_flat", "tau_natural", "q_star")
        cols: dict[str, list] = {k: [] for k in ("name", "value", "certifies", "method", "reason")}
        for name in names:
            b = getattr(self, name)
            cols["name"].append(name)
            cols["value"].append(None if b is None else b.value)
            cols["certifies"].append(None if b is None else b.certifies)
            cols["method"].append(None if b is None else b.method)
            cols["reason"].append(self.notes[name] if b is None else b.reason)
        return cols


def almost_sure_bounds(model, *, method: str = "auto") -> AlmostSureBounds:
    """Every almost-sure bound of the paper for `model` (`IIDModel` or `MarkovModel`).

    Bounds that do not apply (Theorem 7 on a graph that is not complete, `q_star` for a Markov
    model) are `None`, with the reason in `notes`; no error is raised for them here (call
    `tau_natural` directly to get the error).

    **Raises:** `SpanningTreeError` without a directed spanning tree (A1).

    >>> from jaxcons import IIDModel, paper4
    >>> b = almost_sure_bounds(IIDModel(paper4(), 0.5))
    >>> b.tau_indegree.value, b.tau_natural.value
    (0.5, inf)
    """
    model = _model_of(model, "almost_sure_bounds")
    g = model.graph
    g.require_spanning_tree("the certified almost-sure bounds")
    notes: dict[str, str] = {}
    lem, ind = tau_lemma1(model), tau_indegree(model)
    sharp = tau_sharp(model, method=method)
    qs = None
    if isinstance(model, IIDModel):
        qs = q_star(model)
    else:
        notes["q_star"] = "q_star is Theorem 5's (i.i.d.); Theorem 7 uses q~ = min(1 - p, q)"
    flat = nat = None
    try:
        flat = tau_flat(model)
        nat = tau_natural(model, method=method)
    except GraphError as exc:
        notes["tau_flat"] = notes["tau_natural"] = str(exc)
    return AlmostSureBounds(lem, ind, sharp, flat, nat, qs, notes)
