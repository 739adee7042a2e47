"""The inputs a subcommand builds from its options: the graph, the network model, the
schedule and the initial state (values or a file), each refused in one line when wrong."""

from __future__ import annotations

import contextlib
import os
import re
import stat

import numpy as np

from .._errors import InputError
from .._graph import Graph
from .._graph_families import from_spec
from .._network import IIDModel, MarkovModel
from .._schedule import Schedule
from .._validate import check_range, parse_number
from ._messages import note
from ._options import FLOAT32_MAX, given, parse_floats, scalar_or_list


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
        if g.is_weighted:
            raise GraphError(
                f"--weights: the graph {args.graph} gives its own edge weights (not all 1): "
                "give the weights in one place, the file or --weights"
            )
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


def check_q_node_drawable(args) -> None:
    """Before a simulation: a `--q-node` value below 2^-32, named as the per-node item it is
    (the library's check sees only the per-edge probabilities it becomes)."""
    if getattr(args, "q_node", None) is None:
        return
    values = parse_floats(args.q_node, "--q-node")
    for i, v in enumerate(values):
        if 0.0 < v < 2.0**-32:
            raise InputError(
                f"--q-node: the probability {v:g} (item {i + 1}) is below 2^-32: the "
                "simulation draws edges with 32-bit thresholds and would never turn the edges "
                "into that node on; use a probability of at least 2^-32 (about 2.33e-10)"
            )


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
        taus = parse_floats(args.tau_seq, "--tau-seq")
        check_range("--tau-seq", taus, lo=0.0)  # named here: the schedule would say "tau"
        return Schedule(taus, variant=args.variant)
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
                f"{what} {path}: expected a 1-D array (one value per node), got shape {arr.shape}"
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
                f"{what} {path}, line {lineno}: expected one number per line, got {line!r} ({why})"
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
