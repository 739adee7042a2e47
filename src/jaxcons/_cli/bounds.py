"""`jaxcons bounds`: the paper's certified almost-sure thresholds for a model."""

from __future__ import annotations

import math

from .._io import check_outputs, input_files, stdout_alias, write_json
from ._inputs import model_from_args
from ._messages import busy, out_stream, progress_wanted
from ._options import add_json_arg, add_model_args, add_quiet_arg


def register(sub) -> None:
    p = sub.add_parser(
        "bounds",
        help="the paper's certified a.s. bounds: Lemma 1, 1/max indeg, tau_sharp, tau_flat, "
        "tau_natural",
        description="Lemma 1's 1/(N-1) and the graph-aware 1/max in-degree (consensus below), "
        "Theorem 5's tau_sharp, q_*, tau_flat and tau_natural (divergence above; Theorem 7 for "
        "the Markov model on complete graphs), each with how it was computed.",
    )
    add_model_args(p)
    p.add_argument(
        "--method",
        choices=["auto", "enumerate"],
        default="auto",
        help="tau_sharp: auto (proof of inf for N >= 3) or exact enumeration (E <= 20)",
    )
    add_json_arg(p)
    add_quiet_arg(p, help="no progress on stderr, no text on stdout")
    p.set_defaults(func=run)


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    return "inf" if math.isinf(v) else f"{v:.6g}"


def run(args) -> int:
    import jax

    from .. import almost_sure_bounds

    args.json = stdout_alias(args.json)  # /dev/stdout is "-": nothing else printed there
    check_outputs({"--json": args.json}, inputs=input_files(args))
    with jax.enable_x64(True):  # the float64 API's numbers (parameters are float64 already)
        model = model_from_args(args)
        with busy("bounds", progress_wanted(args)):
            b = almost_sure_bounds(model, method=args.method)
        out = {"model": model.describe(), **b.to_dict()}
    if args.json is not None:
        write_json(args.json, out, "--json")
    if args.json != "-" and not args.quiet:
        _print(b, out_stream(args))
    return 0


def _print(b, stream) -> None:
    for name in (
        "tau_lemma1",
        "tau_indegree",
        "tau_sharp",
        "q_star",
        "tau_flat",
        "tau_natural",
    ):
        bound = getattr(b, name)
        if bound is None:
            print(f"{name:<13} n/a        {b.notes[name]}", file=stream)
            continue
        print(
            f"{name:<13} {_fmt(bound.value):<10} {bound.certifies:<17} {bound.method}",
            file=stream,
        )
        if (
            bound.reason
            and (name != "tau_sharp" or math.isinf(bound.value))
            and name != "tau_natural"
        ):
            print(f"{'':<13} {bound.reason}", file=stream)
    if b.tau_natural is not None:
        print(f"{'':<13} {b.tau_natural.reason}", file=stream)
