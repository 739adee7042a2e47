"""Small helpers for checking user input before any heavy work.

Checks run only on concrete values: inside ``jit``/``grad``/``vmap`` the parameters are tracers and
the checks are skipped (the values were checked when the concrete model was built, or the user is
differentiating and owns the range).
"""

from __future__ import annotations

import re

import numpy as np
from jax import core as _core

from ._errors import InputError

_NUMBER = re.compile(
    r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf|infinity|nan)", re.ASCII | re.IGNORECASE
)
_INTEGER = re.compile(r"[+-]?\d+", re.ASCII)


#: The smallest normal float64 (2^-1022): below it a number keeps fewer significant bits.
SMALLEST_NORMAL = float(np.finfo(np.float64).tiny)
#: The smallest nonzero probability (q, p, q_node) a model takes. The analysis forms products of
#: the probabilities with the operator's entries (and the Lyapunov solve their reciprocals), and
#: within a few decades of `SMALLEST_NORMAL` those products lose their significant digits (the
#: threshold then comes out wrong by orders of magnitude, with no error).
MIN_PROBABILITY = 1e-300
_FLOOR_REASONS = {
    SMALLEST_NORMAL: " (the smallest normal float64: below it a value keeps fewer significant "
    "bits)",
    MIN_PROBABILITY: " (the smallest probability the analysis resolves: its products with the "
    "operator's entries would leave the normal float64 range)",
}


def parse_number(text: str) -> int | float:
    """A number written in plain decimal or scientific notation, strictly: `int` for an integer
    literal (`"12"`), else `float` (`"0.5"`, `"1e-3"`, `"inf"`, `"nan"`; ranges are the caller's).

    Stricter than `float()`: Python's digit separators (`"1_0"`, which `float` reads as 10) and
    non-ASCII digits are refused. Surrounding whitespace is ignored.

    **Raises:** `ValueError` for anything else.
    """
    s = str(text).strip()
    if not _NUMBER.fullmatch(s):
        raise ValueError(f"not a number: {text!r}")
    return int(s) if _INTEGER.fullmatch(s) else float(s)


def concrete(x) -> np.ndarray | None:
    """``x`` as a NumPy array, or ``None`` when ``x`` is (or contains) a JAX tracer."""
    if isinstance(x, _core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # a tracer hidden inside a container
        return None


def as_float_array(value, name: str | None = None):
    """`value` as a host float64 NumPy array when concrete; a traced value is returned as is.

    The precision policy for parameters: validated and stored in float64 on the host, cast to the
    state dtype only inside the kernels. Integers and booleans become float64; a float32 input is
    widened (its value is kept exactly). Raises `InputError` (naming `name` when given) on values
    that are not real numbers, strings included.
    """
    if isinstance(value, (str, bytes)):
        raise InputError(
            f"{name or 'value'} must be numbers (a scalar, list or array), got the string {value!r}"
        )
    if isinstance(value, _core.Tracer):
        return value
    if isinstance(value, (bool, np.bool_)):
        return np.asarray(float(value), dtype=np.float64)
    try:
        arr = np.asarray(value)
    except Exception:  # a tracer hidden inside a container, or ragged input
        arr = None
    if arr is None or arr.dtype == object:
        c = concrete(value)
        if c is None:
            import jax.numpy as jnp

            return jnp.asarray(value)
        arr = c
    if np.iscomplexobj(arr) or not (
        np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.bool_)
    ):
        raise InputError(
            f"{name or 'value'} must be real numbers, got {value!r} (dtype {arr.dtype})"
        )
    return arr.astype(np.float64)


def check_range(
    name: str,
    value,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = True,
    hi_open: bool = False,
    floor: float | None = None,
    error: type[InputError] = InputError,
) -> None:
    """Raise ``error`` unless every entry of ``value`` is finite and in the interval.

    The interval is ``(lo, hi]`` by default; ``lo_open``/``hi_open`` choose the brackets.
    ``floor`` also refuses nonzero entries of smaller magnitude (`SMALLEST_NORMAL`: a subnormal
    number keeps fewer significant bits than float64 rounding promises; `MIN_PROBABILITY`).
    Tracers are not checked.
    """
    arr = concrete(value)
    if arr is None:
        return
    if arr.size == 0:
        return
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise error(f"{name} must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    left = "(" if lo_open else "["
    right = ")" if (hi_open or hi is None) else "]"
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    interval = f"{left}{lo_s}, {hi_s}{right}"
    bad = ~np.isfinite(arr)
    if lo is not None:
        bad |= (arr <= lo) if lo_open else (arr < lo)
    if hi is not None:
        bad |= (arr >= hi) if hi_open else (arr > hi)
    if bad.any():
        idx = np.flatnonzero(bad.ravel())[0]
        where = f" (index {idx})" if arr.size > 1 else ""
        raise error(f"{name} must lie in {interval}, got {float(arr.ravel()[idx]):g}{where}")
    if floor is not None:
        sub = (arr != 0) & (np.abs(arr) < floor)
        if sub.any():
            idx = np.flatnonzero(sub.ravel())[0]
            where = f" (index {idx})" if arr.size > 1 else ""
            why = _FLOOR_REASONS.get(floor, "")
            raise error(
                f"{name} must lie in {interval} and be at least {floor:.6g}{why}, got "
                f"{float(arr.ravel()[idx]):g}{where}"
            )


def check_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """`value` as an int, or `InputError` naming `name` and the range `[lo, hi]` (`>= lo`)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer >= {lo}, got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise InputError(f"{name} must be an integer {rng}, got {value}")
    return value


def check_float_dtype(dtype):
    """`dtype` as a `jnp.dtype`: float32 or float64, else `InputError` naming the choices."""
    import jax.numpy as jnp

    try:
        dt = jnp.dtype(dtype)
    except TypeError:
        raise InputError(f"dtype must be float32 or float64, got {dtype!r}") from None
    if dt not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise InputError(f"dtype must be float32 or float64, got {dt.name}")
    return dt


def check_vector(name: str, value, n: int, *, error: type[InputError] = InputError):
    """`value` as a host float64 vector of shape `(n,)`, finite; tracers pass through.

    **Raises:** `error` naming `name` for a string (e.g. `"5,2,1,1"`: pass a list), non-numbers,
    a wrong shape or a non-finite entry.
    """
    try:
        arr = as_float_array(value, name)
    except InputError as exc:
        raise error(str(exc)) from None
    if isinstance(arr, _core.Tracer) or concrete(arr) is None:
        return arr
    if arr.shape != (n,):
        raise error(f"{name} must have shape ({n},) (one value per node), got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise error(f"{name} must be finite, got {arr[bad[0]]} (index {int(bad[0])})")
    return arr
