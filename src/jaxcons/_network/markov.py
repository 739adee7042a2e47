"""Assumption (A4): each edge is its own two-state Markov chain (failure `p_e`, recovery `q_e`)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._errors import ModelError
from .._graph import Graph
from .._validate import MIN_PROBABILITY, check_range
from . import arrays, draw_tables
from .base import (
    AbstractNetworkModel,
    as_model_graph,
    choose_group,
    draw_grouped_independent,
    draw_grouped_two_state,
    resolve_draw_group,
)
from .base import edge_attribute as _edge_attribute
from .iid import _per_edge, _to_list

_INITS = ("stationary", "on", "off")


class MarkovModel(AbstractNetworkModel):
    """Per-edge two-state Markov chains (A4), independent across edges.

    Edge `e` goes off with probability `p_e = P(on -> off)` and comes back with probability
    `q_e = P(off -> on)`; its transition matrix is `P_e = [[1-q_e, q_e], [p_e, 1-p_e]]` with state
    0 = off. The stationary on-probability is `q_e / (p_e + q_e)`; `p_e + q_e = 1` is the
    memoryless case, equal in distribution to `IIDModel(graph, q)`.

    **Arguments:**

    - `graph`: the `Graph`, or anything `jaxcons.as_graph` accepts (a networkx graph too).
    - `p`, `q`: scalars or shape `(E,)`, each in `(0, 1)`. Not given: read from the edge
      attributes `p` and `q` of a networkx `graph`.
    - `init`: the law of `b(0)`: `"stationary"` (default), `"on"`, `"off"`, or an array of shape
      `(E,)` of per-edge on-probabilities in `[0, 1]`.
    - `draw_group`: consecutive edges the simulator draws from one random word: `None`
      (default: 2 where every mode of a pair has probability 0 or at least `2^-16` under the
      initial law and given every previous pair state, else 1), or 1, 2. A pair's next mode is
      drawn against the cumulative mode probabilities of its previous mode's row, exact to
      `2^-32` per mode.

    >>> from jaxcons import paper4
    >>> m = MarkovModel(paper4(), p=0.6, q=0.9)
    >>> [round(v, 6) for v in m.stationary_on_prob().tolist()]
    [0.6, 0.6, 0.6, 0.6]
    """

    graph: Graph
    p: Float[Array, " E"]
    q: Float[Array, " E"]
    init: str = eqx.field(static=True)
    init_prob: Float[Array, " E"] | None
    draw_group: int = eqx.field(static=True)

    def __init__(self, graph: Graph, p=None, q=None, init="stationary", *, draw_group=None):
        if p is None:
            p = _edge_attribute(graph, "p")
        if q is None:
            q = _edge_attribute(graph, "q")
        graph = as_model_graph(graph)
        if p is None or q is None:
            raise ModelError(
                "give p and q (scalars or per edge), or a networkx graph with "
                "edge attributes p and q"
            )
        check_range(
            "p (failure probability)",
            p,
            lo=0.0,
            hi=1.0,
            hi_open=True,
            floor=MIN_PROBABILITY,
            error=ModelError,
        )
        check_range(
            "q (recovery probability)",
            q,
            lo=0.0,
            hi=1.0,
            hi_open=True,
            floor=MIN_PROBABILITY,
            error=ModelError,
        )
        self.graph = graph
        self.p = _per_edge("p", p, graph)
        self.q = _per_edge("q", q, graph)
        if isinstance(init, str):
            if init not in _INITS:
                raise ModelError(
                    f"init must be one of {', '.join(_INITS)} or per-edge probabilities, "
                    f"got {init!r}"
                )
            self.init = init
            self.init_prob = None
        else:
            check_range(
                "init (per-edge initial on-probabilities)",
                init,
                lo=0.0,
                hi=1.0,
                lo_open=False,
                error=ModelError,
            )
            self.init = "given"
            self.init_prob = _per_edge("init", init, graph)
        self.draw_group = resolve_draw_group(
            draw_group,
            lambda: choose_group(
                [1.0 - self.p, self.q, self.initial_on_prob()],
                graph.num_edges,
                markov=True,
                allowed=(1, 2),
            ),
            allowed=(1, 2),
        )

    @property
    def kind(self) -> str:
        return "markov"

    @property
    def words_per_step(self) -> int:
        return -(-self.graph.num_edges // self.draw_group)

    def draw_initial(self, words) -> tuple:
        return draw_grouped_independent(words, self.initial_on_prob(), self.draw_group)

    def draw_next(self, words, prev) -> tuple:
        return draw_grouped_two_state(words, prev, 1.0 - self.p, self.q, self.draw_group)

    def draw_initial_array(self, words):
        return arrays.draw_independent(words, self.initial_on_prob(), self.draw_group)

    def draw_next_array(self, words, prev):
        return arrays.draw_two_state(words, prev, 1.0 - self.p, self.q, self.draw_group)

    def draw_tables(self, traced: bool = False):
        t = draw_tables
        first, chain = (
            (t.traced_independent_table, t.traced_chain_table)
            if traced
            else (t.host_independent_table, t.host_chain_table)
        )
        g = self.draw_group
        return first(self.initial_on_prob(), g), chain(1.0 - self.p, self.q, g)

    def drawn_probabilities(self) -> np.ndarray:
        parts = [1.0 - self.p, self.q, self.initial_on_prob()]
        return np.concatenate([np.asarray(v, np.float64).ravel() for v in parts])

    def stationary_on_prob(self) -> Float[Array, " E"]:
        return self.q / (self.p + self.q)

    def initial_on_prob(self) -> Float[Array, " E"]:
        if self.init == "stationary":
            return self.stationary_on_prob()
        if self.init == "on":
            return np.ones(self.graph.num_edges)
        if self.init == "off":
            return np.zeros(self.graph.num_edges)
        return self.init_prob

    def next_on_prob(self, b: Bool[Array, " E *batch"]) -> Float[Array, " E *batch"]:
        shape = jnp.shape(self.q) + (1,) * (jnp.ndim(b) - 1)
        return jnp.where(b, 1.0 - jnp.reshape(self.p, shape), jnp.reshape(self.q, shape))

    def transition_matrices(self) -> Float[Array, "E 2 2"]:
        """Shape `(E, 2, 2)`: `P_e[s, s']`, state 0 = off, 1 = on."""
        p, q = self.p, self.q
        return jnp.stack([jnp.stack([1 - q, q], -1), jnp.stack([p, 1 - p], -1)], axis=-2)

    def describe(self) -> dict:
        out = {
            "kind": "markov",
            "p": _to_list(self.p),
            "q": _to_list(self.q),
            "init": self.init,
            "draw_group": self.draw_group,
        }
        if self.init_prob is not None:
            out["init_prob"] = _to_list(self.init_prob)
        return out

    # --- analysis interface ---
    def analysis_leaves(self) -> tuple:
        return self.graph.weights, self.q, self.p
