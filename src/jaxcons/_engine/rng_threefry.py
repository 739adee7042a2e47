"""The generator interface and counter-based Threefry-2x32 (20 or 13 rounds).

Threefry-2x32 (Salmon, Moraes, Dror, Shaw, "Parallel random numbers: as easy as 1, 2, 3",
SC 2011; the Random123 library; JAX's default generator) is counter based: every word is a pure
function of `(seed, global path index, step, word number)`, so results do not depend on chunk
sizes, tile sizes or the number of devices. 20 rounds pass TestU01's BigCrush with a wide margin
(13 is the fewest that pass, see the paper's Table 2). The implementation is our own `jnp` code
(faster on XLA's CPU backend than binding `jax.extend.random.threefry2x32_p`); the tests check it
against the Random123 known-answer vectors and against `jax.extend.random.threefry_2x32`.

Domain separation of the counters (all words uint32):

- step key `K_k = threefry(key, (k, 0))`;
- words of path `p` at step `k`, pair `m`: `threefry(K_k, (p, m)) = (w_{2m}, w_{2m+1})`;
- initial-state key `K_init = threefry(key, (2^32 - 1, 1))`, node words `threefry(K_init, (p, i))`.

**The generator interface** (what the engine and the estimators use, so that another generator
can be swapped in): `init(key, index) -> state` (the per-path generator state carried through the
scan; an empty tuple for counter-based generators), `words(state, key, index, step, count) ->
(words, state)` (a tuple of `count` uint32 arrays of shape `(T,)`), `word_array(...)` (the same
words as one `(count, T)` array; by default stacked), `node_words(key, index, n) -> (w0, w1)`
(two `(n, T)` uint32 arrays for random initial states) and `name`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._errors import InputError

#: Threefry-2x32 rotation constants (Random123 `threefry.h`, `R_32x2_*`).
THREEFRY_ROTATIONS = (13, 15, 26, 6, 17, 29, 16, 24)
#: Threefry key-schedule parity constant.
THREEFRY_PARITY = 0x1BD11BDA
#: Rounds supported by `threefry2x32`: 20 (default, JAX's and Random123's) or 13.
THREEFRY_ROUNDS = (13, 20)


def _rotl(x, r: int):
    return (x << jnp.uint32(r)) | (x >> jnp.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1, rounds: int = 20):
    """The Threefry-2x32 block function (Random123), elementwise over broadcast uint32 arrays.

    **Arguments:** `k0, k1` the two key words, `x0, x1` the two counter words (uint32 arrays,
    broadcast together); `rounds` 20 (default) or 13.

    **Returns:** the pair `(y0, y1)` of uint32 arrays of the broadcast shape.

    >>> import jax.numpy as jnp
    >>> y = threefry2x32(jnp.uint32(0x13198a2e), jnp.uint32(0x03707344),
    ...                  jnp.uint32(0x243f6a88), jnp.uint32(0x85a308d3))
    >>> [hex(int(v)) for v in y]
    ['0xc4923a9c', '0x483df7a0']
    """
    if rounds not in THREEFRY_ROUNDS:
        raise InputError(f"rounds must be one of {THREEFRY_ROUNDS}, got {rounds!r}")
    k0 = jnp.asarray(k0, jnp.uint32)
    k1 = jnp.asarray(k1, jnp.uint32)
    x0 = jnp.asarray(x0, jnp.uint32)
    x1 = jnp.asarray(x1, jnp.uint32)
    k2 = k0 ^ k1 ^ jnp.uint32(THREEFRY_PARITY)
    ks = (k0, k1, k2)
    x0 = x0 + k0
    x1 = x1 + k1
    for r in range(rounds):
        x0 = x0 + x1
        x1 = _rotl(x1, THREEFRY_ROTATIONS[r % 8])
        x1 = x1 ^ x0
        if r % 4 == 3:  # key injection after every 4 rounds
            s = (r + 1) // 4
            x0 = x0 + ks[s % 3]
            x1 = x1 + ks[(s + 1) % 3] + jnp.uint32(s)
    return x0, x1


def seed_key_words(seed) -> np.ndarray:
    """The key `(hi, lo)` (uint32, shape `(2,)`) of a seed in `[0, 2^64)`, as `PRNGKey` does."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed must be an integer in [0, 2^64), got {seed!r}")
    seed = int(seed)
    if not 0 <= seed < 2**64:
        raise InputError(f"seed must be an integer in [0, 2^64), got {seed}")
    return np.array([seed >> 32, seed & 0xFFFFFFFF], dtype=np.uint32)


class AbstractGenerator(eqx.Module):
    """A per-path-step source of uint32 words (see the module docstring for the interface)."""

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """The generator's name as recorded in the result metadata."""

    def init(self, key, index):
        """The per-path generator state (empty for counter-based generators)."""
        return ()

    @abc.abstractmethod
    def words(self, state, key, index, step, count: int):
        """`(words, state)`: `count` uint32 words of shape `(T,)` for every path at `step`."""

    def word_array(self, state, key, index, step, count: int):
        """`(words, state)`: the words of `words(...)` stacked, shape `(count, T)`, for a
        consumer that takes them as one array (a generator may compute them more compactly)."""
        w, state = self.words(state, key, index, step, count)
        if not w:
            return jnp.zeros((0,) + jnp.shape(index), jnp.uint32), state
        return jnp.stack(w), state

    @abc.abstractmethod
    def node_words(self, key, index, n: int):
        """`(w0, w1)`, each `(n, T)` uint32: words for random initial states."""


class Threefry(AbstractGenerator):
    """Counter-based Threefry-2x32 with `rounds` rounds (20, the default, or 13)."""

    rounds: int = eqx.field(static=True, default=20)

    def __check_init__(self):
        if self.rounds not in THREEFRY_ROUNDS:
            raise InputError(f"rounds must be one of {THREEFRY_ROUNDS}, got {self.rounds!r}")

    @property
    def name(self) -> str:
        return f"threefry2x32-{self.rounds}"

    def step_key(self, key, step):
        """The key `K_k = threefry(key, (k, 0))` of step `k` (a pair of uint32 scalars)."""
        kw = jnp.asarray(key, jnp.uint32)
        return threefry2x32(kw[0], kw[1], jnp.asarray(step, jnp.uint32), jnp.uint32(0), self.rounds)

    def words(self, state, key, index, step, count: int):
        k0, k1 = self.step_key(key, step)
        p = jnp.asarray(index, jnp.uint32)
        out = []
        for m in range((count + 1) // 2):
            y0, y1 = threefry2x32(k0, k1, p, jnp.uint32(m), self.rounds)
            out.extend((y0, y1))
        return tuple(out[:count]), state

    def word_array(self, state, key, index, step, count: int):
        # all blocks in one call over a (blocks, T) counter: the same words as `words`, with one
        # copy of the rounds in the program instead of one per block (XLA's compile time grows
        # with the copies). The written-out plain step does not use it: there XLA would
        # materialise the (blocks, T) arrays instead of fusing each word into its use.
        k0, k1 = self.step_key(key, step)
        p = jnp.asarray(index, jnp.uint32)
        blocks = (count + 1) // 2
        m = jnp.arange(blocks, dtype=jnp.uint32)[:, None]
        y0, y1 = threefry2x32(k0, k1, jnp.broadcast_to(p, (blocks,) + p.shape), m, self.rounds)
        return jnp.stack([y0, y1], axis=1).reshape((2 * blocks,) + p.shape)[:count], state

    def node_words(self, key, index, n: int):
        kw = jnp.asarray(key, jnp.uint32)
        k0, k1 = threefry2x32(kw[0], kw[1], jnp.uint32(0xFFFFFFFF), jnp.uint32(1), self.rounds)
        p = jnp.asarray(index, jnp.uint32)
        ctr0 = jnp.broadcast_to(p[None, :], (n, p.shape[0]))
        ctr1 = jnp.broadcast_to(jnp.arange(n, dtype=jnp.uint32)[:, None], (n, p.shape[0]))
        return threefry2x32(k0, k1, ctr0, ctr1, self.rounds)
