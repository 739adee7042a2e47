"""`jaxcons threshold`: the mean-square threshold (or rho at a given tau), optionally its gradient.

    jaxcons threshold --graph paper4 --model iid --q 0.5
    jaxcons threshold --graph cycle:3 --model markov --p 0.6 --q 0.9 --grad --json -
    jaxcons threshold --graph paper4 --q 0.5 --tau 1.07

A thin layer over `tau_dagger`, `tau_dagger_value`, `spectral_radius` and
`spectral_radius_value`. The command enables float64 for its own run (`jax.enable_x64`).
"""

from __future__ import annotations

import argparse
import sys
import time

from ._common import add_model_args


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "threshold",
        help="mean-square threshold tau_dagger / tilde_tau_dagger (or rho at --tau)",
        description="Mean-square threshold: tau_dagger (i.i.d., Theorem 2) or tilde_tau_dagger "
        "(Markov, Theorem 3). Mean-square consensus iff tau < threshold.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_model_args(p)
    p.add_argument("--tau", type=float, default=None, help="print rho(T_tau) at this tau instead")
    p.add_argument(
        "--grad",
        action="store_true",
        help="add derivatives w.r.t. the parameters (q, p; per edge when given per edge)",
    )
    p.add_argument(
        "--method",
        choices=["auto", "geneig", "brent", "bisect"],
        default="auto",
        help="threshold method (auto: geneig for iid, brent for markov)",
    )
    p.add_argument(
        "--radius-method",
        choices=["auto", "dense", "power", "arnoldi"],
        default="auto",
        help="spectral-radius method",
    )
    p.add_argument("--tol", type=float, default=1e-10, help="relative bracket width")
    p.add_argument(
        "--max-gib",
        type=float,
        default=None,
        help="Markov memory cap in GiB (default: 80%% of available memory)",
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="PATH",
        help="write the result as JSON to PATH ('-' for stdout)",
    )
    p.set_defaults(func=run)


def _per_edge_grad(x, given_scalar: bool):
    import numpy as np

    arr = np.asarray(x, np.float64)
    return float(arr.sum()) if given_scalar else arr.tolist()


def run(args) -> int:
    import jax

    from .._errors import InputError
    from .._io import write_json
    from .._spectral import (
        spectral_radius,
        spectral_radius_value,
        tau_dagger,
        tau_dagger_value,
    )
    from ._common import model_from_args, parse_floats

    if args.tau is not None and not args.tau > 0:
        raise InputError(f"--tau must be > 0, got {args.tau}")
    max_bytes = None if args.max_gib is None else int(args.max_gib * 2**30)
    with jax.enable_x64(True):
        model = model_from_args(args)
        out = {
            "graph": args.graph,
            "n": model.graph.n,
            "num_edges": model.graph.num_edges,
            "model": model.describe(),
        }
        t0 = time.perf_counter()
        if args.tau is None:
            res = tau_dagger(
                model,
                method=args.method,
                tol=args.tol,
                radius_method=args.radius_method,
                max_bytes=max_bytes,
            )
            out.update(
                tau_dagger=res.tau,
                method=res.method,
                radius_method=res.radius_method,
                bracket=list(res.bracket),
                rho_at_bracket=list(res.rho_at_bracket),
                evaluations=res.evaluations,
                iterations=res.iterations,
                residual=res.residual,
                monotone=res.monotone,
                note=res.note,
            )
        else:
            r = spectral_radius(model, args.tau, method=args.radius_method, max_bytes=max_bytes)
            out.update(
                tau=args.tau,
                rho_at_tau=r.rho,
                method=r.method,
                iterations=r.iterations,
                residual=r.residual,
                converged=r.converged,
                mean_square_consensus=bool(r.rho < 1.0),
            )
        out["seconds"] = time.perf_counter() - t0
        if args.grad:
            t1 = time.perf_counter()
            q_scalar = len(parse_floats(args.q, "--q")) == 1 and args.q_node is None
            p_scalar = args.p is None or len(parse_floats(args.p, "--p")) == 1

            if args.tau is None:

                def f(mdl):
                    return tau_dagger_value(mdl, method=args.method)
            else:

                def f(mdl):
                    return spectral_radius_value(mdl, args.tau)

            g = jax.grad(lambda q, p: f(_with(model, q, p)), argnums=(0, 1))(
                model.q, model.p if model.kind == "markov" else model.q
            )
            grad = {"q": _per_edge_grad(g[0], q_scalar)}
            if model.kind == "markov":
                grad["p"] = _per_edge_grad(g[1], p_scalar)
            out["grad"] = grad
            out["grad_of"] = "tau_dagger" if args.tau is None else "rho_at_tau"
            out["grad_seconds"] = time.perf_counter() - t1
    _print(out, args)
    if args.json is not None:
        write_json(args.json, out)
    return 0


def _with(model, q, p):
    import equinox as eqx

    m = eqx.tree_at(lambda m: m.q, model, q)
    if model.kind == "markov":
        m = eqx.tree_at(lambda m: m.p, m, p)
    return m


def _print(out, args) -> None:
    stream = sys.stderr if args.json == "-" else sys.stdout
    name = "tilde_tau_dagger" if out["model"]["kind"] == "markov" else "tau_dagger"
    if "tau_dagger" in out:
        print(
            f"{name} = {out['tau_dagger']:.12g}  (method {out['method']}, rho by "
            f"{out['radius_method']}, {out['evaluations']} evaluation(s), "
            f"{out['seconds']:.3f} s)",
            file=stream,
        )
        lo, hi = out["bracket"]
        rlo, rhi = out["rho_at_bracket"]
        print(
            f"  bracket [{lo:.12g}, {hi:.12g}], rho = [{rlo:.12g}, {rhi:.12g}]; "
            f"mean-square consensus iff tau < {out['tau_dagger']:.12g}",
            file=stream,
        )
        if out["note"]:
            print(f"  note: {out['note']}", file=stream)
    else:
        verdict = "converges" if out["mean_square_consensus"] else "does not converge"
        print(
            f"rho(tau={out['tau']:g}) = {out['rho_at_tau']:.12g}  (method {out['method']}, "
            f"{out['iterations']} iterations, residual {out['residual']:.2g}, "
            f"{out['seconds']:.3f} s): mean square {verdict}",
            file=stream,
        )
    if "grad" in out:
        print(
            f"  d {out['grad_of']} / d params = {out['grad']}  ({out['grad_seconds']:.3f} s)",
            file=stream,
        )
