"""`jaxcons lyapunov`: the top Lyapunov exponent at one tau, on a grid (`--scan`), or tau_as."""

from __future__ import annotations

import argparse
import math

import numpy as np

from .._errors import InputError
from .._io import check_outputs, input_files, stdout_alias, write_json
from ._inputs import (
    cap_chunk,
    check_q_node_drawable,
    model_from_args,
    schedule_from_args,
    x0_values,
)
from ._messages import busy, note, out_stream, progress_wanted, warn_once
from ._options import (
    add_distributed_args,
    add_dtype_arg,
    add_json_arg,
    add_model_args,
    add_quiet_arg,
    add_schedule_args,
    dtype_from_args,
    parse_count,
)
from ._runtime import is_main_process, start_distributed, use_all_cpu_cores

#: Edge updates (paths x (burn-in + steps) x tau values x edges) above which a run says, before
#: it starts, how much work it is (a run of this size takes more than a few seconds on a CPU).
LONG_WORK = 2e9


def announce_long_work(model, kw: dict, points: int, label: str, grids: int = 1) -> None:
    """A note on stderr before a long Lyapunov run: how much work, and how to make it shorter."""
    work = float(kw["paths"]) * (kw["steps"] + kw["burn_in"]) * points * grids
    work *= max(1, model.graph.num_edges)
    if work > LONG_WORK:
        more = f" x at least {grids} grids" if grids > 1 else ""
        note(
            f"{label}: {work:.2g} edge updates (paths x (burn-in + steps) x {points} tau "
            f"value(s) x {model.graph.num_edges} edges{more}): this may take a while; fewer "
            "--paths or --steps make it shorter"
        )


def parse_grid(text: str, what: str = "--scan") -> np.ndarray:
    """`LO:HI:N` -> `N` equally spaced values from `LO` to `HI` (inclusive)."""
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
        n = parse_count(parts[2])
    except (ValueError, argparse.ArgumentTypeError):
        raise InputError(f"{what} must be LO:HI:N (e.g. 1.0:2.0:21), got {text!r}") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise InputError(f"{what}: need 0 < LO < HI < inf, got {lo:g}:{hi:g}")
    if n < 2:
        raise InputError(f"{what}: N (number of points) must be >= 2, got {n}")
    return np.linspace(lo, hi, n)


def parse_range(text: str, what: str = "--range") -> tuple[float, float]:
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"{what} must be LO:HI (e.g. 1.0:2.0), got {text!r}") from None
    if not (0 < lo < hi and math.isfinite(hi)):
        raise InputError(f"{what}: need 0 < LO < HI < inf, got {text!r}")
    return lo, hi


def add_lyapunov_args(p: argparse.ArgumentParser, x0: bool = True) -> None:
    """Options of the Lyapunov estimator shared by `lyapunov` and `classify` (which draws its
    own initial states: `x0=False` leaves `--x0` out of its help)."""
    p.add_argument(
        "--paths", type=parse_count, default=2000, help="independent paths (default 2000)"
    )
    p.add_argument(
        "--steps",
        type=parse_count,
        default=2000,
        help="steps averaged per path, after the burn-in (default 2000)",
    )
    p.add_argument(
        "--burn-in", type=parse_count, default=200, help="steps not counted (default 200)"
    )
    p.add_argument("--seed", type=parse_count, default=0, help="random seed (default 0)")
    p.add_argument(
        "--chunk-size", type=parse_count, default=None, help="paths per device call (capped)"
    )
    p.add_argument(
        "--x0",
        default=None,
        metavar="VALUES|FILE",
        help="initial state for every path, comma-separated or a file (.npy: a 1-D array; .csv: "
        "one number per line) (default: a standard-normal state per path)"
        if x0
        else argparse.SUPPRESS,
    )
    add_dtype_arg(p, "float64")
    p.add_argument("--float32", action="store_true", help=argparse.SUPPRESS)  # now --dtype
    add_json_arg(p)
    add_quiet_arg(p, help="no progress on stderr, no text on stdout")


def lyapunov_kwargs(args) -> dict:
    if args.float32:
        raise InputError("--float32 was replaced by --dtype float32")
    kw = dict(
        paths=args.paths,
        steps=args.steps,
        burn_in=args.burn_in,
        seed=args.seed,
        chunk_size=cap_chunk(args.chunk_size, args.paths),
        dtype=dtype_from_args(args),
    )
    if args.x0 is not None:
        kw["x0"] = x0_values(args.x0, kw["dtype"], getattr(args, "graph_nodes", None))
    return kw


def register(sub) -> None:
    p = sub.add_parser(
        "lyapunov",
        help="top Lyapunov exponent of the consensus error (a.s. consensus iff < 0), tau_as",
        description="Estimate lambda(tau) = lim (1/k) log ||d(k)|| from many renormalised paths "
        "(-inf on exact finite-time consensus). --scan LO:HI:N gives the curve on one set of "
        "random draws; --find-threshold the a.s. threshold tau_as with its interval.",
    )
    add_model_args(p)
    add_schedule_args(p)
    add_lyapunov_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scan", default=None, metavar="LO:HI:N", help="a grid of tau values")
    g.add_argument(
        "--find-threshold",
        action="store_true",
        help="estimate tau_as (root of lambda) with its interval",
    )
    p.add_argument(
        "--range",
        default=None,
        metavar="LO:HI",
        help="--find-threshold: search interval (default from tau_dagger)",
    )
    p.add_argument(
        "--grid", type=parse_count, default=None, help="--find-threshold: points per grid (11)"
    )
    add_distributed_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import almost_sure_verdict, lyapunov_exponent, lyapunov_scan, tau_as

    if args.range is not None and not args.find_threshold:
        raise InputError("--range is only for --find-threshold")
    if args.find_threshold or args.scan is not None:
        which = "--find-threshold" if args.find_threshold else "--scan"
        for opt in ("tau", "tau_seq"):
            if getattr(args, opt) is not None:
                raise InputError(f"--{opt.replace('_', '-')} cannot be combined with {which}")
    if args.grid is not None and not args.find_threshold:
        raise InputError("--grid is only for --find-threshold")
    args.json = stdout_alias(args.json)  # /dev/stdout is "-": nothing else printed there
    check_outputs({"--json": args.json}, inputs=input_files(args))
    if not start_distributed(args):  # before JAX's backend starts
        use_all_cpu_cores()
    main = is_main_process()
    model = model_from_args(args)
    check_q_node_drawable(args)
    kw = lyapunov_kwargs(args)
    quiet = args.quiet or args.json == "-" or not main
    show = main and progress_wanted(args)
    stream = out_stream(args)
    if args.find_threshold:
        rng = parse_range(args.range) if args.range else None
        grid = 11 if args.grid is None else args.grid
        if main and not args.quiet:
            announce_long_work(model, kw, grid, "tau_as", grids=3)
        with busy("tau_as", show):
            res = tau_as(model, tau_range=rng, grid=grid, variant=args.variant, **kw)
        out = {"model": model.describe(), **res.to_dict()}
        if not quiet and res.note:
            print(f"tau_as = inf: {res.note}", file=stream)
        elif not quiet:
            print(
                f"tau_as = {res.tau_as:.6g}   interval [{res.tau_as_lo:.6g}, {res.tau_as_hi:.6g}]"
                f" ({res.z:.3g} se)   slope d lambda/d tau = {res.slope:.4g}",
                file=stream,
            )
            if res.tau_dagger is not None:
                print(f"tau_dagger (mean square) = {res.tau_dagger:.6g}", file=stream)
            if res.jensen:
                ok = all(c["holds"] for c in res.jensen)
                print(
                    f"Jensen 2 lambda <= log rho at {len(res.jensen)} points: "
                    f"{'holds' if ok else 'VIOLATED'}",
                    file=stream,
                )
            elif res.jensen_note:
                print(f"Jensen check: {res.jensen_note}", file=stream)
            print(f"{len(res.taus)} evaluations of lambda, {res.seconds:.2f} s", file=stream)
    elif args.scan is not None:
        grid = parse_grid(args.scan)
        if main and not args.quiet:
            announce_long_work(model, kw, len(grid), "lyapunov --scan")
        res = lyapunov_scan(model, grid, variant=args.variant, progress=show, **kw)
        out = {"model": model.describe(), **res.to_dict()}
        if not quiet:
            print(f"{'tau':>10}  {'lambda':>12}  {'se':>10}  {'frac exact':>10}", file=stream)
            rows = zip(res.taus, res.lyapunov, res.se, res.frac_exact_consensus, strict=True)
            for t, lam, se, fr in rows:
                print(f"{t:10.5g}  {lam:12.6g}  {se:10.3g}  {fr:10.3g}", file=stream)
    else:
        sched = schedule_from_args(args)
        if main and not args.quiet:
            announce_long_work(model, kw, 1, "lyapunov")
        res = lyapunov_exponent(model, sched, progress=show, **kw)
        out = {"model": model.describe(), **res.to_dict()}
        if not quiet:
            lo, hi = res.ci()
            if math.isinf(res.lyapunov):
                print(
                    f"lambda = -inf: exact consensus on {res.frac_exact_consensus:.1%} of "
                    f"{res.paths} paths (median step {res.consensus_step_median:g}, all by "
                    f"step {res.consensus_step_max})",
                    file=stream,
                )
            else:
                print(
                    f"lambda = {res.lyapunov:.6g}   se = {res.se:.3g}   95% [{lo:.6g}, {hi:.6g}]",
                    file=stream,
                )
                frac = res.frac_exact_consensus
                print(
                    f"{almost_sure_verdict(res)}; exact consensus on {frac:.1%} of paths",
                    file=stream,
                )
    if main and not args.quiet:
        results = getattr(res, "results", (res,))
        for w in dict.fromkeys(w for r in results for w in getattr(r, "warnings", ())):
            warn_once(w)
    if args.json is not None and main:
        write_json(args.json, out, "--json")
    return 0
