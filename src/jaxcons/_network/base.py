"""The interface shared by the random network models, and how they draw their edge states.

A model is an `eqx.Module` (abstract/final pattern): `AbstractNetworkModel` says what the path
engine and the analysis need, the concrete models (`IIDModel`, `MarkovModel`, ...) say how.

**Drawing (the engine's view).** At every step the engine hands the model `words_per_step`
independent uint32 words per path (from its counter-based generator) and the model returns the
step's edge indicators packed in bits, the **edge-state carry**: a tuple of `ceil(E / 32)` uint32
arrays of shape `(T,)`, bit `e % 32` of word `e // 32` being `b_e(k)`
(`draw_initial(words)` for `b(0)`, `draw_next(words, prev)` for `b(k+1)` given `b(k)`; a model
without memory ignores `prev`). A word `w` turns on an edge of probability `q` when
`w < floor(q 2^32)` (or always when `q >= 1`): within `2^-32` of `q`, the thresholds being computed
from the float64 parameters.

**Modes (the analysis' view, small `|E|`).** Mode `m` in `0..2^E - 1` is the edge-state vector
with `b_e = (m >> e) & 1`; `modes()` lists them, `initial_mode_probs()` is the law of `b(0)` over
the modes and `mode_transition()` the `(2^E, 2^E)` matrix `P[m, m'] = P(b(k+1) = m' | b(k) = m)`
(all rows equal for a memoryless model).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._errors import InputError, ModelError
from .._graph import Graph
from .._graph_families import as_graph
from .._kernels import MASK_BITS, on_thresholds
from .._limits import MODES_MAX_EDGES as MODES_MAX_EDGES
from .._validate import concrete


def _short_repr(value, limit: int = 6) -> str:
    """A model field for `repr`: graphs by size, arrays by their first values (never `f32[4]`)."""
    if isinstance(value, Graph):
        return f"Graph(n={value.n}, edges={value.num_edges})"
    if hasattr(value, "shape") and hasattr(value, "dtype"):
        try:
            import numpy

            arr = numpy.asarray(value, dtype=numpy.float64).ravel()
        except Exception:  # a tracer under jit: no values to show
            return f"{value.dtype}{list(value.shape)}"
        vals = ", ".join(f"{v:.6g}" for v in arr[:limit])
        more = f", ... ({arr.size} values)" if arr.size > limit else ""
        return f"[{vals}{more}]"
    return repr(value)


def pack_bits(bits) -> tuple:
    """Pack `E` boolean arrays of shape `(T,)` into `ceil(E / 32)` uint32 words (the carry)."""
    words = []
    for g in range(-(-len(bits) // MASK_BITS)):
        mask = None
        for e in range(g * MASK_BITS, min((g + 1) * MASK_BITS, len(bits))):
            bit = bits[e].astype(jnp.uint32) << jnp.uint32(e % MASK_BITS)
            mask = bit if mask is None else mask | bit
        words.append(mask)
    return tuple(words)


def unpack_bit(masks, e: int):
    """`b_e` of shape `(T,)` bool from the packed carry."""
    return ((masks[e // MASK_BITS] >> jnp.uint32(e % MASK_BITS)) & jnp.uint32(1)).astype(bool)


def draw_independent(words, prob) -> tuple:
    """Packed edge states with `b_e = w_e < t(prob_e)`: one word per edge, `prob` shape `(E,)`."""
    thr, always = on_thresholds(jnp.asarray(prob, jnp.float64))
    return pack_bits([(w < thr[e]) | always[e] for e, w in enumerate(words[: thr.shape[0]])])


def draw_two_state(words, prev, prob_on, prob_off) -> tuple:
    """Packed edge states of independent two-state chains: edge `e` is on with probability
    `prob_on[e]` if it was on (`prev`), else `prob_off[e]`."""
    t_on, a_on = on_thresholds(jnp.asarray(prob_on, jnp.float64))
    t_off, a_off = on_thresholds(jnp.asarray(prob_off, jnp.float64))
    bits = []
    for e, w in enumerate(words[: t_on.shape[0]]):
        on = unpack_bit(prev, e)
        bits.append((w < jnp.where(on, t_on[e], t_off[e])) | jnp.where(on, a_on[e], a_off[e]))
    return pack_bits(bits)


def as_param(value):
    """A model parameter: float64 NumPy when concrete, a tracer passed through otherwise."""
    if concrete(value) is None:
        return value
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        return arr
    return arr.astype(np.float64)


def edge_attribute(graph_like, name: str):
    """Per-edge values of the networkx edge attribute `name`, in the edge order of
    `Graph.from_networkx(graph_like)`; `None` if `graph_like` is not a networkx graph or no edge
    has the attribute. An attribute on some edges only is a `ModelError`."""
    import networkx as nx

    if not isinstance(graph_like, nx.Graph):
        return None
    g = graph_like if graph_like.is_directed() else graph_like.to_directed()
    edges = list(g.edges(data=True))
    vals = [data.get(name) for _, _, data in edges]
    if all(v is None for v in vals):
        return None
    missing = [k for k, v in enumerate(vals) if v is None]
    if missing:
        raise ModelError(
            f"edge attribute {name!r} is set on some edges of the networkx graph but not on "
            f"{len(missing)} of them; give it on every edge or pass {name}= explicitly"
        )
    for (u, v, _), x in zip(edges, vals, strict=True):  # as for 'weight': numbers, not text
        if isinstance(x, (bool, np.bool_)) or not isinstance(
            x, (int, float, np.integer, np.floating)
        ):
            raise ModelError(
                f"networkx edge ({u!r}, {v!r}): the attribute {name!r} must be a real number, "
                f"got {x!r} ({type(x).__name__})"
            )
    return np.asarray(vals, dtype=np.float64)


def as_model_graph(graph_like) -> Graph:
    """`jaxcons.as_graph(graph_like)` with a `ModelError` for what it cannot take."""
    if isinstance(graph_like, Graph):
        return graph_like
    try:
        return as_graph(graph_like)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - anything as_graph cannot read
        raise ModelError(
            f"graph must be a jaxcons.Graph or anything jaxcons.as_graph accepts, got "
            f"{type(graph_like).__name__} ({exc})"
        ) from None


def check_drawable(model) -> None:
    """`ModelError` for a drawn probability in `(0, 2^-32)`: no uint32 threshold represents it
    (the edge would never turn on). The message names the parameter it came from where the
    model has it (`q`, or `p` through `1 - p`)."""
    fail = getattr(model, "p", None)  # a Markov edge's failure probability: drawn as 1 - p
    if fail is not None:
        fail = np.asarray(fail, np.float64).reshape(-1)
        small = np.flatnonzero((fail > 0) & (fail < 2.0**-32))
        if small.size:
            edge = f" (index {int(small[0])})" if fail.size > 1 else ""
            raise ModelError(
                f"p: the failure probability {fail[small[0]]:g}{edge} is below 2^-32: the "
                "simulation draws edges with 32-bit thresholds and would never turn that edge "
                "off; use 0 (the edge never fails) or a probability of at least 2^-32 (about "
                "2.33e-10)"
            )
    probs = np.asarray(model.drawn_probabilities(), np.float64)
    tiny = (probs > 0) & (probs < 2.0**-32)
    if not tiny.any():
        return
    v = float(probs[tiny][0])
    what = f"an edge probability of {v:g} (q, or 1 - p for a Markov edge)"
    for name, on in (("q", getattr(model, "q", None)), ("p", getattr(model, "p", None))):
        if on is None:
            continue
        on = np.asarray(on, np.float64).reshape(-1)
        on = 1.0 - on if name == "p" else on
        hit = np.flatnonzero(on == v)
        if hit.size:
            edge = f" (index {int(hit[0])})" if on.size > 1 else ""
            value = f"1 - p = {v:g}" if name == "p" else f"{v:g}"
            what = f"{name}: the edge probability {value}{edge}"
            break
    raise ModelError(
        f"{what} is below 2^-32: the simulation draws edges with 32-bit thresholds and would "
        "never turn that edge on; use a probability of at least 2^-32 (about 2.33e-10)"
    )


class AbstractNetworkModel(eqx.Module):
    """A random process of edge indicators `b_e(k)` in {0, 1} on a fixed `Graph`.

    Concrete models define how the edge states are drawn step by step (`draw_initial`,
    `draw_next`), their long-run on-probabilities and their mode laws; see the module docstring.
    """

    graph: eqx.AbstractVar[Graph]

    def __repr__(self) -> str:
        """Short, with the parameter values: `IIDModel(graph=Graph(n=4, edges=4), q=[0.5, ...])`."""
        import dataclasses

        fields = dataclasses.fields(self)
        parts = [f"{f.name}={_short_repr(getattr(self, f.name, None))}" for f in fields]
        return f"{type(self).__name__}({', '.join(parts)})"

    @property
    def n(self) -> int:
        return self.graph.n

    @property
    def num_edges(self) -> int:
        return self.graph.num_edges

    # ------------------------------------------------------------------ the engine's interface
    @property
    def words_per_step(self) -> int:
        """Random uint32 words the model consumes per path and step (default: one per edge)."""
        return self.graph.num_edges

    @abc.abstractmethod
    def draw_initial(self, words) -> tuple:
        """The packed `b(0)` from `words_per_step` words of shape `(T,)`."""

    @abc.abstractmethod
    def draw_next(self, words, prev) -> tuple:
        """The packed `b(k+1)` from `words_per_step` words and the packed `b(k)` (`prev`)."""

    def draw_initial_array(self, words) -> Array:
        """The packed `b(0)` as one `(ceil(E / 32), T)` array, from the step's words as one
        `(words_per_step, T)` array: the large-graph layout, whose program does not grow with
        the edge count. The same bits as `draw_initial` (`jaxcons._network.arrays`)."""
        raise ModelError(f"{type(self).__name__} has no array layout for its edge draws")

    def draw_next_array(self, words, prev) -> Array:
        """The packed `b(k+1)` as one `(ceil(E / 32), T)` array, from the `(words_per_step, T)`
        words and the packed `(ceil(E / 32), T)` `b(k)`; the same bits as `draw_next`."""
        raise ModelError(f"{type(self).__name__} has no array layout for its edge draws")

    def draw_tables(self, traced: bool = False):
        """`(table0, table)`: the thresholds of the draws of `b(0)` and of `b(k + 1)` given
        `b(k)` (`jaxcons._network.draw_tables`), computed once so that a compiled program holds
        only the comparisons, or None (the default) for a model that draws without tables
        (then the engine calls `draw_initial` / `draw_next`). NumPy arrays computed on the host
        from concrete parameters; with `traced`, `jnp` arrays (traced parameters allowed), the
        same bits."""
        return None

    @property
    def has_array_draws(self) -> bool:
        """Whether the model implements `draw_initial_array` / `draw_next_array`."""
        return (
            type(self).draw_initial_array is not AbstractNetworkModel.draw_initial_array
            and type(self).draw_next_array is not AbstractNetworkModel.draw_next_array
        )

    @abc.abstractmethod
    def drawn_probabilities(self) -> np.ndarray:
        """All probabilities the draws compare words against (float64, any shape): the engine
        refuses values in `(0, 2^-32)`, which no uint32 threshold can represent."""

    # ------------------------------------------------------------------------- the edge laws
    @abc.abstractmethod
    def stationary_on_prob(self) -> Float[Array, " E"]:
        """Shape `(E,)`: the long-run probability that each edge is on."""

    @abc.abstractmethod
    def initial_on_prob(self) -> Float[Array, " E"]:
        """Shape `(E,)`: `P(b_e(0) = 1)`."""

    @abc.abstractmethod
    def next_on_prob(self, b: Bool[Array, " E *batch"]) -> Float[Array, " E *batch"]:
        """`P(b_e(k+1) = 1 | b(k) = b)`, broadcast against `b` (edge axis first)."""

    @property
    def memoryless(self) -> bool:
        """Whether `b(k+1)` is independent of `b(k)` (then `draw_next` ignores `prev`)."""
        return False

    def modes(self) -> np.ndarray:
        """Shape `(2^E, E)` bool: mode `m` has `b_e = (m >> e) & 1` (small `E` only)."""
        e = self.graph.num_edges
        if e > MODES_MAX_EDGES:
            raise ModelError(f"mode enumeration needs 2^E modes; E = {e} exceeds {MODES_MAX_EDGES}")
        m = np.arange(1 << e)
        return ((m[:, None] >> np.arange(e)[None, :]) & 1).astype(bool)

    def initial_mode_probs(self) -> np.ndarray:
        """Shape `(2^E,)` float64: the law of `b(0)` over the modes (edge-independent models:
        the product of the edges' laws; override otherwise)."""
        return _product_law(self.modes(), np.asarray(self.initial_on_prob(), np.float64))

    def mode_transition(self) -> np.ndarray:
        """Shape `(2^E, 2^E)` float64: `P[m, m'] = P(b(k+1) = m' | b(k) = m)` (edge-independent
        models: the product over the edges; override otherwise)."""
        modes = self.modes()
        on = np.asarray(self.next_on_prob(modes.T), np.float64).T  # (2^E, E) given each mode
        return np.stack([_product_law(modes, row) for row in on])

    @property
    def kind(self) -> str:
        """A short descriptive name (`describe()["kind"]`); never used to dispatch behaviour."""
        return self.describe()["kind"]

    @abc.abstractmethod
    def describe(self) -> dict:
        """A JSON-serialisable description (with `"kind"`; parameters as lists of floats)."""

    # --- analysis interface ---
    # The parameter leaves the mean-square analysis (`jaxcons._spectral`) differentiates. Which
    # operator a model type has is the analysis' business (`_spectral.operators.analysis_core`,
    # a registry by model type), as is which exact tables the guided estimator uses
    # (`_estimators.tables.guided_tables_type`): a model knows its law, not its consumers.

    def analysis_leaves(self) -> tuple:
        """`(w, q, p)`: shape `(E,)` edge weights, `q` and `p` (`None` where the model has no
        `p`): the parameters the second-moment operator depends on, traced or concrete."""
        raise ModelError(
            f"{type(self).__name__} has no mean-square analysis (no second-moment operator)"
        )


def _product_law(modes: np.ndarray, on: np.ndarray) -> np.ndarray:
    """`prod_e (on_e if b_e else 1 - on_e)` for every mode (rows of `modes`)."""
    return np.prod(np.where(modes, on[None, :], 1.0 - on[None, :]), axis=1)


# ------------------------------------------------------------------- grouped edge draws
#: Group sizes a model may draw together from one word (they divide `MASK_BITS`, so a group never
#: straddles two words of the packed carry).
DRAW_GROUPS = (1, 2, 4)
#: A group is drawn from one word only when each of its modes has probability 0 or at least this
#: (so each mode's probability, exact to `2^-32`, is also exact to `2^-16` relative).
GROUP_MIN_MODE_PROB = 2.0**-16


def draw_groups(num_edges: int, group: int) -> list[tuple[int, int]]:
    """The groups a model with `draw_group = group` draws, one word each: `(first edge, size)`
    for consecutive edges, `group` at a time (the last smaller)."""
    return [(e0, min(group, num_edges - e0)) for e0 in range(0, num_edges, group)]


_groups = draw_groups


def _mode_probs(on):
    """Shape `(2^s,)`: `P(mode m) = prod_i (on_i if bit i of m else 1 - on_i)` for `on` `(s,)`."""
    s = on.shape[0]
    bits = (np.arange(1 << s)[:, None] >> np.arange(s)[None, :]) & 1
    return jnp.prod(jnp.where(bits.astype(bool), on[None, :], 1.0 - on[None, :]), axis=1)


def mode_thresholds(on):
    """Shape `(2^s - 1,)` uint32: `T_j = floor(2^32 sum_{m <= j} P(m))` for the `2^s` modes of a
    group of `s` independent edges with on-probabilities `on` (float64, shape `(s,)`).

    The mode drawn from a word `w` is `m = #{j : w >= T_j}`, which is `m` with probability
    `(T_m - T_{m-1}) / 2^32` (`T_{-1} = 0`, `T_{2^s - 1} = 2^32`): within `2^-32` of `P(m)`, and
    exactly 0 for a mode of probability 0 (its thresholds coincide). Mode `m` has `b_i = bit i`.
    A threshold at `2^32` (the modes after it have probability 0) is stored as `2^32 - 1`, so
    the word `2^32 - 1` counts past the last possible mode: cap the count at `top_mode(on)`.
    """
    return _thresholds(_mode_cum(on))


def top_mode(on):
    """The largest mode of positive probability, as a uint32 scalar: the number of cumulative
    mode probabilities below 1 (`mode_thresholds`)."""
    return _top(_mode_cum(on))


def _mode_cum(on):
    """The cumulative mode probabilities `sum_{m <= j} P(m)`, `j = 0..2^s - 2` (float64)."""
    return jnp.cumsum(_mode_probs(jnp.asarray(on, jnp.float64)))[:-1]


def _thresholds(cum):
    return (
        jnp.floor(jnp.clip(cum, 0.0, 1.0) * 4294967296.0).clip(0, 4294967295.0).astype(jnp.uint32)
    )


def _top(cum):
    return jnp.sum(cum < 1.0).astype(jnp.uint32)


def _count_at_least(w, thr) -> Array:
    """`#{j : w >= thr[j]}` as uint32 (shape of `w`); `thr` a list of uint32 scalars or arrays."""
    m = None
    for t in thr:
        c = (w >= t).astype(jnp.uint32)
        m = c if m is None else m + c
    return m


def _place(modes_at) -> tuple:
    """Pack `[(first edge, mode bits (T,) uint32), ...]` into the carry's words."""
    words: dict[int, Array] = {}
    for e0, m in modes_at:
        v = m << jnp.uint32(e0 % MASK_BITS) if e0 % MASK_BITS else m
        g = e0 // MASK_BITS
        words[g] = v if g not in words else words[g] | v
    return tuple(words[g] for g in sorted(words))


def draw_grouped_independent(words, prob, group: int) -> tuple:
    """Packed edge states, `group` consecutive edges per word (`prob` shape `(E,)`, each in
    `[0, 1]`): each group's mode is drawn against its cumulative mode probabilities
    (`mode_thresholds`, capped at `top_mode`). `group=1` is `draw_independent`."""
    prob = jnp.asarray(prob, jnp.float64)
    if group == 1:
        return draw_independent(words, prob)
    out = []
    for i, (e0, s) in enumerate(_groups(prob.shape[0], group)):
        cum = _mode_cum(prob[e0 : e0 + s])
        thr = _thresholds(cum)
        m = _count_at_least(words[i], [thr[j] for j in range(thr.shape[0])])
        out.append((e0, jnp.minimum(m, _top(cum))))
    return _place(out)


def _select_by_bits(r, bits: int, table):
    """`table[r]` per path, for `r` (shape `(T,)` uint32, `bits` bits) and a list of `2^bits`
    scalars, by a tree of selects on the bits of `r` (no gather)."""
    level = list(table)
    for b in range(bits):
        on = ((r >> jnp.uint32(b)) & jnp.uint32(1)).astype(bool)
        level = [jnp.where(on, level[2 * i + 1], level[2 * i]) for i in range(len(level) // 2)]
    return level[0]


def draw_grouped_two_state(words, prev, prob_on, prob_off, group: int) -> tuple:
    """Packed edge states of independent two-state chains, `group` consecutive edges per word:
    the group's next mode is drawn against the cumulative mode probabilities of the row of its
    previous mode (`prob_on[e]` if edge `e` was on, else `prob_off[e]`, each in `(0, 1)`, so that
    every mode of every row has positive probability, as for `MarkovModel`). `group=1` is
    `draw_two_state`."""
    p_on = jnp.asarray(prob_on, jnp.float64)
    p_off = jnp.asarray(prob_off, jnp.float64)
    if group == 1:
        return draw_two_state(words, prev, p_on, p_off)
    out = []
    for i, (e0, s) in enumerate(_groups(p_on.shape[0], group)):
        rows = []
        for r in range(1 << s):  # previous mode r: bit i = edge e0 + i was on
            was_on = np.array([(r >> j) & 1 for j in range(s)], bool)
            rows.append(mode_thresholds(jnp.where(was_on, p_on[e0 : e0 + s], p_off[e0 : e0 + s])))
        r = (prev[e0 // MASK_BITS] >> jnp.uint32(e0 % MASK_BITS)) & jnp.uint32((1 << s) - 1)
        thr = [_select_by_bits(r, s, [row[j] for row in rows]) for j in range((1 << s) - 1)]
        out.append((e0, _count_at_least(words[i], thr)))
    return _place(out)


def group_ok(on_probs, num_edges: int, group: int) -> bool:
    """Host check: in every group, every product of one factor per edge (its on-probability in
    any row of `on_probs`, shape `(R, E)` float64, or one minus it) is 0 or at least
    `GROUP_MIN_MODE_PROB`. Those products are the mode probabilities of the group under every
    row, and under every mix of rows (a chain's next-mode law given any previous mode).

    Vectorised over the groups of one size: `(2R)^s` products per group of `s` edges (a factor
    that appears twice gives a product twice, not another product)."""
    on = np.atleast_2d(np.asarray(on_probs, np.float64))
    factors = np.concatenate([on, 1.0 - on])  # (2R, E): the factors of each edge
    full = num_edges // group
    parts = [(0, full, group)] if full else []
    if num_edges % group:
        parts.append((full * group, 1, num_edges % group))
    for e0, count, size in parts:
        f = factors[:, e0 : e0 + count * size].reshape(-1, count, size)  # (2R, groups, s)
        prod = f[:, :, 0].T  # (groups, picks), multiplied edge by edge in order
        for i in range(1, size):
            prod = (prod[:, :, None] * f[:, :, i].T[:, None, :]).reshape(count, -1)
        if np.any((prod > 0.0) & (prod < GROUP_MIN_MODE_PROB)):
            return False
    return True


#: Cost model of a draw, in uint32 operations per path and step: a Threefry-2x32-20 block
#: (two words) and, per group of `s` edges, the comparisons against its `2^s - 1` thresholds
#: (plus, for chains, the selects of the thresholds of the previous mode's row).
_BLOCK_OPS = 76


def group_cost(num_edges: int, group: int, markov: bool) -> float:
    gs = _groups(num_edges, group)
    blocks = -(-len(gs) // 2)
    per = 0.0
    for _, s in gs:
        k = (1 << s) - 1
        per += 2 * k + (k * k if markov and s > 1 else 0) + (2 if markov and s == 1 else 0)
    return _BLOCK_OPS * blocks + per


def choose_group(on_probs, num_edges: int, markov: bool, allowed=DRAW_GROUPS) -> int:
    """The cheapest group size (`group_cost`) whose modes pass `group_ok` for every row of
    `on_probs` (an `(R, E)` array or a sequence of `(E,)` rows); 1 (one word per edge) when the
    probabilities are not concrete (traced parameters)."""
    rows = on_probs if isinstance(on_probs, (list, tuple)) else [on_probs]
    if any(concrete(r) is None for r in rows):
        return 1
    probs = np.concatenate([np.atleast_2d(np.asarray(r, np.float64)) for r in rows])
    ok = [g for g in allowed if g == 1 or group_ok(probs, num_edges, g)]
    return min(ok, key=lambda g: (group_cost(num_edges, g, markov), g))


def resolve_draw_group(value, auto, allowed=DRAW_GROUPS) -> int:
    """A model's `draw_group`: `auto()` for `None`, else `value` checked against `allowed`."""
    if value is None:
        return int(auto())
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value not in allowed:
        raise ModelError(
            f"draw_group must be None (automatic) or one of {', '.join(map(str, allowed))}, "
            f"got {value!r}"
        )
    return int(value)


def check_concrete_model(model, what: str) -> None:
    """`InputError` unless `model` is a network model with concrete (untraced) parameters."""
    if not isinstance(model, AbstractNetworkModel):
        raise InputError(
            "model must be a jaxcons network model (IIDModel or MarkovModel), "
            f"got {type(model).__name__}"
        )
    for leaf in jax.tree_util.tree_leaves(model):
        if concrete(leaf) is None:
            raise InputError(
                f"model must be concrete: {what} cannot be called on traced parameters"
            )
