"""`jaxcons simulate`: Monte Carlo estimates of E[X^2(k)], E||d(k)||^2 (a thin layer over
`jaxcons.simulate`)."""

from __future__ import annotations

import sys

from .._errors import InputError
from ._common import (
    add_distributed_args,
    add_model_args,
    add_schedule_args,
    is_main_process,
    model_from_args,
    parse_floats,
    schedule_from_args,
    start_distributed,
    use_all_cpu_cores,
)


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="Monte Carlo estimate of E[X^2(k)] and E||d(k)||^2", description=__doc__
    )
    add_model_args(p)
    add_schedule_args(p)
    p.add_argument("--x0", default=None, help="initial state, comma-separated (one per node)")
    p.add_argument(
        "--x-init",
        choices=["fixed", "normal", "uniform"],
        default=None,
        help="initial state: fixed (--x0, the default) or drawn per path "
        "(normal: N(0,1), uniform: U(0,1) entries)",
    )
    p.add_argument("--paths", type=int, default=100_000, help="number of paths (default 1e5)")
    p.add_argument("--steps", type=int, default=50, help="number of steps (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--chunk-size", type=int, default=None, help="paths per device call")
    p.add_argument("--eps", type=float, default=1e-6, help="threshold of frac_below_eps")
    p.add_argument("--keep-paths", type=int, default=0, help="trajectories to keep in the JSON")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (resumes if it exists)")
    p.add_argument(
        "--json", default=None, metavar="FILE", help="write the result as JSON ('-': stdout)"
    )
    p.add_argument("--plot", default=None, metavar="FILE.png", help="draw E[X^2(k)] to a PNG")
    p.add_argument("--every", type=int, default=None, help="table: print every n-th step")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    add_distributed_args(p)
    p.set_defaults(func=run)


def extra_columns(result, model, schedule, x0) -> dict:
    """Extra per-step JSON keys computed outside the simulator.

    RESERVED for the mean-square module (issue 3): it adds `exact_d2` (the exact E||d(k)||^2 from
    the second-moment recursion) and `exact_X2_lo`, `exact_X2_hi` (the bounds
    `E||d||^2 / N <= E[X^2] <= 2 E||d||^2`). Return a dict of name -> list (length steps+1);
    the caller merges it into the JSON document and the table. Empty when the exact analysis is
    infeasible (random initial states, a Markov state too large for memory).
    """
    import jax

    from .._spectral import exact_columns

    if result.metadata.get("init") != "fixed":
        return {}
    with jax.enable_x64(True):
        cols = exact_columns(model, schedule, x0, result.steps)
    return {} if cols is None else {k: [float(v) for v in vals] for k, vals in cols.items()}


def format_table(result, extra: dict, every: int | None = None) -> str:
    steps = result.steps
    every = every or max(1, steps // 25)
    cols = ["k", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps", "frac_nonfinite"]
    cols += list(extra)
    lines = ["  ".join(f"{c:>14s}" for c in cols)]
    for k in range(steps + 1):
        if k % every and k != steps:
            continue
        vals = [f"{k:>14d}"]
        for c in cols[1:]:
            v = extra[c][k] if c in extra else getattr(result, c)[k]
            vals.append(f"{float(v):>14.6g}")
        lines.append("  ".join(vals))
    for w in result.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def run(args) -> int:
    # Both must happen before JAX's backend starts (building a model already starts it).
    if not start_distributed(args):
        use_all_cpu_cores()
    main = is_main_process()
    model = model_from_args(args)
    schedule = schedule_from_args(args)
    import jax.numpy as jnp

    from .._simulate import simulate

    init = args.x_init or "fixed"
    x0 = None
    if init == "fixed":
        if args.x0 is None:
            raise InputError("--x0 is required (or --x-init normal|uniform)")
        x0 = parse_floats(args.x0, "--x0")
    elif args.x0 is not None:
        raise InputError(f"--x0 cannot be combined with --x-init {init}")
    if args.plot is not None and not args.plot.lower().endswith(".png"):
        raise InputError(f"--plot must name a .png file, got {args.plot!r}")
    if args.every is not None and args.every < 1:
        raise InputError(f"--every must be >= 1, got {args.every}")
    to_stdout = args.json == "-"
    result = simulate(
        model,
        schedule,
        x0,
        paths=args.paths,
        steps=args.steps,
        seed=args.seed,
        chunk_size=args.chunk_size,
        dtype=jnp.float64 if args.dtype == "float64" else jnp.float32,
        eps=args.eps,
        keep_paths=args.keep_paths,
        init=init,
        progress=main and not (args.quiet or to_stdout) and sys.stderr.isatty(),
        checkpoint=args.checkpoint,
    )
    if not main:  # only process 0 writes results
        return 0
    extra = extra_columns(result, model, schedule, x0)
    if args.json is not None:
        from .._io import write_json

        doc = result.to_dict()
        doc.update(extra)
        write_json(args.json, doc)
    if args.plot is not None:
        from ..plotting import plot_mean_square

        plot_mean_square(result, args.plot)
    if not args.quiet and not to_stdout:
        print(format_table(result, extra, args.every))
    return 0
