"""The estimator protocol: the per-step work that the path engine runs for every path.

An estimator is an `eqx.Module` in the spirit of blackjax's `init` / `step`: the engine
(`jaxcons._engine`) owns everything about *which* paths run *where* (global path indices,
padding, tiles, chunks, devices, processes, checkpoints, progress, randomness), and calls the
estimator's pure functions on one **tile** of `T` paths at a time, inside `jax.jit` +
`shard_map`, with float64 enabled (`jax.enable_x64(True)`). Paths always sit on the **last**
axis of every per-path array.

**What the engine calls, in order, for one tile** (`ctx` is a `TileContext`):

1. `state, obs = est.init(ctx)`: the state of the tile at step 0 (any pytree of arrays
   whose last axis is `T`; it may hold an rng state from `ctx.rng.init`, a float64 log-weight,
   packed edge masks, ...), and `obs` the observed per-path values of step 0 (see below).
2. For each segment `(length, period)` of `est.segments()` in order, and for the global steps
   `k` of that segment: `state, obs = est.step(ctx, state, k, xs_k)`, where `k` is a uint32
   scalar (the step being taken: state `k` -> state `k + 1`), `xs_k` is the slice `k` of
   `est.inputs()` (a pytree whose leaves have leading axis `est.num_steps()`, e.g. the step sizes
   `s_k`, or a table of `N x N` matrices `H_{k+1}`; scanned as `lax.scan`'s `xs`), and `obs` the
   observed values of state `k + 1`. When `period > 0`, `state = est.end_period(ctx, state)` is
   called after every `period` steps of the segment and after its last step; after the segment,
   `state = est.end_segment(ctx, state, i)` (`i` the segment's index; segments without steps
   are skipped). For `"paths"` estimators the engine runs every step in one loop, with these
   calls under `lax.cond` where they are due, and a segment's length and period may be 0-d
   integer arrays (fields of the estimator, hence operands of the compiled program: one
   program for every step count).
3. Output, by `est.output`:
   - `"blocks"`: per-step statistics. `obs` is any compact pytree of per-path values (it is
     carried to the next step, so keep it small); the engine calls `est.observe(ctx, obs)`,
     which returns a dict `{column name: (T,) float64}` with one entry per `Column` of
     `est.columns()` (default: `obs` is that dict already). The engine reduces each column
     over every block of `BLOCK` consecutive global paths by a fixed pairwise tree (`"sum"`
     or `"max"`), for every step `k = 0..num_steps()`, so that every number depends only on
     the block's own paths.
     Padding paths (`ctx.valid == False`) must contribute `0` to every `"sum"` column and a
     value no larger than any real one (e.g. `0` for non-negative columns) to `"max"` columns,
     which never hold NaN (their reduction is a select, not NaN-propagating).
     Weighted estimators emit `w * f` and `(w * f) ** 2` as their own `"sum"` columns.
     On the host the engine hands the blocks, in increasing block order, to
     `est.accumulator()` (an `AbstractAccumulator`), which merges them.
   - `"paths"`: per-path final values. `obs` is ignored (return `None`); after the last step
     the engine calls `out = est.final(ctx, state)` (a pytree of arrays whose last axis is `T`)
     and returns, for each leaf, the values of paths `0..paths-1` in path order (padding removed)
     as NumPy arrays.

Everything an estimator computes from `ctx` is a pure function of `(seed, global path index,
step)`, so the engine's results are bitwise the same for every chunk size, tile size, device
count and process count. Estimators never see chunk or device boundaries. One trap: XLA's order
of a reduction over a major axis (e.g. `jnp.sum(x, axis=0)` over the nodes of an `(N, T)` state)
may depend on `T`, so the last bit of such a sum can change with the tile; write small sums out
(`x[0] + x[1] + ...`), as `jaxcons._kernels.step_values` does.

**Arrays versus static configuration.** The engine splits the estimator with
`eqx.partition(est, eqx.is_array)`: array leaves (model parameters, `x0`, tables) are
arguments of the compiled program, everything else (sizes, flags, Python numbers) is static
and keys the compilation cache; use `eqx.field(static=True)` for such fields.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Bool, PyTree, UInt32

#: Number of consecutive global paths per statistics block (the atomic unit of the reduction).
BLOCK = 512


class Column(NamedTuple):
    """A named per-step block statistic: `op` is `"sum"` or `"max"` over the block's paths, or
    `"top"`: the maxima of the block's `est.tail_lanes` interleaved groups of paths (the tail
    diagnostic's entries, `jaxcons._engine.core.lane_maxima`; merged by the accumulator)."""

    name: str
    op: str


class TileContext(eqx.Module):
    """What the engine passes to the estimator for one tile of `T` paths.

    **Attributes:**

    - `key`: shape `(2,)` uint32, the run's key (from the seed).
    - `index`: shape `(T,)` uint32, the **global** indices of the tile's paths.
    - `valid`: shape `(T,)` bool, `index < paths` (False on padding paths).
    - `rng`: the generator (`jaxcons._engine.rng.AbstractGenerator`, static). Per-path-step
      words: `words, rng_state = ctx.rng.words(rng_state, ctx.key, ctx.index, k, count)` gives a
      tuple of `count` arrays of shape `(T,)` uint32, a pure function of (seed, path, step, word
      number); `rng_state = ctx.rng.init(ctx.key, ctx.index)` is the per-path generator state
      (an empty tuple for counter-based generators; carry it in the estimator's state).
      Edge draws: `ctx.draw_edges(model, rng_state, k, prev)` (see there).
    """

    key: UInt32[Array, "2"]
    index: UInt32[Array, " T"]
    valid: Bool[Array, " T"]
    rng: Any = eqx.field(static=True)

    def draw_edges(self, model, rng_state, step, prev):
        """The packed edge masks of step `step` for every path: `(masks, rng_state)`.

        `prev=None` draws `b(0)` from the model's initial law, otherwise `b(step)` given the
        previous masks `prev` (the model decides whether it uses them). `masks` is a tuple of
        `ceil(E / 32)` uint32 arrays of shape `(T,)`: bit `e % 32` of word `e // 32` is `b_e`
        (thresholds from the model's float64 probabilities, see `jaxcons._network.base`).
        """
        words, rng_state = self.rng.words(
            rng_state, self.key, self.index, step, model.words_per_step
        )
        if prev is None:
            return model.draw_initial(words), rng_state
        return model.draw_next(words, prev), rng_state

    def draw_edge_array(self, model, rng_state, step, prev):
        """`draw_edges` in the array layout (large graphs): the step's words as one
        `(words_per_step, T)` array and the masks as one `(ceil(E / 32), T)` uint32 array
        (`prev` too); the same bits, with a program that does not grow with the edge count."""
        words, rng_state = self.rng.word_array(
            rng_state, self.key, self.index, step, model.words_per_step
        )
        if prev is None:
            return model.draw_initial_array(words), rng_state
        return model.draw_next_array(words, prev), rng_state


def run_operand(v):
    """A run's scalar setting (such as the `frac_below_eps` threshold, which follows `x0`) as a
    float64 0-d array: an operand of the compiled program, so that a new value does not make a
    new program (a Python float would be part of its cache key). A JAX array (a tracer inside a
    transformation) is kept as it is."""
    return v if isinstance(v, jax.Array) else np.asarray(v, np.float64)


class AbstractAccumulator(abc.ABC):
    """Host-side merge of per-block statistics (float64 NumPy), for `"blocks"` estimators.

    The engine calls `merge(blocks, valid)` once per chunk, with the chunk's blocks in increasing
    global block order, and saves `arrays()` to the checkpoint after every chunk.
    """

    #: Valid (non-padding) paths merged so far; blocks merged so far.
    paths_done: int
    blocks_done: int

    @abc.abstractmethod
    def merge(self, blocks: dict[str, np.ndarray], valid: np.ndarray) -> None:
        """Merge `blocks[name]` (shape `(num_steps + 1, nb)` float64, one entry per column) of
        `nb` consecutive blocks; `valid` (shape `(nb,)`) counts each block's real paths."""

    @abc.abstractmethod
    def arrays(self) -> dict[str, np.ndarray]:
        """The state as NumPy arrays (for the checkpoint), counters included."""

    @classmethod
    @abc.abstractmethod
    def from_arrays(cls, d) -> AbstractAccumulator:
        """Rebuild from `arrays()`."""


class AbstractEstimator(eqx.Module):
    """A per-step estimator run by the path engine (see the module docstring for the calls)."""

    #: `"blocks"` (per-step block statistics) or `"paths"` (per-path final values).
    output: ClassVar[str] = "blocks"
    #: `"blocks"`: reduce the columns of one op stacked, as one array (a smaller program, faster
    #: to compile; the same tree per column), instead of one array per column (which lets XLA
    #: fuse each column's values into its reduction, which plain Monte Carlo's cheap step on
    #: small graphs wants).
    stack_columns: ClassVar[bool] = False

    @abc.abstractmethod
    def num_steps(self) -> int:
        """The number of steps `K` (`step` is called for `k = 0..K-1`)."""

    def segments(self) -> tuple[tuple[int, int], ...]:
        """`((length, period), ...)` with lengths summing to `num_steps()`; `period = 0`: no
        `end_period` calls. Default: one segment without periods."""
        return ((self.num_steps(), 0),)

    def inputs(self) -> PyTree:
        """Per-step inputs: a pytree of arrays with leading axis `num_steps()` (default none)."""
        return None

    def columns(self) -> tuple[Column, ...]:
        """The named block statistics (`"blocks"` output only)."""
        return ()

    def observe(self, ctx: TileContext, obs: PyTree) -> dict[str, Array]:
        """`{column name: (T,) float64}` from the compact observation `obs` of one step."""
        return obs

    @abc.abstractmethod
    def init(self, ctx: TileContext) -> tuple[PyTree, dict[str, Array] | None]:
        """`(state, obs)` at step 0 for the tile's paths."""

    @abc.abstractmethod
    def step(
        self, ctx: TileContext, state: PyTree, k, xs_k: PyTree
    ) -> tuple[PyTree, dict[str, Array] | None]:
        """One step `k -> k + 1`: `(state, obs of state k + 1)`."""

    def end_period(self, ctx: TileContext, state: PyTree) -> PyTree:
        """Called after every `period` steps of a segment and after its last step."""
        return state

    def end_segment(self, ctx: TileContext, state: PyTree, i: int) -> PyTree:
        """Called after segment `i`."""
        return state

    def final(self, ctx: TileContext, state: PyTree) -> PyTree:
        """`"paths"` output: per-path final values, a pytree of arrays with last axis `T`."""
        raise NotImplementedError

    def accumulator(self) -> AbstractAccumulator:
        """A fresh host-side accumulator (`"blocks"` output only)."""
        raise NotImplementedError

    def accumulator_from_arrays(self, d) -> AbstractAccumulator:
        """The accumulator saved in a checkpoint as `arrays()`."""
        return type(self.accumulator()).from_arrays(d)

    def fused_blocks(self, ctx: TileContext) -> Array | None:
        """A `"blocks"` estimator may compute a whole tile in one call (a native kernel) and
        return its `(C, K + 1, T // BLOCK)` float64 blocks; they must be the scan's, bit for
        bit. Default `None`: the engine runs `init`, `step` and `observe` in a `lax.scan`."""
        return None

    def tile_bounds(self) -> tuple[int, int]:
        """`(smallest, largest)` tile (paths per inner scan, powers of two). `"blocks"`
        estimators need tiles that are multiples of `BLOCK`."""
        return (BLOCK, 8192)

    def program_view(self) -> AbstractEstimator:
        """The estimator as its compiled program sees it: settings that only the host uses
        (e.g. how many tail entries the accumulator keeps, which follows the path count) set to
        a neutral value, so that they do not key another compilation. Default: `self`."""
        return self

    def xla_options(self) -> dict | None:
        """XLA compiler options for this estimator's program; `None`: the engine's defaults
        (`jaxcons._engine.core.COMPILER_OPTIONS`). They may change the last bits of reductions
        (e.g. 512-bit vectorisation of `segment_sum`), so they are part of the numbers."""
        return None

    def trace(self, state: PyTree) -> PyTree:
        """Optional: what `jaxcons._engine.trace` records per step (e.g. kept trajectories)."""
        raise NotImplementedError
