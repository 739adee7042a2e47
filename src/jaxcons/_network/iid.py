"""Assumption (A2): each edge is on independently with probability `q_e` at every step."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._errors import ModelError
from .._graph import Graph
from .._validate import MIN_PROBABILITY, check_range, concrete
from . import arrays, draw_tables
from .base import (
    AbstractNetworkModel,
    as_model_graph,
    as_param,
    choose_group,
    draw_grouped_independent,
    edge_attribute,
    resolve_draw_group,
)


def _per_edge(name: str, value, graph: Graph) -> Float[Array, " E"]:
    """Broadcast a scalar or an `(E,)` array to shape `(E,)`: float64 NumPy when concrete,
    tracers pass through (for `jax.grad` / `jax.vmap` over the parameters)."""
    arr = as_param(value)
    if jnp.ndim(arr) == 0:
        if isinstance(arr, np.ndarray):
            return np.full(graph.num_edges, arr, dtype=np.float64)
        return jnp.broadcast_to(arr, (graph.num_edges,))
    if arr.shape != (graph.num_edges,):
        raise ModelError(
            f"{name} must be a scalar or have shape ({graph.num_edges},) (one per edge), "
            f"got shape {arr.shape}"
        )
    return arr


def _per_node(name: str, value, graph: Graph) -> Float[Array, " E"]:
    """Map a per-node array of shape `(n,)` to the edges into each node."""
    arr = as_param(value)
    if jnp.shape(arr) != (graph.n,):
        raise ModelError(
            f"{name} must have shape ({graph.n},) (one per node), got {jnp.shape(arr)}"
        )
    return arr[np.asarray(graph.dst)]


class IIDModel(AbstractNetworkModel):
    """i.i.d. Bernoulli edges (A2): `b_e(k) ~ Bernoulli(q_e)`, independent over edges and steps.

    **Arguments:**

    - `graph`: the `Graph`, or anything `jaxcons.as_graph` accepts (a networkx graph too).
    - `q`: on-probability, a scalar or shape `(E,)` (per edge), each in `(0, 1]`. When neither
      `q` nor `q_node` is given, a networkx `graph` supplies it as the edge attribute `q`.
    - `q_node`: alternatively shape `(n,)`: `q(i)` for every edge into node `i`.
    - `draw_group`: how many consecutive edges the simulator draws from one random word:
      `None` (default: the cheapest of 1, 2, 4 for which every mode of a group has probability
      0 or at least `2^-16`), or 1, 2, 4. A group's mode is drawn against its cumulative mode
      probabilities, exact to `2^-32` per mode as the one-edge draw is per edge
      (`jaxcons._network.base.mode_thresholds`); 1 draws each edge from its own word.

    `q` is stored per edge, as a leaf (float64 NumPy when concrete): `jax.grad` with respect to
    it (or to a scalar that builds the model) works.

    >>> from jaxcons import paper4
    >>> IIDModel(paper4(), 0.5).q.tolist()
    [0.5, 0.5, 0.5, 0.5]
    """

    graph: Graph
    q: Float[Array, " E"]
    draw_group: int = eqx.field(static=True)

    def __init__(self, graph: Graph, q=None, *, q_node=None, draw_group=None):
        if q is None and q_node is None:
            q = edge_attribute(graph, "q")
        graph = as_model_graph(graph)
        if (q is None) == (q_node is None):
            raise ModelError("give exactly one of q (scalar or per edge) and q_node (per node)")
        if q is not None:
            check_range("q", q, lo=0.0, hi=1.0, floor=MIN_PROBABILITY, error=ModelError)
            self.q = _per_edge("q", q, graph)
        else:
            check_range("q_node", q_node, lo=0.0, hi=1.0, floor=MIN_PROBABILITY, error=ModelError)
            self.q = _per_node("q_node", q_node, graph)
        self.graph = graph
        self.draw_group = resolve_draw_group(
            draw_group, lambda: choose_group(self.q, graph.num_edges, markov=False)
        )

    @property
    def kind(self) -> str:
        return "iid"

    @property
    def memoryless(self) -> bool:
        return True

    @property
    def words_per_step(self) -> int:
        return -(-self.graph.num_edges // self.draw_group)

    def draw_initial(self, words) -> tuple:
        return draw_grouped_independent(words, self.q, self.draw_group)

    def draw_next(self, words, prev) -> tuple:
        return draw_grouped_independent(words, self.q, self.draw_group)

    def draw_initial_array(self, words):
        return arrays.draw_independent(words, self.q, self.draw_group)

    def draw_next_array(self, words, prev):
        return arrays.draw_independent(words, self.q, self.draw_group)

    def draw_tables(self, traced: bool = False):
        t = draw_tables
        make = t.traced_independent_table if traced else t.host_independent_table
        table = make(self.q, self.draw_group)
        return table, table

    def drawn_probabilities(self) -> np.ndarray:
        return np.asarray(self.q, np.float64)

    def stationary_on_prob(self) -> Float[Array, " E"]:
        return self.q

    def initial_on_prob(self) -> Float[Array, " E"]:
        return self.q

    def next_on_prob(self, b: Bool[Array, " E *batch"]) -> Float[Array, " E *batch"]:
        q = jnp.reshape(self.q, jnp.shape(self.q) + (1,) * (jnp.ndim(b) - 1))
        return jnp.broadcast_to(q, jnp.shape(b))

    def with_q(self, q) -> IIDModel:
        return IIDModel(self.graph, q)

    def describe(self) -> dict:
        return {"kind": "iid", "q": _to_list(self.q), "draw_group": self.draw_group}

    # --- analysis interface ---
    def analysis_leaves(self) -> tuple:
        return self.graph.weights, self.q, None


def _to_list(x):
    c = concrete(x)
    return None if c is None else np.asarray(c, dtype=np.float64).tolist()
