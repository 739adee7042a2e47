"""`jaxcons reproduce`: the paper's figures, two beyond it, and a report table."""

from __future__ import annotations

import sys

from .._errors import InputError
from .._io import check_folder


def register(subparsers) -> None:
    from ..reproduce import SIZES
    from ._options import add_quiet_arg

    p = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's figures and write report.md",
        description=(
            "Run every experiment of the paper's numerical section (Figures 2, 5, 6) and two "
            "beyond it (the almost-sure boundary, reliability design); write one PNG per figure, "
            "report.md with the table 'quantity / paper's value / ours / how computed', "
            "report.json, and one JSON file of data per figure; print the table."
        ),
    )
    p.add_argument("--out", required=True, help="output folder (created if needed)")
    p.add_argument(
        "--size",
        choices=list(SIZES),
        default=None,
        help="tiny (seconds, the test suite), default (a few minutes on 2 cores), "
        "full (the paper's sizes)",
    )
    p.add_argument("--full", action="store_true", help="the paper's sizes (same as --size full)")
    p.add_argument(
        "--only",
        default=None,
        help="comma-separated subset of: section61, cycles_iid, cycles_markov, almost_sure, design",
    )
    add_quiet_arg(p, "no progress lines on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..reproduce import reproduce

    if args.full and args.size not in (None, "full"):
        raise InputError(f"--full conflicts with --size {args.size}: give one of them")
    size = "full" if args.full else (args.size or "default")
    only = None
    if args.only is not None:
        only = tuple(s.strip() for s in args.only.split(","))
        if not all(only):
            raise InputError(
                f"--only must be a comma-separated list of experiment names with no empty item, "
                f"got {args.only!r}"
            )

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    check_folder(args.out, "--out")  # one line, before the work: a read-only file system
    rep = reproduce(args.out, size, only=only, log=None if args.quiet else log)
    print(rep.table())
    print()
    print(f"report: {rep.report_md}")
    for f in rep.figures:
        print(f"figure: {rep.out}/{f.file}")
    return 0
