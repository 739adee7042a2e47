"""Size presets for the reproduction: `tiny` (the test suite), `default` (`make demo`), `full`.

One preset fixes every Monte Carlo and analysis size of every experiment, so that a figure's
caption can say exactly what was run. The notebooks read the preset's name from the environment
variable `JAXCONS_NB_SIZE` (the test suite sets `tiny`).
"""

from __future__ import annotations

import dataclasses
import os

from .._errors import InputError

#: The environment variable the notebooks read their size preset from.
SIZE_ENV_VAR = "JAXCONS_NB_SIZE"


@dataclasses.dataclass(frozen=True)
class ReproductionSize:
    """Every size of the reproduction, one preset per name.

    **Attributes:**

    - `name`: `"tiny"`, `"default"` or `"full"`.
    - `s61_paths`, `s61_steps`: Section 6.1 (Figure 2) plain Monte Carlo paths and steps.
    - `s61_guided_paths`: paths of the guided importance-sampling runs of Section 6.1 (their
      relative error stays bounded at every step, so far fewer paths suffice).
    - `s61_keep`: trajectories kept for the spaghetti overlay of Figure 2.
    - `cycle_iid_ns`: the cycle sizes N of Figure 5 (i.i.d., q = 0.6).
    - `cycle_markov_ns`: the cycle sizes N of Figure 6 (Markov, p = 0.6, q = 0.9; exact analysis is
      exponential in N, so this stops early).
    - `cycle_paths`, `cycle_steps`: the N = 3 Monte Carlo runs of Figures 5 and 6 (each run
      twice: guided and plain).
    - `lyap_taus`: number of tau values of the lambda(tau) scan on `paper4`.
    - `lyap_paths`, `lyap_steps`, `lyap_burn_in`: the Lyapunov-exponent estimator's sizes.
    - `band_paths`, `band_steps`: the histogram of X(k) over paths in the band
      tau_dagger < tau < tau_as.
    - `design_steps`: optax iterations of the reliability design.
    - `seed`: the seed every Monte Carlo run derives its keys from.
    """

    name: str
    s61_paths: int
    s61_steps: int
    s61_keep: int
    s61_guided_paths: int
    cycle_iid_ns: tuple[int, ...]
    cycle_markov_ns: tuple[int, ...]
    cycle_paths: int
    cycle_steps: int
    lyap_taus: int
    lyap_paths: int
    lyap_steps: int
    lyap_burn_in: int
    band_paths: int
    band_steps: int
    design_steps: int
    seed: int = 0

    def describe(self) -> dict:
        return dataclasses.asdict(self)


SIZES: dict[str, ReproductionSize] = {
    "tiny": ReproductionSize(
        name="tiny",
        s61_paths=1_000,  # = band_paths: one tile size, so that runs of one model share programs
        s61_steps=20,
        s61_keep=4,
        s61_guided_paths=1_000,
        cycle_iid_ns=(3, 4, 6),
        cycle_markov_ns=(3, 4),
        cycle_paths=1_000,
        cycle_steps=20,
        lyap_taus=4,
        lyap_paths=64,
        lyap_steps=100,
        lyap_burn_in=10,
        band_paths=1_000,
        band_steps=20,  # = s61_steps: the band's guided run reuses Section 6.1's compilation
        design_steps=150,
    ),
    "default": ReproductionSize(
        name="default",
        s61_paths=1_000_000,
        s61_steps=50,
        s61_keep=20,
        s61_guided_paths=100_000,
        cycle_iid_ns=(3, 4, 5, 6, 8, 10, 12, 16, 20, 25, 32, 40, 50, 64, 80, 100, 128, 160, 200),
        cycle_markov_ns=(3, 4, 5, 6, 7, 8, 9, 10, 11, 12),
        cycle_paths=100_000,
        cycle_steps=50,
        lyap_taus=21,
        lyap_paths=512,
        lyap_steps=2_000,
        lyap_burn_in=100,
        band_paths=100_000,
        band_steps=200,
        design_steps=150,
    ),
    "full": ReproductionSize(
        name="full",
        s61_paths=1_000_000,
        s61_steps=50,
        s61_keep=20,
        s61_guided_paths=1_000_000,
        cycle_iid_ns=(
            3,
            4,
            5,
            6,
            8,
            10,
            12,
            16,
            20,
            25,
            32,
            40,
            50,
            64,
            80,
            100,
            128,
            160,
            200,
            256,
            320,
            400,
            500,
        ),
        cycle_markov_ns=(3, 4, 5, 6, 7, 8, 9, 10, 11, 12),
        cycle_paths=1_000_000,
        cycle_steps=50,
        lyap_taus=41,
        lyap_paths=2_048,
        lyap_steps=4_000,
        lyap_burn_in=200,
        band_paths=1_000_000,
        band_steps=200,
        design_steps=400,
    ),
}


def reproduction_size(name: str | None = None) -> ReproductionSize:
    """The size preset called `name` (`"tiny"`, `"default"`, `"full"`).

    With `name=None`, the preset named by the environment variable `JAXCONS_NB_SIZE`, or
    `"default"` when it is unset or empty. This is how the notebooks pick their size.

    **Raises:** `InputError` naming the allowed presets for any other name.

    >>> reproduction_size("tiny").s61_paths
    1000
    """
    source = "size"
    if name is None:
        name = os.environ.get(SIZE_ENV_VAR, "").strip() or "default"
        source = f"the environment variable {SIZE_ENV_VAR}"
    if isinstance(name, ReproductionSize):
        return name
    try:
        return SIZES[name]
    except (KeyError, TypeError):
        raise InputError(f"{source} must be one of {', '.join(SIZES)}, got {name!r}") from None
