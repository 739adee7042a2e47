"""`jaxcons threshold`: the mean-square threshold (or rho at a given tau), optionally its gradient.

    jaxcons threshold --graph paper4 --model iid --q 0.5
    jaxcons threshold --graph cycle:3 --model markov --p 0.6 --q 0.9 --grad --json -
    jaxcons threshold --graph paper4 --q 0.5 --tau 1.07

A thin layer over `tau_dagger`, `threshold_gradient` and `spectral_radius` (all in float64).
"""

from __future__ import annotations

import sys

from ._messages import busy, progress_wanted
from ._options import (
    DefaultsHelpFormatter,
    add_json_arg,
    add_model_args,
    add_quiet_arg,
    parse_float,
    parse_positive,
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "threshold",
        help="mean-square threshold tau_dagger / tilde_tau_dagger (or rho at --tau)",
        description="Mean-square threshold: tau_dagger (i.i.d., Theorem 2) or tilde_tau_dagger "
        "(Markov, Theorem 3). Mean-square consensus iff tau < threshold.",
        formatter_class=DefaultsHelpFormatter,
    )
    add_model_args(p)
    p.add_argument(
        "--tau", type=parse_float, default=None, help="print rho(T_tau) at this tau instead"
    )
    p.add_argument(
        "--grad",
        action="store_true",
        help="add the threshold's derivatives w.r.t. q, p (summed when given as a scalar) and "
        "the edge weights",
    )
    p.add_argument(
        "--method",
        choices=["auto", "circulant", "geneig", "newton", "brent", "bisect"],
        default="auto",
        help="threshold method (auto: newton for markov, checked on small mode spaces and "
        "replaced by geneig, the quadratic eigenproblem, where its bracket fails; for iid, "
        "circulant on a circulant network such as a directed cycle, newton on large graphs of "
        "small hop radius, geneig otherwise)",
    )
    p.add_argument(
        "--radius-method",
        choices=["auto", "dense", "power", "arnoldi"],
        default="auto",
        help="spectral-radius method",
    )
    p.add_argument("--tol", type=parse_positive, default=1e-10, help="relative bracket width")
    p.add_argument(
        "--max-gib",
        type=parse_positive,
        default=None,
        help="memory cap in GiB, > 0 (default: 80%% of available memory)",
    )
    add_json_arg(p)
    add_quiet_arg(p, help="no progress (or notice of a long solve) on stderr")
    p.set_defaults(func=run)


#: `|rho - 1|` up to this is float64 rounding of the eigenvalue near 1.
ROUNDING = 1e-13
#: a solve is announced on stderr before it starts from this many numbers in the Markov
#: state (`2^|E| N^2`), or this many nodes for the i.i.d. model (`O(N^3)` work).
LONG_MARKOV_NUMBERS = 1 << 21
LONG_IID_NODES = 1000


def long_solve_notice(model, method: str) -> str:
    """A one-line notice for a solve that its size makes long, or `""`."""
    from .._spectral.threshold import whole_solve_size

    n, E = whole_solve_size(model, method)  # a network taken block by block: its source part
    if model.describe()["kind"] == "markov":
        numbers = (1 << E) * n * n
        if numbers >= LONG_MARKOV_NUMBERS:
            return (
                f"a large solve: the Markov state has 2^{E} * {n}^2 = {numbers:.3g} numbers and "
                "each of some ten eigen-solves applies the operator ten to twenty times; "
                "progress with the time left follows"
            )
        return ""
    if n < LONG_IID_NODES:
        return ""
    if method == "auto":
        from .._spectral.threshold import threshold_method_of

        method = threshold_method_of(model)  # circulant: no notice (O(N D) work)
    if method == "geneig":
        return (
            f"a large solve: {n} nodes, an O(N^3) real Schur factorisation and some twenty "
            f"O(N^3) operator applications ({n - 1}^2 numbers each); progress with the time left "
            "follows"
        )
    if method == "newton":
        return (
            f"a large solve: {n} nodes, a root find on the sparse forward operator, some hundred "
            f"applications of O(N |E| + N^2) each ({n}^2 numbers, {E} edges); progress with the "
            "time left follows"
        )
    return ""


def _grad_value(values, given_scalar: bool):
    import numpy as np

    arr = np.asarray(values, np.float64)
    return float(arr.sum()) if given_scalar else arr.tolist()


def run(args) -> int:
    import jax

    with jax.enable_x64(True):  # the analysis runs in float64 (scoped, as the library does)
        return _run(args)


def _run(args) -> int:
    from .._errors import InputError, SolverError
    from .._graph import require_spanning_tree
    from .._io import check_outputs, input_files, stdout_alias, write_json
    from .._spectral import spectral_radius, tau_dagger, threshold_gradient
    from .._spectral.progress import stderr_printer
    from ._inputs import model_from_args
    from ._options import parse_floats

    if args.tau is not None and not args.tau > 0:
        raise InputError(f"--tau must be > 0, got {args.tau:g}")
    if args.grad and args.tau is not None:
        raise InputError("--grad gives the threshold's gradient: use it without --tau")
    args.json = stdout_alias(args.json)  # /dev/stdout is "-": nothing else printed there
    check_outputs({"--json": args.json}, inputs=input_files(args))
    max_bytes = None if args.max_gib is None else int(args.max_gib * 2**30)
    model = model_from_args(args)
    out = {
        "graph": args.graph,
        "n": model.graph.n,
        "num_edges": model.graph.num_edges,
        "model": model.describe(),
    }
    show = progress_wanted(args)
    if args.tau is None:
        talk = not getattr(args, "quiet", False)
        if talk:  # refuse a solve that does not fit before announcing it
            from .._spectral.threshold import check_threshold_memory

            check_threshold_memory(model, args.method, max_bytes, "the mean-square threshold")
        notice = long_solve_notice(model, args.method) if talk else ""
        if notice:
            print(f"threshold: {notice}", file=sys.stderr, flush=True)
        res = tau_dagger(
            model,
            method=args.method,
            tol=args.tol,
            radius_method=args.radius_method,
            max_bytes=max_bytes,
            progress=stderr_printer("threshold") if talk else None,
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
            seconds=res.seconds,
        )
    else:
        require_spanning_tree(model.graph, "the mean-square verdict at --tau")
        with busy("spectral radius", show):
            r = spectral_radius(model, args.tau, method=args.radius_method, max_bytes=max_bytes)
        verdict, why = bool(r.rho < 1.0), ""
        # where rho's own rounding is larger (eigenvalues near rho nearly coincide) the side of
        # 1 it is on is no verdict either
        if abs(r.rho - 1.0) <= max(ROUNDING, r.rounding):
            # rho(T_tau) = 1 - O(tau) rounds to 1 for tiny tau (or tiny q): the side of the
            # threshold decides (mean-square consensus iff tau < tau_dagger)
            with busy("threshold", show):
                # verified (the default): an unchecked geneig root can be far off where an
                # edge is close to 0, the very case in which rho rounds to 1
                try:
                    td = tau_dagger(model, method=args.method, tol=args.tol, max_bytes=max_bytes)
                except SolverError as exc:  # the same rounding hides the threshold: undecided
                    td, unresolved = None, str(exc)
            if td is None:
                verdict, why = None, f"no threshold decides it: {unresolved}"
            elif args.tau < (lo := td.bracket[0]) and td.monotone is not False:
                verdict, why = True, f"tau < tau_dagger = {td.tau:.12g}"
            elif args.tau >= (hi := td.bracket[1]) and td.monotone is not False:
                verdict, why = False, f"tau >= tau_dagger = {td.tau:.12g}"
            else:
                verdict = None
                lo, hi = td.bracket
                why = f"tau is within the bracket [{lo:.12g}, {hi:.12g}] of tau_dagger"
            why = f"rho is within its rounding ({max(ROUNDING, r.rounding):.2g}) of 1; {why}"
        out.update(
            tau=args.tau,
            rho_at_tau=r.rho,
            rho_rounding=r.rounding,
            method=r.method,
            iterations=r.iterations,
            residual=r.residual,
            converged=r.converged,
            mean_square_consensus=verdict,
            decided_by=why or "rho",
        )
    if args.grad:
        with busy("gradient", show):
            g = threshold_gradient(model, method=args.method)
        if args.q_node is not None:  # q_e = q_node[i] for every edge e into node i: summed
            import numpy as np

            dst = np.asarray([d for _, d in model.graph.edges], dtype=np.int64)
            per_node = np.bincount(dst, weights=np.asarray(g.d_q), minlength=model.graph.n)
            grad = {"q_node": [float(v) for v in per_node]}
        else:
            grad = {"q": _grad_value(g.d_q, len(parse_floats(args.q, "--q")) == 1)}
        if g.d_p is not None:
            grad["p"] = _grad_value(g.d_p, len(parse_floats(args.p, "--p")) == 1)
        grad["weights"] = _grad_value(g.d_weights, args.weights is None)
        out["grad"] = grad
        out["grad_of"] = "tau_dagger"
    if args.json is not None:
        write_json(args.json, out, "--json")
    _print(out, args)
    return 0


def _side(rho: float) -> str:
    """`rho` with the digits it takes to tell it from 1 (`1.000000000002`, not `1`)."""
    for digits in (12, 15, 17):
        text = f"{rho:.{digits}g}"
        if float(text) != 1.0 or rho == 1.0 or rho != rho:
            return text
    return repr(rho)


def _print(out, args) -> None:
    from ._messages import out_stream

    stream = out_stream(args)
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
            f"  bracket [{lo:.12g}, {hi:.12g}], rho = [{_side(rlo)}, {_side(rhi)}]; "
            f"mean-square consensus iff tau < {out['tau_dagger']:.12g}",
            file=stream,
        )
        if out["note"]:
            print(f"  note: {out['note']}", file=stream)
    else:
        v = out["mean_square_consensus"]
        verdict = "undecided" if v is None else ("converges" if v else "does not converge")
        print(
            f"rho(tau={out['tau']:.12g}) = {_side(out['rho_at_tau'])}  (method {out['method']}, "
            f"{out['iterations']} iterations, residual {out['residual']:.2g}, rounding "
            f"{out['rho_rounding']:.2g}): "
            f"mean square {verdict}",
            file=stream,
        )
        if out["decided_by"] != "rho":
            print(f"  ({out['decided_by']})", file=stream)
    if "grad" in out:
        print(f"  d {out['grad_of']} / d params = {out['grad']}", file=stream)
