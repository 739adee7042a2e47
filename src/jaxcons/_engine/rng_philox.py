"""Philox-4x32-10: a counter-based generator with four words per block (measured alternative).

Philox-4x32 with 10 rounds (Salmon, Moraes, Dror, Shaw, SC 2011, the same paper as Threefry;
passes BigCrush, per its Table 2; the Random123 library; cuRAND's and NumPy's Philox family)
turns a 128-bit counter and a 64-bit key into four uint32 words with 10 rounds of two
32 x 32 -> 64-bit multiplications. On a GPU the multiplications are native; on XLA's CPU backend
they go through 64-bit lanes (half the SIMD width), which is why it does not beat Threefry there
(see `benchmarks/proto/generators.py`).

Counters (all uint32): words of path `p` at step `k`, block `m`: `philox(key, (p, m, k, 0))`;
node words for random initial states: `philox(key, (p, i, 0, 1))`. Every word is a pure function
of `(seed, global path index, step, word number)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .rng_threefry import AbstractGenerator

#: Philox-4x32 multipliers and Weyl key increments (Random123 `philox.h`).
PHILOX_M = (0xD2511F53, 0xCD9E8D57)
PHILOX_W = (0x9E3779B9, 0xBB67AE85)
PHILOX_ROUNDS = 10


def _mulhilo(a, m: int):
    """`(hi, lo)` of the 64-bit product of uint32 `a` and the constant `m`."""
    with jax.enable_x64(True):
        p = a.astype(jnp.uint64) * jnp.uint64(m)
        return (p >> jnp.uint64(32)).astype(jnp.uint32), p.astype(jnp.uint32)


def philox4x32(k0, k1, c0, c1, c2, c3, rounds: int = PHILOX_ROUNDS):
    """The Philox-4x32 block function, elementwise over broadcast uint32 arrays: four words."""
    k0 = jnp.asarray(k0, jnp.uint32)
    k1 = jnp.asarray(k1, jnp.uint32)
    c = [jnp.asarray(v, jnp.uint32) for v in (c0, c1, c2, c3)]
    c = list(jnp.broadcast_arrays(*c))
    for r in range(rounds):
        if r:
            k0 = k0 + jnp.uint32(PHILOX_W[0])
            k1 = k1 + jnp.uint32(PHILOX_W[1])
        hi0, lo0 = _mulhilo(c[0], PHILOX_M[0])
        hi1, lo1 = _mulhilo(c[2], PHILOX_M[1])
        c = [hi1 ^ c[1] ^ k0, lo1, hi0 ^ c[3] ^ k1, lo0]
    return tuple(c)


class Philox4x32(AbstractGenerator):
    """Counter-based Philox-4x32-10."""

    @property
    def name(self) -> str:
        return "philox4x32-10"

    @property
    def description(self) -> str:
        return (
            "philox4x32-10 (counter-based; key=(seed hi, seed lo), counter=(path, block, step, 0))"
        )

    def words(self, state, key, index, step, count: int):
        kw = jnp.asarray(key, jnp.uint32)
        p = jnp.asarray(index, jnp.uint32)
        k = jnp.asarray(step, jnp.uint32)
        out = []
        for m in range(-(-count // 4)):
            out.extend(philox4x32(kw[0], kw[1], p, jnp.uint32(m), k, jnp.uint32(0)))
        return tuple(out[:count]), state

    def word_array(self, state, key, index, step, count: int):
        # every block in one call over a (blocks, T) counter: the same words as `words`
        kw = jnp.asarray(key, jnp.uint32)
        p = jnp.asarray(index, jnp.uint32)
        blocks = -(-count // 4)
        m = jnp.arange(blocks, dtype=jnp.uint32)[:, None]
        k = jnp.asarray(step, jnp.uint32)
        y = philox4x32(kw[0], kw[1], jnp.broadcast_to(p, (blocks,) + p.shape), m, k, jnp.uint32(0))
        return jnp.stack(y, axis=1).reshape((4 * blocks,) + p.shape)[:count], state

    def node_words(self, key, index, n: int):
        kw = jnp.asarray(key, jnp.uint32)
        p = jnp.asarray(index, jnp.uint32)
        ctr0 = jnp.broadcast_to(p[None, :], (n, p.shape[0]))
        ctr1 = jnp.broadcast_to(jnp.arange(n, dtype=jnp.uint32)[:, None], (n, p.shape[0]))
        y = philox4x32(kw[0], kw[1], ctr0, ctr1, jnp.uint32(0), jnp.uint32(1))
        return y[0], y[1]
