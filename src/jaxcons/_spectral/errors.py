"""The float64 check of the mean-square analysis (the error types live in `jaxcons._errors`)."""

from __future__ import annotations

from .._errors import Float64RequiredError as Float64RequiredError
from .._errors import ProblemTooLargeError as ProblemTooLargeError


def require_x64(what: str) -> None:
    """Raise `Float64RequiredError` unless JAX currently produces float64 arrays.

    Respects both the global flag and the scoped `with jax.enable_x64(True):` context.
    """
    import jax
    import numpy as np

    if jax.dtypes.canonicalize_dtype(np.float64) != np.float64:
        raise Float64RequiredError(
            f"{what} needs float64 (the thresholds are defined by rho(tau) = 1 to ~1e-12): "
            "enable it with jax.config.update('jax_enable_x64', True) at start-up, or wrap the "
            "call (and the construction of the model) in `with jax.enable_x64(True):`"
        )
