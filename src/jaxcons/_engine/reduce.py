"""Per-block reductions of per-path values by fixed pairwise trees (bitwise reproducible).

A tile of `T` paths is cut into blocks of `block` consecutive global paths. Each block is halved
repeatedly, its first half added to its second (`v[:h] + v[h:]`, a fixed pairwise tree of
slices: XLA does not reassociate floating-point operations), down to `lanes` partial values; the
lanes are joined by another fixed pairwise tree once per tile (`join_lanes`). Lane `l` thus
reduces the block's paths `l, l + lanes, l + 2 lanes, ...`. Every halving reads two contiguous
halves, so XLA's loops vectorise over the paths. Every number depends only on the block's own
paths, never on the tile, the chunk or the device.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: Lanes of the partial reductions (interleaved pairwise trees per block).
LANES = 4


def _max(a, b):
    """The larger of `a` and `b` by a select (a "max" column holds no NaN, so this is
    `jnp.maximum` without its NaN propagation, which costs several instructions per element)."""
    return jnp.where(a >= b, a, b)


#: The reductions a column may ask for.
OPS = {"sum": jnp.add, "max": _max}


def pair_tree(v, axis: int, op):
    """Reduce `axis` (a power of two) by a fixed pairwise tree of slices (no reassociation)."""
    return jax.lax.squeeze(halve(v, axis, 1, op), (axis,))


def halve(v, axis: int, width: int, op):
    """Halve `axis` (a power of two) by `op(first half, second half)` down to `width`."""
    while v.shape[axis] > width:
        h = v.shape[axis] // 2
        v = op(
            jax.lax.slice_in_dim(v, 0, h, axis=axis), jax.lax.slice_in_dim(v, h, 2 * h, axis=axis)
        )
    return v


def block_partials(values, ops, block: int, lanes: int = LANES) -> tuple:
    """Partial reductions of one step: for each array of `values` (shape `(..., T)`, the paths
    on the last axis; with its op name in `ops`), an array of shape `(..., T // block, lanes)`
    (every leading index reduced on its own, by the same tree)."""
    out = []
    for v, op in zip(values, ops, strict=True):
        t = v.shape[-1]
        blocked = v.reshape(v.shape[:-1] + (t // block, block))
        out.append(halve(blocked, blocked.ndim - 1, lanes, OPS[op]))
    return tuple(out)


def join_lanes(parts, ops) -> tuple:
    """Join the lanes (last axis) of `block_partials` outputs by a fixed pairwise tree."""
    return tuple(pair_tree(p, p.ndim - 1, OPS[op]) for p, op in zip(parts, ops, strict=True))
