"""Sampling intervals: a uniform `tau`, a periodic sequence `tau_k`, and Remark 1's variant."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._errors import ModelError
from ._validate import as_float_array, check_range, concrete

_VARIANTS = ("plain", "exp")


class Schedule(eqx.Module):
    """The sampling intervals `tau_k`, repeated periodically, and how they enter `W(k)`.

    `W(k) = I - s_k L(k)` with `s_k = tau_k` (`variant="plain"`) or `s_k = 1 - exp(-tau_k)`
    (`variant="exp"`, Remark 1 of the paper: continuous self-access). `tau_k = taus[k % K]`.

    **Arguments:**

    - `tau`: a scalar (uniform sampling) or a sequence of shape `(K,)`, each `> 0` and finite.
    - `variant`: `"plain"` or `"exp"`.

    >>> Schedule([0.5, 1.2]).step_sizes(4).tolist()
    [0.5, 1.2, 0.5, 1.2]
    """

    taus: Float[Array, " K"]
    variant: str = eqx.field(static=True)

    def __init__(self, tau, variant: str = "plain"):
        if variant not in _VARIANTS:
            raise ModelError(f"variant must be one of {', '.join(_VARIANTS)}, got {variant!r}")
        arr = as_float_array(tau)
        if arr.ndim == 0:
            arr = arr[None]
        if arr.ndim != 1 or arr.shape[0] == 0:
            raise ModelError(
                f"tau must be a positive scalar or a non-empty 1-D sequence, got shape {arr.shape}"
            )
        check_range("tau (sampling interval)", arr, lo=0.0, error=ModelError)
        self.taus = arr
        self.variant = variant

    @classmethod
    def uniform(cls, tau, variant: str = "plain") -> Schedule:
        return cls(tau, variant)

    @classmethod
    def periodic(cls, taus, variant: str = "plain") -> Schedule:
        return cls(taus, variant)

    @property
    def period(self) -> int:
        return int(self.taus.shape[0])

    @property
    def is_uniform(self) -> bool:
        return self.period == 1

    def effective(self) -> Float[Array, " K"]:
        """Shape `(K,)`: the step sizes `s_k` that multiply `L(k)` over one period."""
        if self.variant == "exp":
            # on the host in float64 where tau is concrete: `jnp` would round the step sizes
            # to float32 when x64 is off, and every exact moment built on them with it
            if isinstance(self.taus, np.ndarray):
                return -np.expm1(-self.taus)
            return -jnp.expm1(-self.taus)
        return self.taus

    def step_sizes(self, steps: int) -> Float[Array, " steps"]:
        """Shape `(steps,)`: `s_0, ..., s_{steps-1}`."""
        eff = self.effective()
        # the index on the host: one gather, instead of device programs for the index too
        return eff[np.arange(steps) % self.period]

    def as_plain(self) -> Schedule:
        """The plain schedule with the same step sizes (maps the `exp` variant to its `tau`)."""
        return Schedule(self.effective(), "plain")

    def describe(self) -> dict:
        c = concrete(self.taus)
        return {
            "tau": None if c is None else np.asarray(c, np.float64).tolist(),
            "variant": self.variant,
        }


def as_schedule(tau) -> Schedule:
    """Coerce a `Schedule` or a scalar / sequence of sampling intervals."""
    if isinstance(tau, Schedule):
        return tau
    return Schedule(tau)
