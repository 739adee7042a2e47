"""The `jaxcons` command line: a thin layer over the public API.

Each subcommand lives in its own module exposing `register(subparsers)`, which adds a parser whose
`func` default is called with the parsed arguments and returns the exit status. User errors
(`jaxcons.InputError` and other `ValueError`s raised on bad input) are printed as one line to
stderr with exit status 2; no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# One module per subcommand, in the order `jaxcons --help` lists them.
_SUBCOMMANDS = [
    "simulate",
    "threshold",
    "lyapunov",
    "bounds",
    "classify",
    "reproduce",
    "demo",
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="jaxcons",
        description="Monte Carlo and analysis of sampled-data consensus over random networks.",
    )
    parser.add_argument("--version", action="version", version=f"jaxcons {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"jaxcons._cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"jaxcons._cli.{name}":
                continue  # subcommand not built yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("jaxcons: interrupted", file=sys.stderr)
        return 130
    except ValueError as exc:  # InputError and friends: one line, no traceback
        print(f"jaxcons {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
