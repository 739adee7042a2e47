"""The guided estimator without the engine: one tile of paths with every per-step array
(`run_tile`: tests, debugging) and independent replicates reducing only `L ||d||^2`
(`replicate_d2`: coverage studies)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._engine.rng import Threefry, seed_key_words
from .base import TileContext
from .guided import GuidedEstimator


@jax.jit
def _run_tile_jit(est, ctx):
    state, obs0 = est.init(ctx)

    def body(st, kx):
        k, xs = kx
        st, ob = est.step(ctx, st, k, xs)
        return st, (ob, st[0], st[2])

    ks = jnp.arange(est.num_steps(), dtype=jnp.uint32)
    _, (obs, xs, modes) = jax.lax.scan(body, state, (ks, est.inputs()))
    # the columns of all steps at once after the loop, as `GuidedEstimator.fused_blocks` does
    # (elementwise: the same values): inside the loop XLA fuses the step into every column's
    # output and compiles it once per column
    obs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), obs0, obs)
    lw = obs[1]
    xs = jnp.concatenate([state[0][None], xs])
    return est.observe(ctx, obs), lw, xs, modes


def run_tile(est: GuidedEstimator, seed: int, paths: int, rng=None):
    """Run `est` on the paths `0..paths-1` in one tile, without the engine (tests, debugging).

    **Returns:** `(obs, logw, x, modes)`: `obs` a dict of per-step per-path columns, each shape
    `(steps+1, paths)`; `logw` shape `(steps+1, paths)`, the log-likelihood ratio carried to
    each step; `x` shape `(steps+1, N, paths)` the states; `modes` shape `(steps, paths)` the
    Markov modes drawn at steps `0..steps-1` (zeros for the i.i.d. model).
    """

    rng = Threefry(20) if rng is None else rng
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(seed), jnp.uint32)
        idx = jnp.arange(paths, dtype=jnp.uint32)
        ctx = TileContext(key, idx, jnp.ones(paths, bool), rng)
        obs, lw, xs, modes = _run_tile_jit(est, ctx)
        obs = {n: np.asarray(v) for n, v in obs.items()}
        xs = np.asarray(xs)
        if est.lanes is not None:  # states held in lane order: back to the graph's labels
            xs = xs[:, np.argsort(np.asarray(est.lanes))]
        return obs, np.asarray(lw), xs, np.asarray(modes)


#: Paths per tile of `replicate_d2` (whole replicates).
REPLICATE_TILE = 1 << 12


@functools.partial(jax.jit, static_argnums=2)
def _replicate_sums_jit(est, ctx, n: int):
    state, _ = est.init(ctx)

    def body(st, kx):
        k, xs = kx
        st, ((_, d2), logw) = est.step(ctx, st, k, xs)
        c = (jnp.exp(logw) * d2).reshape(-1, n)
        return st, (jnp.sum(c, 1), jnp.sum(c * c, 1))

    ks = jnp.arange(est.num_steps(), dtype=jnp.uint32)
    _, out = jax.lax.scan(body, state, (ks, est.inputs()))
    return out


def replicate_d2(est: GuidedEstimator, seed: int, replicates: int, paths_each: int, rng=None):
    """Independent replicates of the guided estimate of `E||d(k)||^2` (coverage studies).

    Replicate `r` is the paths `r n .. (r + 1) n - 1` (`n = paths_each`) of the run `seed`,
    run in tiles of whole replicates (at most `REPLICATE_TILE` paths), only `L ||d||^2` reduced.

    **Returns:** `(mean, se)`, each shape `(steps, replicates)` float64: each replicate's
    estimate of `E||d(k)||^2`, `k = 1..steps`, and its standard error.
    """
    rng = Threefry(20) if rng is None else rng
    n = int(paths_each)
    per = max(1, REPLICATE_TILE // n)
    s1, s2 = [], []
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(seed), jnp.uint32)
        for r0 in range(0, replicates, per):
            r = min(per, replicates - r0)
            idx = jnp.arange(r0 * n, (r0 + r) * n, dtype=jnp.uint32)
            a, b = _replicate_sums_jit(est, TileContext(key, idx, jnp.ones(r * n, bool), rng), n)
            s1.append(np.asarray(a))
            s2.append(np.asarray(b))
    s1, s2 = np.concatenate(s1, 1), np.concatenate(s2, 1)
    mean = s1 / n
    se = np.sqrt(np.maximum(s2 - n * mean * mean, 0.0) / (n - 1) / n)
    return mean, se
