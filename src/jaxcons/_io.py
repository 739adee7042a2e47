"""Output files: checks before the work, safe writes, and JSON without infinities.

The rules every output of the library and the command line follows:

- **Checked before the work** (`check_outputs`): the parent folder exists and is writable (a real
  probe: a temporary file is created and removed), the path is not a folder, and no file is named
  twice (`--checkpoint X --json X`).
- **Regular files are written atomically**: a temporary file in the same folder, flushed and
  synced, then `os.replace`; a failure leaves the old file (or nothing) and no temporary file.
- **Devices, pipes and symlinks are written in place** (`/dev/null`, `/dev/stdout`, a FIFO, a link
  to a file): they are opened and written, never replaced by a regular file.
- **Every OS error becomes an `OutputError`** naming the option and the path (disk full, I/O error,
  read-only folder, broken pipe): one line on the command line, exit status 2.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import signal
import stat
import sys
import tempfile
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from ._errors import OutputError

STDOUT = "-"


def jsonable(obj: Any) -> Any:
    """Convert NumPy/JAX values to plain Python; non-finite floats become "inf", "-inf", "nan"."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        arr = np.asarray(obj)
        if arr.ndim == 0:
            return jsonable(arr.item())
        return [jsonable(v) for v in arr.tolist()]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return x
    return obj


def dumps(obj: Any, indent: int | None = 2) -> str:
    return json.dumps(jsonable(obj), indent=indent, allow_nan=False)


# ----------------------------------------------------------------------------- describing errors
def _reason(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "no space left on device"
    if exc.errno == errno.EIO:
        return "input/output error"
    if exc.errno == errno.EPIPE:
        return "broken pipe (the reader went away)"
    return exc.strerror or str(exc)


def _label(what: str | None, path: str) -> str:
    return f"{what}: cannot write {path!r}" if what else f"cannot write {path!r}"


def _in_place(path: str) -> bool:
    """True for targets that must be written in place: symlinks, devices, FIFOs, sockets."""
    if os.path.islink(path):
        return True
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return False
    return not stat.S_ISREG(mode) and not stat.S_ISDIR(mode)


# ------------------------------------------------------------------------------ checks up front
def check_output_path(path: str | os.PathLike, what: str | None = None) -> str:
    """Check that `path` can be written, before any heavy work; return it as a string.

    **Arguments:**

    - `path`: the output file (`"-"` is stdout and always passes).
    - `what`: the option or argument name used in the message (e.g. `"--json"`).

    **Raises:** `OutputError` when the path is empty, is a folder, its parent folder does not
    exist or cannot be written (probed by creating and removing a temporary file), or an existing
    file or device cannot be opened for writing.
    """
    path = os.fspath(path)
    label = what or "output"
    if path == STDOUT:
        return path
    if not path or not path.strip():
        raise OutputError(f"{label}: the path must not be empty")
    if os.path.isdir(path):
        raise OutputError(f"{label}: {path!r} is a folder; give a file name")
    target = os.path.realpath(path) if os.path.islink(path) else path
    if os.path.isdir(target):
        raise OutputError(f"{label}: {path!r} points to a folder; give a file name")
    if _in_place(path) and os.path.exists(target):
        try:  # devices, pipes, link targets are written in place: they must open for writing
            if not os.access(target, os.W_OK):
                raise PermissionError(errno.EACCES, "permission denied")
        except OSError as exc:
            raise OutputError(f"{_label(label, path)}: {_reason(exc)}") from None
        return path
    folder = os.path.dirname(os.path.abspath(target)) or "."
    if not os.path.isdir(folder):
        raise OutputError(f"{label}: cannot write {path!r}: the folder {folder!r} does not exist")
    if os.path.exists(target) and not os.access(target, os.W_OK):
        raise OutputError(f"{_label(label, path)}: the file is read-only")
    try:  # a real probe: catches read-only file systems and permission bits root ignores
        fd, probe = tempfile.mkstemp(prefix=".jaxcons-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{_label(label, path)}: folder {folder!r}: {_reason(exc)}") from None
    return path


def _identity(path: str):
    """A key equal for two names of the same file: `(device, inode)` if it exists, else the path.

    `None` for devices and pipes (naming `/dev/null` twice is harmless).
    """
    try:
        st = os.stat(path)
    except OSError:
        return os.path.normcase(os.path.realpath(os.path.abspath(path)))
    if not stat.S_ISREG(st.st_mode):
        return None
    return (st.st_dev, st.st_ino)


def check_outputs(outputs: Mapping[str, str | os.PathLike | None]) -> None:
    """Check every output before the work: each one writable, no file named twice.

    **Arguments:**

    - `outputs`: option name -> path (`None` entries are skipped; `"-"` is stdout, allowed once).

    **Raises:** `OutputError` naming the option(s) at the first problem.
    """
    seen: dict[Any, str] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        path = check_output_path(path, what)
        key = STDOUT if path == STDOUT else _identity(path)
        if key is None:
            continue
        if key in seen:
            if key == STDOUT:
                raise OutputError(f"{seen[key]} and {what} cannot both write to stdout ('-')")
            raise OutputError(
                f"{seen[key]} and {what} name the same file {path!r}; give two different files"
            )
        seen[key] = what


# ------------------------------------------------------------------------------------- writing
def _write_in_place(path: str, data: bytes, what: str | None) -> None:
    try:
        with open(path, "wb") as fh:
            fh.write(data)
            fh.flush()
            try:
                os.fsync(fh.fileno())
            except OSError as exc:  # devices and pipes may not support fsync
                if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EROFS, errno.EBADF):
                    raise
    except OSError as exc:
        raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None


def _write_temp(path: str, data: bytes, what: str | None) -> str:
    """Write `data` to a temporary file next to `path`; return its name (not yet renamed)."""
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=folder)
    except OSError as exc:
        raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual permissions
    except BaseException as exc:
        _remove(tmp)
        if isinstance(exc, OSError):
            raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None
        raise
    return tmp


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _write_stdout(data: bytes, what: str | None) -> None:
    try:
        buf = getattr(sys.stdout, "buffer", None)
        buf = buf if isinstance(buf, io.IOBase) or hasattr(buf, "write") else None
        if buf is not None:
            sys.stdout.flush()
            buf.write(data)
            buf.flush()
        else:  # a text stream (e.g. captured by a test)
            sys.stdout.write(data.decode("utf-8"))
            sys.stdout.flush()
    except OSError as exc:
        raise OutputError(f"{what or 'output'}: cannot write to stdout: {_reason(exc)}") from None


def write_bytes(path: str | os.PathLike, data: bytes, what: str | None = None) -> None:
    """Write `data` to `path`: atomically for regular files, in place for devices/pipes/links.

    `"-"` writes to stdout. OS errors become `OutputError` naming `what` and the path; a failed
    write leaves no temporary file and the old content of a regular file.
    """
    write_all({what or "output": (path, data)})


@contextlib.contextmanager
def _sigint_held():
    """Hold Ctrl-C (SIGINT) back while files are written and renamed, and raise the
    `KeyboardInterrupt` as soon as they are: an interrupt between creating a temporary file and
    renaming it would otherwise leave the file behind. Only in the main thread and only where
    SIGINT has Python's default handler (a caller's own handler is left alone)."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def write_all(items: Mapping[str, tuple[str | os.PathLike, bytes]]) -> None:
    """Write several outputs as one unit: `{what: (path, data)}`.

    Every regular file is first written to a temporary file next to it; only when all of them are
    written are they renamed over their targets. A failure before the renames leaves nothing
    behind. Devices, pipes, links and stdout are written in place after the temporary files.
    A Ctrl-C while the temporary files are written, or renamed, takes effect right after that
    phase (`_sigint_held`); one while a device or pipe is written, at once.
    """
    temps: list[tuple[str, str]] = []
    in_place: list[tuple[str, str, bytes]] = []
    try:
        with _sigint_held():
            for what, (path, data) in items.items():
                path = os.fspath(path)
                if path == STDOUT or _in_place(path):
                    in_place.append((what, path, data))
                else:
                    temps.append((_write_temp(path, data, what), path))
        for what, path, data in in_place:
            if path == STDOUT:
                _write_stdout(data, what)
            else:
                _write_in_place(path, data, what)
        with _sigint_held():
            for k, (tmp, path) in enumerate(temps):
                try:
                    os.replace(tmp, path)
                except OSError as exc:
                    for t, _ in temps[k:]:
                        _remove(t)
                    temps = []
                    what = next(w for w, (p, _) in items.items() if os.fspath(p) == path)
                    raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None
            temps = []
    finally:
        for tmp, _ in temps:
            _remove(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, what: str | None = None) -> None:
    """Write `data` to `path` safely (see `write_bytes`); creates the parent folder if needed."""
    path = os.fspath(path)
    if path != STDOUT:
        folder = os.path.dirname(os.path.abspath(path))
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None
    write_bytes(path, data, what)


def atomic_write_text(path: str | os.PathLike, text: str, what: str | None = None) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), what)


def json_bytes(obj: Any) -> bytes:
    """`obj` as strict JSON (non-finite numbers as strings), UTF-8, with a final newline."""
    return (dumps(obj) + "\n").encode("utf-8")


def write_json(path: str | os.PathLike, obj: Any, what: str | None = None) -> None:
    """Write `obj` as JSON to `path` (`-` means stdout): atomic for regular files."""
    write_bytes(path, json_bytes(obj), what)


def csv_bytes(columns: Mapping[str, Any]) -> bytes:
    """A tidy CSV table (header + one row per entry) from equal-length columns.

    Floats are written with `repr` (round-trip exact); non-finite values as `inf`, `-inf`,
    `nan`; `None` as an empty cell.
    """
    import csv

    names = list(columns)
    cols = [list(np.asarray(columns[c], dtype=object).ravel()) for c in names]
    lengths = {len(c) for c in cols}
    if len(lengths) > 1:
        raise ValueError(f"csv columns must have equal lengths, got {sorted(lengths)}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for row in zip(*cols, strict=True):
        w.writerow([_cell(v) for v in row])
    return buf.getvalue().encode("utf-8")


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    return str(v)


def figure_png_bytes(fig, dpi: int = 120) -> bytes:
    """Render a matplotlib figure to PNG bytes in memory (and close it): no partial file."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return buf.getvalue()
