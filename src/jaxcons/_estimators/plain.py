"""Plain Monte Carlo: the per-step statistics of `X(k)`, `X(k)^2` and `||d(k)||^2` of real paths."""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._engine.reduce import block_partials, join_lanes
from .._errors import InputError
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
from .._network.draw_tables import TableDraws
from .base import BLOCK, AbstractEstimator, Column, TileContext, run_operand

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
    `(K,)`, the `s_k` in the state dtype; `eps` shape `()` float64, the threshold of `n_below`
    (`run_operand`); static: `x_init` (`"fixed"`, `"normal"`, `"uniform"`),
    `dtype`, `keep` (trajectories recorded by `trace`),
    `kernel`: the name of a registered tile kernel (`TILE_KERNELS`): `"xla"` (the engine's scan)
    or `"native"` (the whole tile in the native CPU kernel, `jaxcons._native`, the same blocks
    to rounding), `tables`: the model's draw tables (`draw_tables()`, computed once on the
    host; every kernel draws from them), or `None` (then the draws compute their thresholds
    inside the program: the same bits).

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
    eps: Float[Array, ""] = eqx.field(converter=run_operand)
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
        bounds = tile_kernel(self.kernel).tile_bounds(self)
        if bounds is not None:
            return bounds
        if self.layout == "arrays":
            t = arrays_tile(self.model)
            return (t, t)
        return super().tile_bounds()

    def program_view(self) -> PlainEstimator:
        # the tail's `m` and `keep` follow the path count and serve the host's accumulator only
        return dataclasses.replace(self, tail=(self.tail[0], 0, 0))

    @property
    def _draws(self):
        # the model's draws, from its host tables where the estimator has them
        return self.model if self.tables is None else TableDraws(self.model, self.tables)

    def _draw(self, ctx: TileContext, rs, step, prev):
        if self._unrolled:
            return ctx.draw_edges(self._draws, rs, step, prev)
        return ctx.draw_edge_array(self._draws, rs, step, prev)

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
        return tile_kernel(self.kernel).run(self, ctx)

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

#: The per-path primitives of a step, in this order: what `plain_obs` gives (and what a tile
#: kernel computes per path and step): `X` (0 where the path is not used), the count word
#: `1 + COUNT_SCALE [X <= eps]` (0 where not used) and `||d||^2` (0 where not used).
PRIMITIVES = ("X", "count", "d2")

#: Every column's per-path value, as a monomial of `PRIMITIVES` (their exponents, in order):
#: the one place where a statistic is defined from the state. The XLA program (`plain_columns`)
#: and the native kernel (`jaxcons._native`, which computes the primitives and reduces these
#: monomials by the block trees) both evaluate it with `monomial`. The `"top"` column
#: `tail_d2` is the tail diagnostic's (`PlainEstimator.columns`).
MONOMIALS = {
    "counts": (0, 1, 0),
    "sum_X": (1, 0, 0),
    "sum_X2": (2, 0, 0),
    "sum_X4": (4, 0, 0),
    "sum_d2": (0, 0, 1),
    "sum_d4": (0, 0, 2),
    "max_X2": (2, 0, 0),
    "max_d2": (0, 0, 1),
    "tail_d2": (0, 0, 1),
}
if not set(MONOMIALS) >= {c for c, _ in DEVICE_COLUMNS}:  # else it fails in a compiled program
    raise RuntimeError("every device column needs its monomial in MONOMIALS")


def power(v, e: int):
    """`v^e` for an integer `e >= 1` by binary powering, the lowest bit first (`v^4` is
    `(v v)(v v)`): the order of the products, hence the bits, that a tile kernel follows."""
    if not isinstance(e, int | np.integer) or e < 1:
        raise ValueError(f"the exponent must be an integer >= 1, got {e!r}")
    out, base = None, v
    while True:
        if e & 1:
            out = base if out is None else out * base
        e >>= 1
        if not e:
            return out
        base = base * base


def monomial(prims, exps):
    """The product of `power(prims[i], exps[i])` over the primitives with `exps[i] > 0`, left
    to right (at least one exponent is positive)."""
    out = None
    for v, e in zip(prims, exps, strict=True):
        if e:
            p = power(v, e)
            out = p if out is None else out * p
    if out is None:
        raise ValueError(f"a monomial needs a positive exponent, got {tuple(exps)}")
    return out


# --------------------------------------------------------------------------- tile kernels
class TileKernel:
    """How the tiles of a `PlainEstimator` run: the interface a compiled kernel implements to
    take the place of the engine's `lax.scan` (`register_tile_kernel`; `simulate(kernel=name)`).

    A kernel computes, for every path and step, the per-path `PRIMITIVES`, and reduces the
    columns' `MONOMIALS` of them by the fixed block trees of `jaxcons._engine.reduce`: the
    tile's `(C, K + 1, T // BLOCK)` float64 blocks in `est.columns()` order (with the tail
    diagnostic the tuple `(blocks, tops)`, `jaxcons._engine.core.tile_outputs`), equal to the
    XLA program's to rounding.

    Subclasses set `name` and override what differs; this base is the XLA program itself."""

    #: The name `simulate(kernel=...)` takes.
    name: str = "xla"
    #: Whether `kernel="auto"` may take it (where it covers the run and is available).
    auto: bool = False

    def unsupported_reason(self, model, dtype, rng) -> str | None:
        """Why the kernel cannot run the plain estimator of `model` with state `dtype` and the
        generator `rng`, or None; a function of the arguments only (not of whether the
        kernel is built here: `unavailable_reason`)."""
        return None

    def unavailable_reason(self) -> str | None:
        """Why the kernel cannot run on this machine (not built, disabled, ...), or None."""
        return None

    def auto_reason(self) -> str | None:
        """Why `kernel="auto"` does not take this kernel even where it runs, or None."""
        return None if self.auto else f"kernel='auto' does not take the {self.name} kernel"

    def auto_unsupported_reason(self, model, dtype, rng) -> str | None:
        """Why `kernel="auto"` does not take this kernel for this run although it covers it
        (by name it runs), or None; a function of the arguments only."""
        return None

    def tile_bounds(self, est: PlainEstimator) -> tuple[int, int] | None:
        """The tiles (`AbstractEstimator.tile_bounds`) `est` runs in with this kernel, or None:
        the estimator's own (a function of `est` only: the tile never changes the numbers)."""
        return None

    def describe(self) -> str:
        """What a result's `metadata["kernel"]` records."""
        return self.name

    def record(self) -> dict | None:
        """A JSON-serialisable record of the kernel's build (`metadata["kernel_status"]`), or
        None."""
        return None

    def run(self, est: PlainEstimator, ctx: TileContext):
        """The tile's blocks (see the class docstring); None: the engine runs its scan."""
        return None


#: The registered tile kernels by name: `"xla"` built in; `"native"` registered by
#: `jaxcons._native` (imported with the package). Registration order is `kernel="auto"`'s
#: order of preference.
TILE_KERNELS: dict[str, TileKernel] = {"xla": TileKernel()}


def register_tile_kernel(kernel: TileKernel) -> None:
    """Add (or replace) the tile kernel `kernel.name`."""
    if not isinstance(kernel, TileKernel) or not isinstance(kernel.name, str):
        raise TypeError(f"kernel must be a TileKernel with a str name, got {kernel!r}")
    TILE_KERNELS[kernel.name] = kernel


def tile_kernel(name: str) -> TileKernel:
    """The registered tile kernel `name` (`ValueError` naming the registered ones)."""
    try:
        return TILE_KERNELS[name]
    except KeyError:
        raise ValueError(
            f"kernel must be one of {', '.join(sorted(TILE_KERNELS))}, got {name!r}"
        ) from None


def kernel_names() -> tuple[str, ...]:
    """What `simulate(kernel=...)` takes: `"auto"`, then the registered kernels' names."""
    return ("auto", *sorted(TILE_KERNELS))


def resolve_kernel(kernel: str, model, dtype, rng) -> str:
    """The registered kernel that runs `simulate(kernel=kernel)`: a named one if it covers the
    run and is available here (else `InputError` saying why not); for `"auto"`, the first
    registered kernel with `auto` set that covers the run, takes it under `"auto"`
    (`auto_unsupported_reason`) and is available, else `"xla"`."""

    if kernel != "auto":
        k = tile_kernel(kernel)
        why = k.unsupported_reason(model, dtype, rng) or k.unavailable_reason()
        if why is not None:
            raise InputError(f"kernel={kernel!r} cannot run: {why}; use kernel='xla' or 'auto'")
        return kernel
    for k in TILE_KERNELS.values():
        if k.auto_reason() is None and k.unsupported_reason(model, dtype, rng) is None:
            if k.auto_unsupported_reason(model, dtype, rng) is None:
                if k.unavailable_reason() is None:
                    return k.name
    return "xla"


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
    """Every column of `MONOMIALS` per path from `plain_obs` (its `PRIMITIVES` in float64)."""
    xf, cnt, d = obs
    prims = (xf.astype(jnp.float64), cnt.astype(jnp.float64), d)
    return {name: monomial(prims, exps) for name, exps in MONOMIALS.items()}


@functools.partial(jax.jit, static_argnums=3)
def _block_columns(x, valid, eps, block: int):
    # compiled, as in the engine (op by op, each operation would compile on its own)
    vals = plain_columns(plain_obs(x, valid, eps))
    ops = tuple(op for _, op in DEVICE_COLUMNS)
    parts = block_partials(tuple(vals[n] for n, _ in DEVICE_COLUMNS), ops, block)
    return join_lanes(parts, ops)


def plain_block_statistics(x, valid, eps: float, block: int) -> dict[str, np.ndarray]:
    """Reference: the named block columns of one state `x` (shape `(N, T)`), as the engine
    computes them (`step_values`, `plain_columns`, the pairwise block trees). Needs float64."""

    out = _block_columns(x, valid, eps, block)
    res = {n: np.asarray(v) for (n, _), v in zip(DEVICE_COLUMNS, out, strict=True)}
    res["n_finite"], res["n_below"] = split_counts(res.pop("counts"))
    return res
