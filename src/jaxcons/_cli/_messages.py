"""What the command line prints besides its results: one-line warnings and notes on stderr,
the output stream, and a spinner around long calls that have no progress hook."""

from __future__ import annotations

import contextlib
import sys
import threading
import time

#: Warnings already printed on stderr during this run (one line each, never twice).
SHOWN_WARNINGS: set[str] = set()


#: The running command's name, for the one-line messages on stderr (set by `main`).
PROG = ["jaxcons"]


def warn_once(text: str) -> None:
    """Print `warning: text` on stderr unless the same warning was already printed."""
    text = " ".join(str(text).split())
    if text not in SHOWN_WARNINGS:
        SHOWN_WARNINGS.add(text)
        print(f"{PROG[0]}: warning: {text}", file=sys.stderr)


def note(text: str) -> None:
    """A one-line note on stderr (never on stdout, which may hold JSON)."""
    print(f"{PROG[0]}: note: {text}", file=sys.stderr)


def progress_wanted(args) -> bool:
    """Progress on stderr: unless `--quiet`, and only when stderr is a terminal."""
    if getattr(args, "quiet", False):
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


@contextlib.contextmanager
def busy(label: str, enabled: bool):
    """A tqdm spinner with the elapsed time on stderr around a call that has no progress hook."""
    if not enabled:
        yield
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=None, desc=label, bar_format="{desc}: {elapsed}", file=sys.stderr, leave=False)
    stop = threading.Event()

    def tick():
        while not stop.wait(0.5):
            bar.refresh()

    t = threading.Thread(target=tick, daemon=True)
    t.start()
    t0 = time.perf_counter()
    try:
        yield
    finally:
        stop.set()
        t.join()
        bar.close()
        if time.perf_counter() - t0 > 2:
            print(f"{label}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)


def emit(text: str) -> None:
    """Print a line to stdout; a full disk or a closed pipe becomes an `OutputError`."""
    from .._errors import OutputError

    try:
        print(text)
        sys.stdout.flush()
    except OSError as exc:
        raise OutputError(f"cannot write to stdout: {exc.strerror or exc}") from None


def out_stream(args):
    """Where the human-readable text goes: stderr when the JSON goes to stdout."""
    return sys.stderr if getattr(args, "json", None) == "-" else sys.stdout
