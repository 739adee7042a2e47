"""Plain Monte Carlo: the per-step statistics of `X(k)`, `X(k)^2` and `||d(k)||^2` of real paths."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._estimate import COUNT_SCALE, PLAIN_COLUMNS, StreamingMoments, split_counts
from .._kernels import (
    UNROLL_MAX_EDGES,
    consensus_gather,
    consensus_rows,
    initial_states,
    mask_rows,
    step_values,
)
from .._network.base import AbstractNetworkModel
from .base import BLOCK, AbstractEstimator, Column, TileContext

#: How a tile's per-step program is laid out: `"rows"` writes the graph out (one array per node
#: and edge group: fastest for small graphs, but the program grows with the graph), `"arrays"`
#: holds the state, the edge words and the edge states as whole arrays (gather and sorted
#: segment sums; the program's size does not depend on the graph).
LAYOUTS = ("rows", "arrays")


#: The array layout's tile: the largest power of two of paths, between `BLOCK` and
#: `ARRAYS_TILE_MAX`, whose per-step arrays (the state, the step's words and the packed edge
#: states, 4 bytes an entry) fit `ARRAYS_TILE_BYTES`. Wider tiles amortise the per-operation
#: overhead of the step's loops (the generator's words are produced one by one); narrower ones
#: keep the arrays near the cache.
ARRAYS_TILE_BYTES = 32 << 20
ARRAYS_TILE_MAX = 4096


def arrays_tile(model) -> int:
    """The tile of the array layout for `model` (a function of the graph's size only)."""
    rows = model.graph.n + model.words_per_step + -(-model.graph.num_edges // 32)
    t = BLOCK
    while t * 2 <= ARRAYS_TILE_MAX and 2 * t * rows * 4 <= ARRAYS_TILE_BYTES:
        t *= 2
    return t


def auto_layout(model) -> str:
    """The layout for `model`: `"rows"` for graphs with at most `UNROLL_MAX_EDGES` edges,
    `"arrays"` beyond (and for models without array draws, `"rows"`)."""
    if model.graph.num_edges <= UNROLL_MAX_EDGES or not model.has_array_draws:
        return "rows"
    return "arrays"


class PlainEstimator(AbstractEstimator):
    """Sample paths of `x(k+1) = (I - s_k L(k)) x(k)` and their per-step block statistics.

    **Fields:** `model`; `x0` shape `(N,)` (used when `x_init="fixed"`); `step_sizes` shape
    `(K,)`, the `s_k` in the state dtype; static: `x_init` (`"fixed"`, `"normal"`, `"uniform"`),
    `dtype`, `eps` (threshold of `n_below`), `keep` (trajectories recorded by `trace`),
    `kernel`: `"xla"` (the engine's scan) or `"native"` (the whole tile in the native CPU kernel,
    `jaxcons._native`, the same blocks to rounding; see `jaxcons._native.unsupported_reason`),
    `tables`: the native kernel's draw tables (`jaxcons._native.draw_tables`), precomputed on
    the host, or `None` (then computed inside the program).

    `layout` (static): `"rows"` or `"arrays"` (`LAYOUTS`, `auto_layout`).

    State of a tile: the state `x(k)` (one `(T,)` array per node in the `"rows"` layout, else
    `(N, T)`), the packed edge states `b(k)` (a tuple of `(T,)` words, or one
    `(ceil(E / 32), T)` array) and the generator state. Observation: `plain_obs` (`X`, the
    counts, `||d||^2` per path), expanded into
    `DEVICE_COLUMNS` by `observe`.
    """

    model: AbstractNetworkModel
    x0: Float[Array, " N"]
    step_sizes: Float[Array, " K"]
    x_init: str = eqx.field(static=True)
    dtype: object = eqx.field(static=True)
    eps: float = eqx.field(static=True)
    keep: int = eqx.field(static=True, default=0)
    kernel: str = eqx.field(static=True, default="xla")
    tables: tuple | None = None
    layout: str = eqx.field(static=True, default="rows")
    #: The tail diagnostic's plan `(lanes, m, keep)` (`jaxcons._tail.tail_plan`); lanes 0: none.
    tail: tuple = eqx.field(static=True, default=(0, 0, 0))

    def __check_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")

    def num_steps(self) -> int:
        return int(self.step_sizes.shape[0])

    def inputs(self):
        return self.step_sizes

    def columns(self) -> tuple[Column, ...]:
        cols = tuple(Column(name, op) for name, op in DEVICE_COLUMNS)
        return cols + ((Column("tail_d2", "top"),) if self.tail_lanes else ())

    @property
    def tail_lanes(self) -> int:
        """Entries per block of the `"top"` column `tail_d2` (`||d||^2` per path): 0 for none."""
        return int(self.tail[0])

    @property
    def _unrolled(self) -> bool:
        return self.layout == "rows"

    def tile_bounds(self) -> tuple[int, int]:
        if self.layout == "arrays":
            t = arrays_tile(self.model)
            return (t, t)
        return super().tile_bounds()

    def _draw(self, ctx: TileContext, rs, step, prev):
        if self._unrolled:
            return ctx.draw_edges(self.model, rs, step, prev)
        return ctx.draw_edge_array(self.model, rs, step, prev)

    def init(self, ctx: TileContext):
        n = self.model.graph.n
        x = initial_states(ctx.rng, ctx.key, ctx.index, n, self.x_init, self.x0, self.dtype)
        if self._unrolled:  # one array per node: one vectorised loop per node
            x = tuple(x[i] for i in range(n))
        rs = ctx.rng.init(ctx.key, ctx.index)
        masks, rs = self._draw(ctx, rs, jnp.uint32(0), None)
        return (x, masks, rs), plain_obs(x, ctx.valid, self.eps)

    def step(self, ctx: TileContext, state, k, s):
        x, masks, rs = state
        graph = self.model.graph
        if self._unrolled:
            xn = consensus_rows(graph, x, mask_rows(masks, graph.num_edges), s)
        else:
            xn = consensus_gather(graph, x, masks, s)
        nxt, rs = self._draw(ctx, rs, k + jnp.uint32(1), masks)
        return (xn, nxt, rs), plain_obs(xn, ctx.valid, self.eps)

    def fused_blocks(self, ctx: TileContext):
        if self.kernel != "native":
            return None
        from .._native import plain_blocks

        return plain_blocks(self, ctx)

    def observe(self, ctx: TileContext, obs):
        return plain_columns(obs)

    def accumulator(self) -> StreamingMoments:
        return StreamingMoments.zeros(self.num_steps(), tail_keep=int(self.tail[2]))

    def accumulator_from_arrays(self, d) -> StreamingMoments:
        return StreamingMoments.from_arrays(d)

    def trace(self, state):
        x = state[0]
        return (jnp.stack(x) if isinstance(x, tuple) else x)[:, : self.keep]


#: The columns the device computes: `PLAIN_COLUMNS` with `n_finite` and `n_below` as one
#: exact integer column (`counts`, see `jaxcons._estimate.COUNT_SCALE`).
DEVICE_COLUMNS = (("counts", "sum"),) + tuple(
    c for c in PLAIN_COLUMNS if c[0] not in ("n_finite", "n_below")
)


def plain_obs(x, valid, eps: float):
    """The observation carried for the statistics: `(X, counts, ||d||^2)` per path.

    `X` in the state dtype and `||d||^2` float64 (`jaxcons._kernels.step_values`), both 0 where
    the path is not used; `counts` float32: 0 where not used, else `1 + COUNT_SCALE [X <= eps]`
    (exact in float32). The conditionals are evaluated here, once per path, so that each
    column's reduction is a conversion, a product or two and the tree: XLA then treats it as
    memory-bound and runs it as one loop. A compute-heavy loop it splits into tasks for its
    thread pool, which measured several times slower per element here, with every core busy
    running its own device."""
    a, d = step_values(x, valid)
    used = a >= 0
    xf = jnp.where(used, a, jnp.zeros((), a.dtype))
    below = used & (a.astype(jnp.float64) <= eps)
    one = jnp.float32(1)
    cnt = jnp.where(below, jnp.float32(1 + COUNT_SCALE), jnp.where(used, one, jnp.float32(0)))
    return xf, cnt, d


def plain_columns(obs) -> dict:
    """`DEVICE_COLUMNS` per path from `plain_obs`."""
    xf, cnt, d = obs
    x = xf.astype(jnp.float64)
    x2 = x * x
    return {
        "counts": cnt.astype(jnp.float64),
        "sum_X": x,
        "sum_X2": x2,
        "sum_X4": x2 * x2,
        "sum_d2": d,
        "sum_d4": d * d,
        "max_X2": x2,
        "max_d2": d,
        "tail_d2": d,
    }


def plain_block_statistics(x, valid, eps: float, block: int) -> dict[str, np.ndarray]:
    """Reference: the named block columns of one state `x` (shape `(N, T)`), as the engine
    computes them (`step_values`, `plain_columns`, the pairwise block trees). Needs float64."""
    from .._engine.reduce import block_partials, join_lanes

    vals = plain_columns(plain_obs(x, valid, eps))
    ops = tuple(op for _, op in DEVICE_COLUMNS)
    parts = block_partials(tuple(vals[n] for n, _ in DEVICE_COLUMNS), ops, block)
    out = join_lanes(parts, ops)
    res = {n: np.asarray(v) for (n, _), v in zip(DEVICE_COLUMNS, out, strict=True)}
    res["n_finite"], res["n_below"] = split_counts(res.pop("counts"))
    return res
