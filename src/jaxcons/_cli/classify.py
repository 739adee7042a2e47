"""`jaxcons classify`: which consensus/divergence regimes hold at a tau (the summary table)."""

from __future__ import annotations

from .._errors import InputError
from .._io import check_outputs, input_files, stdout_alias, write_json
from ._inputs import check_q_node_drawable, model_from_args, schedule_from_args
from ._messages import busy, out_stream, progress_wanted, warn_once
from ._options import add_model_args, add_schedule_args
from ._runtime import use_all_cpu_cores
from .lyapunov import add_lyapunov_args, announce_long_work, lyapunov_kwargs


def register(sub) -> None:
    p = sub.add_parser(
        "classify",
        help="the regime table at one tau: mean square, a.s. certified, a.s. by Lyapunov",
        description="For a model and tau: mean-square consensus/divergence (spectral radius), "
        "a.s. consensus certified (rho < 1 or Lemma 1), a.s. divergence certified (tau > "
        "tau_natural), and a.s. consensus/divergence from the Lyapunov exponent's interval.",
    )
    add_model_args(p)
    add_schedule_args(p)
    add_lyapunov_args(p, x0=False)
    p.add_argument(
        "--no-lyapunov",
        action="store_true",
        help="skip the Lyapunov estimate (certified rows only)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    import jax

    from .. import classify

    if args.x0 is not None:  # classify() draws its own initial states: no x0 to pass
        raise InputError("--x0 is not an option of classify (its paths start from random states)")
    args.json = stdout_alias(args.json)  # /dev/stdout is "-": nothing else printed there
    check_outputs({"--json": args.json}, inputs=input_files(args))
    use_all_cpu_cores()  # before JAX's backend starts
    model = model_from_args(args)
    if not args.no_lyapunov:
        check_q_node_drawable(args)
    sched = schedule_from_args(args)
    if getattr(args, "tau_seq", None) is not None and sched.period != 1:
        raise InputError(
            f"--tau-seq: classify needs a uniform sampling interval (assumption A3), got a "
            f"periodic sequence of period {sched.period}: use --tau"
        )
    kw = lyapunov_kwargs(args)
    if not args.no_lyapunov and not args.quiet:
        announce_long_work(model, kw, 1, "classify (the Lyapunov estimate)")
    with busy("classify", progress_wanted(args)), jax.enable_x64(True):
        c = classify(model, sched, lyapunov=not args.no_lyapunov, **kw)
    if args.json is not None:
        write_json(args.json, c.to_dict(), "--json")
    if args.json != "-" and not args.quiet:
        print(c.table(), file=out_stream(args))
    if not args.quiet:
        for w in c.numbers.get("warnings", ()):
            warn_once(w)
    return 0
