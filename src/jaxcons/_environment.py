"""Checks of the environment variables JAX reads when it is imported, run before `import jax`.

JAX parses some variables at import and fails with a long traceback on a bad value (for example
`JAX_NUM_CPU_DEVICES=abc`); jaxcons checks them first and raises one `InputError` that names the
variable and what it takes. Nothing here imports JAX or changes the environment.
"""

from __future__ import annotations

import os
import sys

from ._errors import InputError


def running_command_line() -> bool:
    """Whether this process is the `jaxcons` command (its console script or `python -m
    jaxcons`): then a bad environment is reported as the command line reports errors, in one
    line with exit status 2, instead of an import traceback."""
    if os.path.basename(sys.argv[0] if sys.argv else "") == "jaxcons":
        return True
    argv = list(getattr(sys, "orig_argv", ()))
    return any(a == "-m" and b == "jaxcons" for a, b in zip(argv, argv[1:], strict=False))


def check_environment_at_import() -> None:
    """`check_environment()` at the package's import: an `InputError` for a library user; for
    the command line, its one-line message and exit status 2."""
    try:
        check_environment()
    except InputError as exc:
        if not running_command_line():
            raise
        print(f"jaxcons: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


#: JAX's boolean flags that users set in the environment; JAX reads each at import and raises
#: a traceback on a value outside `_TRUTH` (JAX's own list, case-insensitive).
_BOOL_FLAGS = (
    "JAX_ENABLE_X64",
    "JAX_DISABLE_JIT",
    "JAX_DEBUG_NANS",
    "JAX_DEBUG_INFS",
    "JAX_LOG_COMPILES",
    "JAX_ENABLE_CHECKS",
    "JAX_CHECK_TRACER_LEAKS",
    "JAX_EXPLAIN_CACHE_MISSES",
)
_TRUTH = ("y", "yes", "t", "true", "on", "1", "n", "no", "f", "false", "off", "0")


def check_environment(environ=None) -> None:
    """Raise `InputError` for a JAX variable JAX itself would refuse at import.

    - `JAX_NUM_CPU_DEVICES`: an integer >= 1 (the number of CPU devices) or -1 (JAX's own
      default), when set (an empty value too: JAX refuses it at import); JAX reads 0 and
      other negative values at its first computation and fails to start its CPU backend.
    - JAX's boolean flags (`_BOOL_FLAGS`, e.g. `JAX_ENABLE_X64`): one of JAX's truth values.
    """
    env = os.environ if environ is None else environ
    for name in _BOOL_FLAGS:
        flag = env.get(name)
        if flag is not None and flag.lower() not in _TRUTH:
            raise InputError(
                f"{name}={flag!r} in the environment is not a truth value: set it to one of "
                "1, true, yes, on (or 0, false, no, off), or unset it"
            )
    value = env.get("JAX_NUM_CPU_DEVICES")
    if value is not None and not value.strip():
        raise InputError(
            "JAX_NUM_CPU_DEVICES is set but empty in the environment: set it to the number of "
            "CPU devices JAX should make (e.g. 4), or unset it"
        )
    if value is not None and value.strip():
        try:
            count = int(value)
        except ValueError:
            raise InputError(
                f"JAX_NUM_CPU_DEVICES={value!r} in the environment is not an integer: set it to "
                "the number of CPU devices JAX should make (e.g. 4), or unset it"
            ) from None
        if count < 1 and count != -1:
            raise InputError(
                f"JAX_NUM_CPU_DEVICES={value!r} in the environment must be an integer >= 1 (or "
                "-1, JAX's default): set it to the number of CPU devices JAX should make (e.g. "
                "4), or unset it"
            )


def backend_error_message(exc: BaseException) -> str | None:
    """The one-line explanation when `exc` came from JAX failing to start its backend (for
    example `JAX_PLATFORMS=cuda` on a machine without a CUDA backend), else `None`."""
    try:
        import jax

        jax.devices()
    except Exception as again:  # noqa: BLE001 - any failure to start a backend
        platforms = os.environ.get("JAX_PLATFORMS", "").strip()
        what = f"JAX_PLATFORMS={platforms!r}" if platforms else "this machine"
        detail = str(again).strip() or type(again).__name__
        return (
            f"JAX could not start a backend for {what} ({detail}); install that platform's "
            "jaxlib plugin, or set JAX_PLATFORMS=cpu (or unset it)"
        )
    return None
