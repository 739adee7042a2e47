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
import contextlib
import math
import os
import re
import stat
import sys
import threading
import time

import numpy as np

from .._errors import InputError
from .._graph import Graph
from .._graph_families import from_spec
from .._network import IIDModel, MarkovModel
from .._schedule import Schedule
from .._validate import parse_number

FLOAT32_MAX = 3.4028234663852886e38

#: Warnings already printed on stderr during this run (one line each, never twice).
SHOWN_WARNINGS: set[str] = set()
#: The running command's name, for the one-line messages on stderr (set by `main`).
PROG = ["jaxcons"]


def warn_once(text: str) -> None:
    """Print `warning: text` on stderr unless the same warning was already printed."""
    text = " ".join(str(text).split())
    if text not in SHOWN_WARNINGS:
        SHOWN_WARNINGS.add(text)
        print(f"{PROG[0]}: warning: {text}", file=sys.stderr)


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
        import re

        self._negative_number_matcher = re.compile(r"^-(\d|\.\d)[\d.,eE+\-]*$")

    def error(self, message: str):  # type: ignore[override]
        if message.endswith("expected one argument"):
            opt = message.split()[1].rstrip(":")
            message += f" (for a value starting with '-', write {opt}=VALUE, e.g. {opt}=-1,2)"
        raise UsageError(self.prog, message)


# ------------------------------------------------------------------------------------- parsers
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


# ------------------------------------------------------------------------------ shared options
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


# ------------------------------------------------------------------------- building the inputs
def note(text: str) -> None:
    """A one-line note on stderr (never on stdout, which may hold JSON)."""
    print(f"{PROG[0]}: note: {text}", file=sys.stderr)


def graph_from_args(args) -> Graph:
    from .._errors import GraphError

    try:
        g = from_spec(args.graph)
    except GraphError as exc:
        raise GraphError(f"--graph: {exc}") from None
    msg = g.renumbered_note()
    if msg is not None:
        note(f"--graph {args.graph}: {msg}")
    args.graph_nodes = g.n  # the length --x0 must have
    if getattr(args, "weights", None) is not None:
        with option_names():
            g = g.with_weights(parse_floats(args.weights, "--weights"))
    return g


#: The library's parameter names and the options that give them.
_OPTION_OF_PARAMETER = {
    "weights": "--weights",
    "q_node": "--q-node",
    "q": "--q",
    "p": "--p",
    "init": "--edge-init",
}
_LEADING_PARAMETER = re.compile(r"^(" + "|".join(_OPTION_OF_PARAMETER) + r")\b(?=[ (:])")


@contextlib.contextmanager
def option_names():
    """Re-raise an `InputError` whose message starts with a model parameter's name (`q must lie
    in ...`) with the option's name instead (`--q must lie in ...`), same class."""
    try:
        yield
    except InputError as exc:
        text = str(exc)
        new = _LEADING_PARAMETER.sub(lambda m: _OPTION_OF_PARAMETER[m.group(1)], text, count=1)
        if new == text:
            raise
        try:
            renamed = type(exc)(new)
        except TypeError:  # an error class with other arguments: keep it as it is
            raise exc from None
        raise renamed from None


def model_from_args(args, graph: Graph | None = None):
    """The network model named by `--model`, `--q`, `--q-node`, `--p`, `--edge-init`."""
    with option_names():
        return _model_from_args(args, graph)


def _model_from_args(args, graph: Graph | None):
    if getattr(args, "init", None) is not None:
        raise InputError("--init was renamed --edge-init (the Markov initial edge state)")
    g = graph_from_args(args) if graph is None else graph
    if args.model == "iid":
        if args.p is not None:
            raise InputError("--p is only for --model markov (the i.i.d. model has no p)")
        if args.edge_init is not None:
            raise InputError(
                "--edge-init is only for --model markov (i.i.d. edges have no initial state)"
            )
        if args.q_node is not None:
            if given(args.q):
                raise InputError(
                    "--q and --q-node: give one of them (--q: per edge, --q-node: per node)"
                )
            return IIDModel(g, q_node=parse_floats(args.q_node, "--q-node"))
        return IIDModel(g, scalar_or_list(args.q, "--q"))
    if args.p is None:
        raise InputError("--model markov needs --p (failure probability in (0, 1))")
    if args.q_node is not None:
        raise InputError("--q-node is only for --model iid")
    init = "stationary" if args.edge_init is None else args.edge_init.strip()
    if init not in ("stationary", "on", "off"):
        init = scalar_or_list(args.edge_init, "--edge-init")
    return MarkovModel(g, scalar_or_list(args.p, "--p"), scalar_or_list(args.q, "--q"), init=init)


def schedule_from_args(args) -> Schedule:
    """The schedule from `--tau` or `--tau-seq` (one of them; float64 values)."""
    if args.tau_seq is not None:
        if args.tau is not None:
            raise InputError("--tau and --tau-seq: give one of them")
        return Schedule(parse_floats(args.tau_seq, "--tau-seq"), variant=args.variant)
    tau = args.tau if args.tau is not None else getattr(args, "default_tau", None)
    if tau is None:
        raise InputError("--tau is required (or --tau-seq)")
    return Schedule(tau, variant=args.variant)


def x0_from_args(args, dtype=None, n: int | None = None):
    """`(x_init, x0)` from `--x-init` and `--x0` (see `x0_values`).

    `n` (default: the node count of the graph `graph_from_args` built last for these `args`)
    is the length `--x0` must have."""
    x_init = args.x_init
    if args.x0 is not None:
        if x_init not in (None, "fixed"):
            raise InputError(f"--x0 cannot be combined with --x-init {x_init}")
        return "fixed", x0_values(args.x0, dtype, n if n is not None else _graph_nodes(args))
    x_init = x_init or args.default_x_init
    return x_init, None


#: File types `--x0 FILE` reads.
X0_FILE_TYPES = (".npy", ".csv")


def _graph_nodes(args) -> int | None:
    return getattr(args, "graph_nodes", None)


def x0_is_file(text: str) -> bool:
    """Whether `--x0 text` names a file: an existing path, a `.npy`/`.csv` name, or anything with
    a path separator (a list of numbers has none of these)."""
    t = text.strip()
    return (
        os.path.exists(t)
        or t.lower().endswith(X0_FILE_TYPES)
        or os.sep in t
        or (os.altsep is not None and os.altsep in t)
    )


def x0_values(text: str, dtype=None, n: int | None = None, what: str = "--x0"):
    """The initial state given as `--x0`: comma-separated numbers, or a `.npy` / `.csv` file.

    **Returns:** a list of floats (a comma-separated list) or a float64 `(N,)` array (a file).

    **Raises:** `InputError` naming `what` (and the file, line or entry) for: an unsupported or
    unreadable file, not a regular file, a `.npy` array that is not 1-D real numbers, a `.csv`
    line that is not one number, a non-finite value, a length other than `n` (when given), a
    value that overflows `dtype` float32.
    """
    if x0_is_file(text):
        x0 = _x0_from_file(text.strip(), what)
        label = f"{what} {text.strip()}"
    else:
        x0 = parse_floats(text, what)
        label = what
    arr = np.asarray(x0, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        k = int(bad[0])
        if label == what:
            raise InputError(f"{what} must be finite numbers, got {arr[k]} (item {k + 1})")
        raise InputError(f"{label}: values must be finite, got {arr[k]} (value {k + 1})")
    if n is not None and arr.size != n:
        raise InputError(
            f"{label} has {arr.size} values, the graph has {n} nodes (one value per node)"
        )
    if dtype is not None and str(getattr(dtype, "__name__", dtype)).endswith("float32"):
        big = np.flatnonzero(np.abs(arr) > FLOAT32_MAX)
        if big.size:
            k = int(big[0])
            raise InputError(
                f"{label} item {k + 1} = {arr[k]:g} overflows float32 "
                f"(|x| <= {FLOAT32_MAX:.4g}); use --dtype float64"
            )
    return x0


def _x0_from_file(path: str, what: str) -> np.ndarray:
    kind = os.path.splitext(path)[1].lower()
    if kind not in X0_FILE_TYPES:
        raise InputError(
            f"{what} {path}: unsupported file type {kind or '(none)'!r}; give a .npy file (a 1-D "
            "array) or a .csv file (one number per line), or comma-separated numbers"
        )
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise InputError(f"{what} {path}: not a regular file (a device or pipe is not read)")
    except OSError as exc:
        raise InputError(f"{what} {path}: cannot read the file: {exc.strerror}") from None
    if kind == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except OSError as exc:
            raise InputError(f"{what} {path}: cannot read the file: {exc.strerror}") from None
        except ValueError:  # not the .npy format, or an object array
            raise InputError(
                f"{what} {path}: not a .npy file of numbers (write it with numpy.save(path, x) "
                "for a 1-D float array x)"
            ) from None
        if not isinstance(arr, np.ndarray):
            raise InputError(f"{what} {path}: expected one array, got an archive")
        if arr.ndim != 1:
            raise InputError(
                f"{what} {path}: expected a 1-D array (one value per node), got shape "
                f"{arr.shape}"
            )
        if arr.dtype.kind not in "iuf":
            raise InputError(
                f"{what} {path}: expected real numbers, got an array of dtype {arr.dtype}"
            )
        return arr.astype(np.float64)
    try:
        with open(path, encoding="utf-8-sig") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise InputError(f"{what} {path}: cannot read the file: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"{what} {path}: not UTF-8 text (one number per line)") from None
    vals = []
    for lineno, line in enumerate(lines, start=1):
        cell = line.strip()
        if not cell or cell.startswith("#"):
            continue
        try:
            vals.append(float(parse_number(cell)))
        except (ValueError, OverflowError):
            why = "several values" if "," in cell else "not a number"
            raise InputError(
                f"{what} {path}, line {lineno}: expected one number per line, got {line!r} "
                f"({why})"
            ) from None
    if not vals:
        raise InputError(f"{what} {path}: no values found (one number per line)")
    return np.asarray(vals, dtype=np.float64)


def cap_chunk(chunk_size: int | None, paths: int | None) -> int | None:
    """`--chunk-size` capped at the number of paths (a larger chunk only pads)."""
    if chunk_size is None or paths is None:
        return chunk_size
    if isinstance(paths, int) and isinstance(chunk_size, int) and chunk_size > paths >= 1:
        return paths
    return chunk_size


# ------------------------------------------------------------------------------------ progress
def progress_wanted(args) -> bool:
    """Progress on stderr: unless `--quiet`, and only when stderr is a terminal."""
    if getattr(args, "quiet", False):
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


@contextlib.contextmanager
def busy(label: str, enabled: bool):
    """A tqdm spinner with the elapsed time on stderr around a call that has no progress hook."""
    if not enabled:
        yield
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=None, desc=label, bar_format="{desc}: {elapsed}", file=sys.stderr, leave=False)
    stop = threading.Event()

    def tick():
        while not stop.wait(0.5):
            bar.refresh()

    t = threading.Thread(target=tick, daemon=True)
    t.start()
    t0 = time.perf_counter()
    try:
        yield
    finally:
        stop.set()
        t.join()
        bar.close()
        if time.perf_counter() - t0 > 2:
            print(f"{label}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)


# ------------------------------------------------------------------------------------- output
def emit(text: str) -> None:
    """Print a line to stdout; a full disk or a closed pipe becomes an `OutputError`."""
    from .._errors import OutputError

    try:
        print(text)
        sys.stdout.flush()
    except OSError as exc:
        raise OutputError(f"cannot write to stdout: {exc.strerror or exc}") from None


def out_stream(args):
    """Where the human-readable text goes: stderr when the JSON goes to stdout."""
    return sys.stderr if getattr(args, "json", None) == "-" else sys.stdout


# --------------------------------------------------------------------------------- distributed
def start_distributed(args) -> bool:
    """Join the other processes if the flags or environment ask for it; True if distributed.

    Must run before any JAX computation. Without a distributed configuration this does nothing
    and returns False.
    """
    from .._distributed import config_from_env, initialize_distributed

    cfg = config_from_env(args.coordinator, args.num_processes, args.process_id, args.dist_timeout)
    if cfg is None or cfg.num_processes == 1:
        return False
    from .._io import native_stdout_to_stderr

    native_stdout_to_stderr()  # Gloo prints on fd 1, where --json - writes the data
    initialize_distributed(cfg)
    return True


def is_main_process() -> bool:
    import jax

    return jax.process_index() == 0


def use_all_cpu_cores() -> None:
    """Give JAX one host device per CPU core, so the simulator spreads its paths over the cores.

    An application may do this (the library never does): it must happen before JAX's backend
    starts, and it is skipped when the user set `XLA_FLAGS`/`JAX_NUM_CPU_DEVICES` themselves or
    the backend is already up.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") or os.environ.get(
        "JAX_NUM_CPU_DEVICES"
    ):
        return
    import jax

    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return
    except Exception:  # noqa: BLE001 - private API moved: be conservative
        return
    try:
        jax.config.update("jax_num_cpu_devices", max(1, os.cpu_count() or 1))
    except Exception:  # noqa: BLE001
        pass
