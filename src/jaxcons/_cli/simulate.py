"""`jaxcons simulate`: Monte Carlo estimates of E[X^2(k)], E||d(k)||^2 (a thin layer over
`jaxcons.simulate`)."""

from __future__ import annotations

from .._engine.rng import GENERATORS
from .._errors import InputError
from ._inputs import (
    cap_chunk,
    check_q_node_drawable,
    model_from_args,
    schedule_from_args,
    x0_from_args,
)
from ._messages import emit, note, progress_wanted, warn_once
from ._options import (
    add_distributed_args,
    add_dtype_arg,
    add_json_arg,
    add_model_args,
    add_quiet_arg,
    add_schedule_args,
    add_x0_args,
    dtype_from_args,
    parse_count,
    parse_float,
)
from ._runtime import is_main_process, start_distributed, use_all_cpu_cores

__all__ = ["register", "run", "use_all_cpu_cores"]

#: Upper estimates of the host memory that building an output takes per table row (one row per
#: step): the JSON's rows as Python dicts plus its text (the guided estimator's columns
#: included), the CSV's text; and per kept path value (`--keep-paths`).
JSON_ROW_BYTES = 12 * 1024
CSV_ROW_BYTES = 1024
KEPT_VALUE_BYTES = 64


def check_output_memory(args, n: int, available: int | None = None) -> None:
    """Before the work: `InputError` when the `--json` / `--csv` outputs alone would need more
    memory to build than this machine has free (the run's own arrays are checked by
    `simulate`). It never changes what runs."""
    from .._engine.budget import available_bytes

    paths = getattr(args, "paths", None)
    if paths is not None and args.keep_paths > paths:  # its own range first (not the memory)
        raise InputError(
            f"--keep-paths must be an integer in [0, {paths}] (at most --paths), got "
            f"{args.keep_paths}"
        )
    rows = args.steps + 1
    need = 0
    if args.json is not None:
        need += rows * JSON_ROW_BYTES + rows * n * args.keep_paths * KEPT_VALUE_BYTES
    if args.csv is not None:
        need += rows * CSV_ROW_BYTES
    avail = available_bytes() if available is None else available
    if need and avail is not None and need > avail:
        which = " and ".join(o for o, v in (("--json", args.json), ("--csv", args.csv)) if v)
        raise InputError(
            f"{which} of {rows} rows (one per step) needs about {need / 2**30:.2f} GiB of memory "
            f"to build and this machine has {avail / 2**30:.2f} GiB free: use fewer --steps"
            + (" or --keep-paths" if args.json is not None and args.keep_paths else "")
            + ", or run without the output"
        )


#: Columns of the printed table (those the result holds), after `k`.
TABLE_COLUMNS = (
    "mean_X2",
    "se_X2",
    "mean_d2",
    "se_d2",
    "frac_below_eps",
    "frac_nonfinite",
    "exact_d2",
    "exact_X2_lo",
    "exact_X2_hi",
    "z_d2",
    "k_hat",
    "trust_d2",
)


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="Monte Carlo estimate of E[X^2(k)] and E||d(k)||^2", description=__doc__
    )
    add_model_args(p)
    add_schedule_args(p, default_tau=1.0)
    add_x0_args(p, ("fixed", "normal", "uniform"), default="fixed")
    p.add_argument("--paths", type=parse_count, default=100_000, help="number of paths (1e5)")
    p.add_argument("--steps", type=parse_count, default=50, help="number of steps (default 50)")
    p.add_argument("--seed", type=parse_count, default=0)
    add_dtype_arg(p, "float32")
    p.add_argument(
        "--estimator",
        choices=["plain", "guided", "auto"],
        default="auto",
        help="plain Monte Carlo, the guided estimator, or auto (guided where its exact recursion "
        "is feasible; the result says which ran)",
    )
    p.add_argument(
        "--exact",
        choices=["auto", "on", "off"],
        default="auto",
        help="the exact E||d(k)||^2 column: auto (skipped, with a note, when too costly), on "
        "(compute or fail), off",
    )
    p.add_argument(
        "--chunk-size", type=parse_count, default=None, help="paths per device call (capped)"
    )
    p.add_argument(
        "--kernel",
        choices=["auto", "native", "xla"],
        default="auto",
        help="how plain Monte Carlo runs: the compiled CPU kernel (native), the XLA program "
        "(xla), or auto (native where it is built and covers the run; same statistics to "
        "rounding)",
    )
    p.add_argument(
        "--rng",
        choices=["auto", *GENERATORS],
        default="auto",
        help="the random generator (default auto: xoshiro128++ for plain Monte Carlo of the "
        "iid and markov models, where it runs fastest, and guided runs that draw edge by edge, "
        "else threefry2x32-20; "
        "each gives other paths for the same seed)",
    )
    p.add_argument("--eps", type=parse_float, default=1e-6, help="threshold of frac_below_eps")
    p.add_argument(
        "--keep-paths", type=parse_count, default=0, help="trajectories to keep in the JSON"
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint file (resumes if it exists)")
    add_json_arg(p)
    p.add_argument("--csv", default=None, metavar="FILE", help="write the per-step table as CSV")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="draw E[X^2(k)] to a PNG")
    p.add_argument("--every", type=parse_count, default=None, help="table: every n-th step")
    add_quiet_arg(p)
    add_distributed_args(p)
    p.set_defaults(func=run)


def format_table(result, every: int | None = None) -> str:
    """The per-step table as printed (every `every`-th step), the estimator and the warnings."""
    steps = result.steps
    every = every or max(1, steps // 25)
    cols = result.columns()
    names = ["k"] + [c for c in TABLE_COLUMNS if c in cols]
    lines = [f"estimator: {result.estimator}"]
    lines.append("  ".join(f"{c:>14s}" for c in names))
    for k in range(steps + 1):
        if k % every and k != steps:
            continue
        vals = [f"{k:>14d}"]
        for c in names[1:]:
            if c in result.STRING_SERIES:
                vals.append(f"{str(cols[c][k]):>14s}")
            else:
                vals.append(f"{float(cols[c][k]):>14.6g}")
        lines.append("  ".join(vals))
    if result.first_untrusted_step is not None:
        lines.append(
            f"first untrusted step: {result.first_untrusted_step} (trust: checked = agrees with "
            "the exact value, diagnosed = the tail diagnostic k_hat is quiet, unreliable = "
            "neither)"
        )
    for w in result.warnings:  # which estimator ran is information, not a warning
        lines.append(f"{'note' if w.startswith('estimator:') else 'warning'}: {w}")
    return "\n".join(lines)


def run(args) -> int:
    from .._io import (
        check_outputs,
        figure_png_bytes,
        input_files,
        json_bytes,
        stdout_alias,
        write_all,
    )  # fmt: skip

    # Both must happen before JAX's backend starts (building a model already starts it).
    if not start_distributed(args):
        use_all_cpu_cores()
    main = is_main_process()
    model = model_from_args(args)
    check_q_node_drawable(args)
    schedule = schedule_from_args(args)
    dtype = dtype_from_args(args)
    x_init, x0 = x0_from_args(args, dtype)
    if x_init == "fixed" and x0 is None:
        raise InputError("--x0 is required (or --x-init normal|uniform)")
    if args.plot is not None and not args.plot.lower().endswith(".png"):
        raise InputError(f"--plot must name a .png file, got {args.plot!r}")
    if args.every is not None and args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    args.json, args.csv = stdout_alias(args.json), stdout_alias(args.csv)  # /dev/stdout: "-"
    outputs = {"--checkpoint": args.checkpoint, "--json": args.json, "--csv": args.csv}
    outputs["--plot"] = args.plot
    # before the work: writable, not a folder, no file named twice, none of them an input
    check_outputs(outputs, inputs=input_files(args), regular_only=("--checkpoint",))
    check_output_memory(args, model.graph.n)
    if args.plot is not None:
        import matplotlib  # noqa: F401 - fail now, not after the run, if it is missing

    from .._simulate import simulate

    kw = dict(
        paths=args.paths,
        steps=args.steps,
        seed=args.seed,
        estimator=args.estimator,
        exact=args.exact,
        x_init=x_init,
        chunk_size=cap_chunk(args.chunk_size, args.paths),
        dtype=dtype,
        eps=args.eps,
        keep_paths=args.keep_paths,
        progress=main and progress_wanted(args),
        checkpoint=args.checkpoint,
        kernel=args.kernel,
        rng=args.rng,
    )
    result = simulate(model, schedule, x0, **kw)
    if not main:  # only process 0 writes results
        return 0
    items = {}
    if args.plot is not None:  # rendered in memory first: a failed plot writes nothing
        from ..plotting import plot_mean_square

        items["--plot"] = (args.plot, figure_png_bytes(plot_mean_square(result, None)))
    if args.json is not None:
        items["--json"] = (args.json, json_bytes(result.to_dict()))
    if args.csv is not None:
        items["--csv"] = (args.csv, result.to_csv().encode("utf-8"))
    write_all(items)  # all or nothing for regular files
    if not args.quiet and "-" not in (args.json, args.csv):
        emit(format_table(result, args.every))
    else:
        for w in result.warnings:
            if w.startswith("estimator:"):  # which estimator ran: information, not a warning
                if not args.quiet:
                    note(w)
            else:
                warn_once(w)
    return 0
