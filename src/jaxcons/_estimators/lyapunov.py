"""The per-path work of the Lyapunov-exponent estimator (`jaxcons.lyapunov_exponent`).

Each path starts from its own state (or a given `x0`), projected onto `1-perp` and normalised.
Every step applies the simulator's update (`jaxcons._kernels.consensus_step`, exact-copy form)
and subtracts node 0's value from every entry (`J W J = J W`, so removing a multiple of `1`
changes nothing; the state stays within `2 ||d||` of `1-perp`, and is exactly 0 iff all entries
of `W d` are equal, i.e. at exact consensus). After every `renorm` steps (`end_period`) the state
is projected, `d = J x`, and scaled by the power of two `2^-h` that brings `||d||` near 1, `h`
being added to the path's exponent count: exact in floating point, so the renormalisation period
does not change the trajectory. All `M` schedules of a scan share the draws: the state is
`(N, M, T)` (or `(N, M T)` for graphs too large for the unrolled update).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._kernels import (
    UNROLL_MAX_EDGES,
    consensus_gather,
    consensus_step,
    initial_states,
    node_sum,
    unpack_masks,
)
from .._network.base import AbstractNetworkModel
from .._network.draw_tables import TableDraws
from .base import AbstractEstimator, TileContext

#: Up to this many nodes, sums over the node axis are written out row by row (XLA's CPU
#: reductions over the major axis do not vectorise; the written-out sums do).
ROWS_UNROLL = 64
#: Largest number of paths per tile; elements of state (schedules x nodes x paths) aimed for.
TILE_MAX = 1024
TILE_ELEMENTS = 1 << 14


#: The program layouts: `"rows"` (written-out draws, the update unrolled edge by edge, the
#: state `(N, M, T)`), `"sorted"` (written-out draws, the update by gather and sorted segment
#: sums, the state `(N, M T)`: graphs past the unrolled size whose model has no array draws)
#: and `"arrays"` (the words, edge states and update as whole arrays, a program that does not
#: grow with the graph; the state `(N, M T)`).
LAYOUTS = ("rows", "sorted", "arrays")


def lyapunov_layout(model: AbstractNetworkModel) -> str:
    """The layout for `model` (a function of the graph's size and the model type only):
    `"rows"` up to `UNROLL_MAX_EDGES` edges, else `"arrays"` where the model has array draws,
    else `"sorted"`."""
    if model.graph.num_edges <= UNROLL_MAX_EDGES:
        return "rows"
    return "arrays" if model.has_array_draws else "sorted"


def _rows_sum(a):
    """`a.sum(axis=0)` in an order fixed by the node count (`jaxcons._kernels.node_sum`:
    written out over the rows for small `a.shape[0]`, a pairwise tree beyond)."""
    return node_sum(a)


def _rows_all(a):
    """`a.all(axis=0)` for a boolean `a`, written out over the rows for small `a.shape[0]`."""
    if a.shape[0] > ROWS_UNROLL:
        return jnp.all(a, axis=0)
    out = a[0]
    for i in range(1, a.shape[0]):
        out = out & a[i]
    return out


def _half_exponent(nrm2):
    """`(h, 2^-h)` with `h = floor(e / 2)` for `nrm2 = f 2^e`, `f` in `[1/2, 1)` (`h = 0` for 0).

    Read from the IEEE bits (cheaper than `frexp`/`ldexp` on XLA's CPU backend), so
    `x * 2^-h` is exact and `||x 2^-h||^2` lies in `[1/8, 2)`.
    """
    if nrm2.dtype == jnp.float64:
        ibits, man, bias, ity = jnp.int64, 52, 1023, jnp.int64
    else:
        ibits, man, bias, ity = jnp.int32, 23, 127, jnp.int32
    bits = jax.lax.bitcast_convert_type(nrm2, ibits)
    e = ((bits >> man) & (2 * bias + 1)) - (bias - 1)
    h = jnp.where(nrm2 > 0, e >> 1, 0).astype(ity)
    scale = jax.lax.bitcast_convert_type((bias - h) << man, nrm2.dtype)
    return h, scale


def _log_norm(d, expo):
    # written-out sum over the nodes: XLA's reduction order over the major axis depends on the
    # tile's shape, and a tile-dependent last bit would break the invariance to devices
    nrm2 = _rows_sum(d * d).astype(jnp.float64)
    pos = nrm2 > 0
    return expo.astype(jnp.float64) * math.log(2.0) + jnp.where(
        pos, 0.5 * jnp.log(jnp.where(pos, nrm2, 1.0)), 0.0
    )


def _count(v):
    """A step count or period as a 0-d int32 array (a JAX array, a tracer, is kept)."""
    return v if isinstance(v, jax.Array) else np.asarray(v, np.int32)


class LyapunovEstimator(AbstractEstimator):
    """Per-path log-growth of `||d(k)||` after `burn_in` steps, for `M` schedules at once.

    **Fields:** `model`; `step_sizes` shape `(M, K)` (M schedules of period K, state dtype);
    `x0` shape `(N,)`; `steps`, `burn_in`, `renorm` (steps between renormalisations): 0-d
    int32 arrays, operands of the compiled program (one program for every step count and
    period); static: `x_init` (`"normal"` or `"fixed"`), `dtype`, `layout` (`LAYOUTS`;
    `lyapunov_layout` gives the one for a model). The layout is a static field, so it is part
    of the compiled program's cache key.

    Output (`"paths"`): `(logsum, hit)`, each `(M, T)`: the sum of log-growths after `burn_in`
    (float64) and the first step with `d = 0` exactly (int32, `-1`: never).
    """

    output = "paths"

    model: AbstractNetworkModel
    step_sizes: Float[Array, "M K"]
    x0: Float[Array, " N"]
    x_init: str = eqx.field(static=True)
    dtype: object = eqx.field(static=True)
    # run-time values (0-d int32 arrays), not part of the compiled program: one program serves
    # every step count and renormalisation period (the engine's `_loop_segments`)
    steps: Int[Array, ""] = eqx.field(converter=_count)
    burn_in: Int[Array, ""] = eqx.field(converter=_count)
    renorm: Int[Array, ""] = eqx.field(converter=_count)
    layout: str = eqx.field(static=True)
    #: The model's draw tables (`draw_tables()`, computed on the host), or None: the draws
    #: then compute their thresholds inside the program (the same bits).
    tables: tuple | None = None

    def __check_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")

    def num_steps(self) -> int:
        return int(self.burn_in) + int(self.steps)

    def segments(self):
        return ((self.burn_in, self.renorm), (self.steps, self.renorm))

    def tile_bounds(self) -> tuple[int, int]:
        m = self.step_sizes.shape[0]
        cap = max(64, min(TILE_MAX, TILE_ELEMENTS // max(1, m * self.model.graph.n)))
        return (64, 1 << max(6, int(math.log2(cap))))

    def xla_options(self) -> dict:
        return {}  # XLA's defaults

    @property
    def _wide(self) -> bool:
        return self.layout == "rows"  # (N, M, T); else (N, M T)

    @property
    def _draws(self):
        # the model's draws, from its host tables where the estimator has them
        return self.model if self.tables is None else TableDraws(self.model, self.tables)

    def _draw(self, ctx, rs, step, prev):
        if self.layout == "arrays":
            return ctx.draw_edge_array(self._draws, rs, step, prev)
        return ctx.draw_edges(self._draws, rs, step, prev)

    def _cols(self, t: int):
        ss = self.step_sizes.astype(self.dtype)
        if self._wide:
            return ss[:, None, :]  # (M, 1, K)
        return jnp.repeat(ss, t, axis=0)  # (M T, K)

    def init(self, ctx: TileContext):
        graph = self.model.graph
        n = graph.n
        m = self.step_sizes.shape[0]
        t = ctx.index.shape[0]
        x = initial_states(ctx.rng, ctx.key, ctx.index, n, self.x_init, self.x0, self.dtype)
        d = x - (_rows_sum(x) / n)[None]  # written-out sums: see `_log_norm`
        nrm = jnp.sqrt(_rows_sum(d * d))[None]
        d = d / jnp.where(nrm > 0, nrm, 1)
        d = jnp.broadcast_to(d[:, None, :], (n, m, t)) if self._wide else jnp.tile(d, (1, m))
        rs = ctx.rng.init(ctx.key, ctx.index)
        masks, rs = self._draw(ctx, rs, jnp.uint32(0), None)
        expo = jnp.zeros(d.shape[1:], jnp.int64)
        hit = jnp.full(d.shape[1:], -1, jnp.int32)
        ln_b = jnp.where(self.burn_in == 0, _log_norm(d, expo), jnp.zeros((), jnp.float64))
        return (d, masks, rs, expo, hit, ln_b), None

    def step(self, ctx: TileContext, state, k, xs_k):
        d, masks, rs, expo, hit, ln_b = state
        graph = self.model.graph
        m = self.step_sizes.shape[0]
        period = self.step_sizes.shape[1]
        cols = self._cols(ctx.index.shape[0])
        s = cols[..., 0] if period == 1 else cols[..., k % jnp.uint32(period)]
        if self.layout == "arrays":  # the schedules' columns share each path's edge states
            xn = consensus_gather(graph, d, jnp.tile(masks, (1, m)), s)
        else:
            b = unpack_masks(masks, graph.num_edges)
            b = b if self._wide else jnp.tile(b, (1, m))
            xn = consensus_step(graph, d, b, s, unroll=self._wide)
        d = xn - xn[:1]
        cons = _rows_all(d == jnp.zeros((), self.dtype))  # (M, T) or (M T,)
        hit = jnp.where((hit < 0) & cons, (k + 1).astype(jnp.int32), hit)
        nxt, rs = self._draw(ctx, rs, k + jnp.uint32(1), masks)
        return (d, nxt, rs, expo, hit, ln_b), None

    def end_period(self, ctx: TileContext, state):
        # Project onto 1-perp, then scale by the power of two 2^-h, h = floor(e/2) for
        # ||d||^2 = f 2^e: exact in floating point, and log ||d(k)|| = expo(k) log 2 +
        # log ||d_scaled(k)|| with an exact integer expo.
        d, masks, rs, expo, hit, ln_b = state
        n = self.model.graph.n
        d = d - (_rows_sum(d) * (1.0 / n)).astype(self.dtype)[None]
        h, scale = _half_exponent(_rows_sum(d * d))
        return (d * scale[None], masks, rs, expo + h.astype(expo.dtype), hit, ln_b)

    def end_segment(self, ctx: TileContext, state, i: int):
        if i == 0:  # the burn-in (called only where it has steps)
            d, masks, rs, expo, hit, _ = state
            return (d, masks, rs, expo, hit, _log_norm(d, expo))
        return state

    def final(self, ctx: TileContext, state):
        d, _, _, expo, hit, ln_b = state
        m, t = self.step_sizes.shape[0], ctx.index.shape[0]
        return (_log_norm(d, expo) - ln_b).reshape(m, t), hit.reshape(m, t)
