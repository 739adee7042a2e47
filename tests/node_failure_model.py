"""A third network model in one file: every node fails independently with probability `r_i` at
every step, and a failed node hears nobody (all its in-edges are off). Used by the tests to show
that the path engine simulates a new model without any change elsewhere, written with the
public extension names of `jaxcons.extend` only."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxcons.extend import AbstractNetworkModel, Graph, as_param, on_thresholds, pack_bits


class NodeFailureModel(AbstractNetworkModel):
    """Node `i` is down with probability `r[i]` (i.i.d. over nodes and steps); edge `(j, i)` is
    on exactly when node `i` is up."""

    graph: Graph
    r: Float[Array, " n"]

    def __init__(self, graph: Graph, r):
        self.graph = graph
        self.r = np.broadcast_to(as_param(r), (graph.n,)).astype(np.float64)

    @property
    def words_per_step(self) -> int:
        return self.graph.n  # one word per node

    @property
    def memoryless(self) -> bool:
        return True

    def _draw(self, words):
        thr, always = on_thresholds(jnp.asarray(self.r, jnp.float64))
        down = [(w < thr[i]) | always[i] for i, w in enumerate(words)]
        return pack_bits([~down[i] for _, i in self.graph.edges])

    def draw_initial(self, words) -> tuple:
        return self._draw(words)

    def draw_next(self, words, prev) -> tuple:
        return self._draw(words)

    def drawn_probabilities(self) -> np.ndarray:
        return self.r

    def stationary_on_prob(self):
        return 1.0 - self.r[np.asarray(self.graph.dst)]

    def initial_on_prob(self):
        return self.stationary_on_prob()

    def next_on_prob(self, b):
        q = self.stationary_on_prob()
        return jnp.broadcast_to(jnp.reshape(q, q.shape + (1,) * (jnp.ndim(b) - 1)), jnp.shape(b))

    def initial_mode_probs(self) -> np.ndarray:
        modes = self.modes()
        out = np.zeros(len(modes))
        dst = np.asarray(self.graph.dst)
        index = {tuple(m): k for k, m in enumerate(modes)}
        for s in range(1 << self.graph.n):
            down = (s >> np.arange(self.graph.n)) & 1 == 1
            p = np.prod(np.where(down, self.r, 1.0 - self.r))
            out[index[tuple(~down[dst])]] += p
        return out

    def mode_transition(self) -> np.ndarray:
        return np.tile(self.initial_mode_probs(), (1 << self.graph.num_edges, 1))

    def describe(self) -> dict:
        return {"kind": "node-failure", "r": self.r.tolist()}
