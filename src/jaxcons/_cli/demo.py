"""`jaxcons demo`: the paper's Section 6.1 estimate (paper4, q = 0.5, x0 = [5, 2, 1, 1], 10^6 paths,
50 steps, tau = 1 and 1.14), printed as a table and drawn to DIR/demo.png."""

from __future__ import annotations

import os

from .._errors import InputError


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="the paper's Section 6.1 example (table + PNG)", description=__doc__
    )
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--paths", type=int, default=1_000_000)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from .simulate import use_all_cpu_cores

    use_all_cpu_cores()
    from .. import IIDModel, paper4
    from .._io import write_json
    from .._simulate import simulate
    from ..plotting import plot_mean_square

    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise InputError(f"--out must be a folder, {args.out!r} is a file")
    os.makedirs(args.out, exist_ok=True)
    model = IIDModel(paper4(), 0.5)
    results = []
    for tau in (1.0, 1.14):
        r = simulate(
            model,
            tau,
            [5.0, 2.0, 1.0, 1.0],
            paths=args.paths,
            steps=args.steps,
            seed=args.seed,
            progress=not args.quiet,
        )
        results.append(r)
        write_json(os.path.join(args.out, f"demo_tau{tau:g}.json"), r.to_dict())
    print(f"paper4, i.i.d. q = 0.5, x0 = [5, 2, 1, 1], {args.paths:,} paths (seed {args.seed})")
    print(
        f"{'k':>4s}  {'E[X^2] tau=1':>14s}  {'s.e.':>10s}  {'E[X^2] tau=1.14':>16s}  {'s.e.':>10s}"
    )
    for k in range(0, args.steps + 1, max(1, args.steps // 25)):
        a, b = results
        print(
            f"{k:>4d}  {a.mean_X2[k]:>14.6g}  {a.se_X2[k]:>10.3g}  {b.mean_X2[k]:>16.6g}  "
            f"{b.se_X2[k]:>10.3g}"
        )
    for r in results:
        for w in r.warnings:
            print(f"warning (tau={r.metadata['schedule']['tau'][0]:g}): {w}")
    png = os.path.join(args.out, "demo.png")
    plot_mean_square(results, png, title="paper4, q = 0.5: E[X(k)^2] (Section 6.1)")
    print(f"figure: {png}")
    return 0
