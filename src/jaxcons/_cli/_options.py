"""Argument parsing shared by the subcommands: strict parsers, one set of option names, progress.

Option names shared by every subcommand that has the concept:

- `--graph`, `--weights`; `--model iid|markov`, `--q`, `--q-node` (i.i.d. only), `--p` (Markov
  only), `--edge-init stationary|on|off|PROBS` (Markov only: the initial edge state);
- `--tau` / `--tau-seq`, `--variant plain|exp`;
- `--x0 VALUES|FILE` / `--x-init fixed|normal|uniform` (the initial state of the consensus
  vector; FILE: `.npy` holding a 1-D array, or `.csv` with one number per line);
- `--dtype float32|float64` (the state dtype), `--quiet`, `--json FILE|-`, `--debug`.

Parsers are strict: no empty list items, numbers in plain decimal or scientific notation only
(`1_0` is refused), counts accept `1e5` when integral, options that do not apply to the chosen
model (or are overridden by another option) are refused.
"""

from __future__ import annotations

import argparse
import math
import re

from .._errors import InputError
from .._validate import parse_number

FLOAT32_MAX = 3.4028234663852886e38


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: ...)" to an option's help unless the help already says its default or
    there is none to say (no value, a flag that is off)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text.lower() or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


class UsageError(InputError):
    """A command-line syntax error (unknown option, bad choice, bad number): one line, exit 2."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class CliParser(argparse.ArgumentParser):
    """`ArgumentParser` whose errors are exceptions (printed as one line by `main`), not exits.

    A value that starts with a negative number (`--x0 -1,2,3`, `--weights -1e-3,1`) is read as a
    value, not as an unknown option.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)

        self._negative_number_matcher = re.compile(r"^-(\d|\.\d)[\d.,eE+\-]*$")

    def error(self, message: str):  # type: ignore[override]
        if message.endswith("expected one argument"):
            opt = message.split()[1].rstrip(":")
            message += f" (for a value starting with '-', write {opt}=VALUE, e.g. {opt}=-1,2)"
        raise UsageError(self.prog, message)


def parse_floats(text: str | None, what: str) -> list[float]:
    """A comma-separated list of numbers, strictly: no empty list, no empty item.

    `"0.5, 1"` -> `[0.5, 1.0]`; `""`, `"0.5,,1"`, `"0.5,"` raise `InputError` naming `what`.
    Values are Python floats (float64); ranges are checked by the library.
    """
    if text is None or not text.strip():
        raise InputError(f"{what} must not be empty: give a number or comma-separated numbers")
    items = text.split(",")
    vals = []
    for k, item in enumerate(items):
        item = item.strip()
        if not item:
            raise InputError(
                f"{what}: item {k + 1} of {len(items)} in {text!r} is empty "
                "(comma-separated numbers, no empty items)"
            )
        try:
            vals.append(float(parse_number(item)))
        except (ValueError, OverflowError):
            raise InputError(
                f"{what} must be comma-separated numbers, got {item!r} in {text!r}"
            ) from None
    return vals


def scalar_or_list(text: str, what: str):
    vals = parse_floats(text, what)
    return vals[0] if len(vals) == 1 else vals


def parse_count(text: str) -> int:
    """An integer count: `100000`, `1e5`, `1.0e3`; refused: `1.5`, `1e400`, `nan`, `""`."""
    try:
        x = parse_number(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an integer (e.g. 1000 or 1e5), got {text!r}"
        ) from None
    if isinstance(x, int):
        return x
    if not math.isfinite(x) or not x.is_integer():
        raise argparse.ArgumentTypeError(f"expected an integer (e.g. 1000 or 1e5), got {text!r}")
    if abs(x) > 2**53:
        raise argparse.ArgumentTypeError(
            f"{text!r} is too large for scientific notation; write the integer in full"
        )
    return int(x)


def parse_float(text: str) -> float:
    """A finite float64 number (ranges are checked by the library)."""
    try:
        x = float(parse_number(text))
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def parse_positive(text: str) -> float:
    """A finite number > 0."""
    x = parse_float(text)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return x


def add_quiet_arg(p: argparse.ArgumentParser, help: str | None = None) -> None:
    p.add_argument(
        "--quiet", action="store_true", help=help or "no progress on stderr, no table on stdout"
    )


def add_debug_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show a traceback for every error, user errors included",
    )


def add_dtype_arg(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        default=default,
        help=f"state dtype of the paths (default {default}); statistics are float64 anyway",
    )


def add_json_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="write the result as JSON to FILE ('-': stdout, nothing else printed there)",
    )


def dtype_from_args(args):
    import jax.numpy as jnp

    return jnp.float64 if args.dtype == "float64" else jnp.float32


def add_graph_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--graph",
        default="paper4",
        help="paper4, cycle:N, complete:N, path:N, star:N, er:N:P:SEED, rgg:N:R:SEED, or a "
        "CSV/JSON edge list (default: paper4)",
    )
    p.add_argument("--weights", default=None, help="per-edge weights, comma-separated")


class DefaultText(str):
    """An option's default value, told apart from the same text typed by the user."""


def given(value) -> bool:
    """Whether an option with a `DefaultText` default was given on the command line."""
    return value is not None and not isinstance(value, DefaultText)


def add_model_args(p: argparse.ArgumentParser) -> None:
    add_graph_args(p)
    p.add_argument("--model", choices=["iid", "markov"], default="iid")
    p.add_argument(
        "--q",
        default=DefaultText("0.5"),
        help="i.i.d.: on-probability; Markov: recovery probability. A scalar or one per edge "
        "(comma-separated). Default 0.5",
    )
    p.add_argument("--q-node", default=None, help="i.i.d. only: one on-probability per node")
    p.add_argument("--p", default=None, help="Markov only: failure probability, scalar or per edge")
    p.add_argument(
        "--edge-init",
        default=None,
        metavar="stationary|on|off|PROBS",
        help="Markov only: initial edge state: stationary (default), on, off, or per-edge "
        "on-probabilities",
    )
    p.add_argument("--init", default=None, help=argparse.SUPPRESS)  # renamed: --edge-init


def add_schedule_args(p: argparse.ArgumentParser, default_tau: float | None = 1.0) -> None:
    p.add_argument(
        "--tau",
        type=parse_float,
        default=None,
        help="sampling interval" + (f" (default {default_tau:g})" if default_tau else ""),
    )
    p.add_argument(
        "--tau-seq", default=None, help="periodic sequence tau_0,tau_1,... (instead of --tau)"
    )
    p.add_argument(
        "--variant",
        choices=["plain", "exp"],
        default="plain",
        help="exp: Remark 1's 1 - exp(-tau) in place of tau",
    )
    p.set_defaults(default_tau=default_tau)


def add_x0_args(p: argparse.ArgumentParser, choices: tuple[str, ...], default: str) -> None:
    p.add_argument(
        "--x0",
        default=None,
        metavar="VALUES|FILE",
        help="initial state, one value per node: comma-separated, or a file (.npy: a 1-D array; "
        ".csv: one number per line); implies --x-init fixed",
    )
    p.add_argument(
        "--x-init",
        choices=list(choices),
        default=None,
        help=f"initial state: fixed (--x0) or drawn per path (normal: N(0,1), uniform: U(0,1) "
        f"entries); default {default}",
    )
    p.set_defaults(default_x_init=default)


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    """Flags of a multi-process run on JAX's distributed runtime (see the scale-out guide)."""
    g = p.add_argument_group(
        "multi-process (jax.distributed)",
        "run the same command on every process; defaults come from JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES, JAX_PROCESS_ID; only process 0 writes results and progress",
    )
    g.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="address of process 0's coordination service",
    )
    g.add_argument("--num-processes", type=parse_count, default=None)
    g.add_argument("--process-id", type=parse_count, default=None)
    g.add_argument(
        "--dist-timeout",
        type=parse_positive,
        default=None,
        metavar="SECONDS",
        help="give up joining the other processes after this long (default 60)",
    )
