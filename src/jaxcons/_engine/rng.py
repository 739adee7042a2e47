"""The engine's random-number generators by name, and `as_generator`.

Three generators implement the interface of `AbstractGenerator` (`rng_threefry`):

- `threefry2x32-20` / `threefry2x32-13`: counter based (`rng_threefry.Threefry`), the guided
  estimator's generator and the one for random initial states;
- `xoshiro128++`: one stream per path seeded by Threefry (`rng_xoshiro.Xoshiro128pp`), the plain
  estimator's default (`jaxcons._simulate.auto_generator` says when);
- `philox4x32-10`: counter based (`rng_philox.Philox4x32`), an alternative.

Every word of each is a pure function of `(seed, global path index, step, word number)`, so
results do not depend on chunk sizes, tiles, devices or processes.
"""

from __future__ import annotations

from .._errors import InputError
from .rng_philox import Philox4x32
from .rng_threefry import (
    THREEFRY_PARITY,
    THREEFRY_ROTATIONS,
    THREEFRY_ROUNDS,
    AbstractGenerator,
    Threefry,
    seed_key_words,
    threefry2x32,
)
from .rng_xoshiro import Xoshiro128pp

__all__ = [
    "GENERATORS",
    "THREEFRY_PARITY",
    "THREEFRY_ROTATIONS",
    "THREEFRY_ROUNDS",
    "AbstractGenerator",
    "Philox4x32",
    "Threefry",
    "Xoshiro128pp",
    "as_generator",
    "seed_key_words",
    "threefry2x32",
]

#: Generators by name (`simulate(..., rng=name)`).
GENERATORS = {
    "threefry2x32-20": Threefry(20),
    "threefry2x32-13": Threefry(13),
    "xoshiro128++": Xoshiro128pp(),
    "philox4x32-10": Philox4x32(),
}


def as_generator(rng, allow_auto: bool = False) -> AbstractGenerator:
    """A generator from its name or itself; `InputError` naming the choices otherwise (with
    `"auto"` among them where the caller resolves it, `allow_auto`)."""
    if isinstance(rng, AbstractGenerator):
        return rng
    if isinstance(rng, str) and rng in GENERATORS:
        return GENERATORS[rng]
    names = ("auto", *GENERATORS) if allow_auto else tuple(GENERATORS)
    raise InputError(f"rng must be one of {', '.join(names)}, got {rng!r}")
