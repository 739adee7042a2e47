"""The `jaxcons` command line: a thin layer over the public API.

Each subcommand lives in its own module exposing `register(subparsers)`, which adds a parser whose
`func` default is called with the parsed arguments and returns the exit status.

Errors and exit statuses:

- user errors (`jaxcons.InputError` and its subclasses: `ModelError`, `GraphError`,
  `OutputError`, `CheckpointError`, ...; and command-line syntax errors): one line on stderr,
  exit status 2;
- `jaxcons.SolverError` (a solver did not converge): one line on stderr, exit status 1;
- an interrupt (Ctrl-C): one line, exit status 130;
- anything else is a bug: "internal error" with the traceback, exit status 1.

`--debug` (before or after the subcommand) shows the traceback for every error.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import traceback
import warnings

from ._messages import PROG, SHOWN_WARNINGS, warn_once
from ._options import CliParser, UsageError, add_debug_arg

# One module per subcommand, in the order `jaxcons --help` lists them.
_SUBCOMMANDS = [
    "simulate",
    "threshold",
    "lyapunov",
    "bounds",
    "classify",
    "reproduce",
    "demo",
    "info",
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = CliParser(
        prog="jaxcons",
        description="Monte Carlo and analysis of sampled-data consensus over random networks.",
    )
    parser.add_argument("--version", action="version", version=f"jaxcons {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        default=False,
        help="show a traceback for every error, user errors included",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CliParser)
    for name in _SUBCOMMANDS:
        mod = importlib.import_module(f"jaxcons._cli.{name}")
        mod.register(sub)
    for p in sub.choices.values():
        if not any("--debug" in a.option_strings for a in p._actions):
            add_debug_arg(p)
    return parser


def _say(prog: str, kind: str, exc: BaseException, options: set[str] | None = None) -> None:
    text = " ".join(str(exc).split()) or type(exc).__name__  # one line, whatever the message
    if options:
        text = cli_spelling(text, options)
    print(f"{prog}: {kind}: {text}", file=sys.stderr)


#: Library keywords whose command-line option is not `--` + the keyword with dashes.
_OPTION_OF_KEYWORD = {"max_bytes": "--max-gib"}
_KEYWORD_VALUE = re.compile(r"\b([a-z][a-z0-9_]*)=('[^']*'|\"[^\"]*\"|[\w.+-]+)")
_KEYWORD = re.compile(r"\b(" + "|".join(_OPTION_OF_KEYWORD) + r")\b(?!=)")  # not its value
_MAX_BYTES = re.compile(r"\bmax_bytes=(\d+)\b")
#: A library message's entry index, counted from 0: "(index 3)", "x0: index 3 = 1e+39"
_INDEX = re.compile(r"\bindex (\d+)\b")
#: A message whose subject is a parameter: "guided_paths must be an integer ...", "x0: ..."
_SUBJECT = re.compile(r"^([a-z][a-z0-9_]*)((?: \([^)]*\))? must |: )")


def cli_spelling(text: str, options: set[str]) -> str:
    """A library message in the command line's words: `kernel='xla'` becomes `--kernel xla`,
    `max_bytes` becomes `--max-gib`, and a message that starts with a parameter's name
    (`guided_paths must be ...`, `tau: ...`) starts with its option (`--guided-paths must be
    ...`, `--tau: ...`), where the running subcommand has that option (`options`: its option
    strings); an entry's index, counted from 0 in the library (`index 3`), becomes the list
    item counted from 1 (`item 4`), as the command line's own messages count; anything else
    is left as it is."""

    def keyword_value(m: re.Match) -> str:
        opt = _OPTION_OF_KEYWORD.get(m.group(1), "--" + m.group(1).replace("_", "-"))
        if opt not in options or m.group(1) in _OPTION_OF_KEYWORD:
            return m.group(0)
        return f"{opt} {m.group(2).strip(chr(39) + chr(34))}"

    def keyword(m: re.Match) -> str:
        opt = _OPTION_OF_KEYWORD[m.group(1)]
        return opt if opt in options else m.group(0)

    def subject(m: re.Match) -> str:
        opt = _OPTION_OF_KEYWORD.get(m.group(1), "--" + m.group(1).replace("_", "-"))
        return opt + m.group(2) if opt in options else m.group(0)

    if "--max-gib" in options:  # a byte cap in the option's unit
        text = _MAX_BYTES.sub(lambda m: f"--max-gib {int(m.group(1)) / 2**30:.3g}", text)
    text = _KEYWORD.sub(keyword, _KEYWORD_VALUE.sub(keyword_value, text))
    text = _INDEX.sub(lambda m: f"item {int(m.group(1)) + 1}", text)
    return _SUBJECT.sub(subject, text)


def _options(parser: argparse.ArgumentParser, command: str | None) -> set[str]:
    """The option strings of subcommand `command` (empty when unknown)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            sub = action.choices[command]
            return {o for a in sub._actions for o in a.option_strings}
    return set()


def main(argv: list[str] | None = None) -> int:
    """Run the command line with `argv` (default `sys.argv[1:]`); return the exit status.

    Python warnings raised during the run (for example "simulating without assumption (A1)")
    are printed as one line each, `jaxcons COMMAND: warning: ...`, on stderr.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        if "--debug" not in argv:  # the interpreter's and NumPy's own (an unclosed file, an
            # overflow in a discarded intermediate) are not the user's business: only the
            # library's UserWarnings are shown; --debug shows them all
            for category in (
                ResourceWarning,
                RuntimeWarning,
                DeprecationWarning,
                PendingDeprecationWarning,
                FutureWarning,
                ImportWarning,
            ):
                warnings.simplefilter("ignore", category)
        PROG[0] = "jaxcons"
        if argv and argv[0] in _SUBCOMMANDS:
            PROG[0] = f"jaxcons {argv[0]}"

        def show(message, category, filename, lineno, file=None, line=None):
            warn_once(str(message))

        warnings.showwarning = show
        SHOWN_WARNINGS.clear()
        real = sys.stdout
        sys.stdout = _GuardedStream(real)
        try:
            return _main(argv)
        finally:
            if sys.stdout.__class__ is _GuardedStream:
                sys.stdout = real


class _GuardedStream:
    """stdout whose OS errors (full disk, closed pipe) become `OutputError`: one line, exit 2."""

    def __init__(self, stream):
        self._stream = stream

    def _fail(self, exc: OSError):
        from .._errors import OutputError

        raise OutputError(f"cannot write to stdout: {exc.strerror or exc}") from None

    def write(self, text):
        try:
            return self._stream.write(text)
        except OSError as exc:
            self._fail(exc)

    def flush(self):
        try:
            return self._stream.flush()
        except OSError as exc:
            self._fail(exc)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _main(argv: list[str]) -> int:
    from .._errors import InputError, SolverError

    debug = "--debug" in argv
    parser = build_parser()
    prog = "jaxcons"
    options: set[str] = set()
    try:
        args = parser.parse_args(argv)
        debug = debug or bool(getattr(args, "debug", False))
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return 2
        prog = PROG[0] = f"jaxcons {args.command}"
        options = _options(parser, args.command)
        status = int(args.func(args) or 0)
        sys.stdout.flush()
        return status
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except UsageError as exc:
        if debug:
            traceback.print_exc()
        _say(exc.prog, "error", exc)
        return 2
    except InputError as exc:
        if debug:
            traceback.print_exc()
        _say(prog, "error", exc, options)
        if "stdout" in str(exc):
            _drop_stdout()
        return 2
    except SolverError as exc:
        if debug:
            traceback.print_exc()
        _say(prog, "solver error", exc, options)
        return 1
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0) if isinstance(exc.code, int) else 0
    except Exception as exc:  # noqa: BLE001 - a bug: show it as one
        from .._environment import backend_error_message

        backend = backend_error_message(exc)  # not a bug: JAX has no backend to run on
        if backend is not None:
            if debug:
                traceback.print_exc()
            print(f"{prog}: error: {backend}", file=sys.stderr)
            return 2
        traceback.print_exc()
        _say(prog, "internal error (a bug in jaxcons; the traceback is above)", exc)
        return 1


def _drop_stdout() -> None:
    """After a failed write to stdout (full disk, closed pipe), send what is still buffered to
    the null device, so that the interpreter's own flush at exit does not print a second error."""
    import os

    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return  # not a real file (captured): nothing is flushed at exit
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    except OSError:
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
