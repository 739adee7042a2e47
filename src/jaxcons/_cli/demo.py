"""`jaxcons demo`: the paper's Section 6.1 example (paper4, i.i.d. q = 0.5, x0 = [5, 2, 1, 1],
tau = 1 and 1.14, 50 steps): E[X^2(k)] from the guided estimator, plain Monte Carlo (10^6 paths, as
in the paper) beside it and the exact bracket, printed as a table and drawn to DIR/demo.png."""

from __future__ import annotations

import sys

from .._io import check_folder
from ._options import add_quiet_arg, parse_count


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="the paper's Section 6.1 example (table + PNG)", description=__doc__
    )
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument(
        "--paths", type=parse_count, default=1_000_000, help="plain Monte Carlo paths (default 1e6)"
    )
    p.add_argument(
        "--guided-paths",
        type=parse_count,
        default=None,
        help="guided estimator paths (default: 1e5, or --paths if fewer)",
    )
    p.add_argument("--steps", type=parse_count, default=50, help="steps K (default 50)")
    p.add_argument("--seed", type=parse_count, default=0, help="seed (default 0)")
    add_quiet_arg(p, "no progress lines on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from ._runtime import use_all_cpu_cores

    use_all_cpu_cores()  # before JAX's backend starts
    from ..reproduce import demo

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    check_folder(args.out, "--out")  # one line, before the work: a read-only file system
    d = demo(
        args.out,
        paths=args.paths,
        guided_paths=args.guided_paths
        if args.guided_paths is not None
        else min(args.paths, 100_000),
        steps=args.steps,
        seed=args.seed,
        keep=min(20, args.paths) if args.paths >= 1 else 0,
        log=None if args.quiet else log,
    )
    print(d.table())
    print(f"figure: {d.figure}")
    return 0
