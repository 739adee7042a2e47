"""Output files: checks before the work, safe writes, and JSON without infinities.

The rules every output of the library and the command line follows:

- **Checked before the work** (`check_outputs`): the parent folder exists and is writable (a real
  probe: a temporary file is created and removed), the path is not a folder, no file is named
  twice (`--checkpoint X --json X`, also through links), and no output is one of the command's
  inputs (`--graph g.json --json g.json`, also through symbolic or hard links).
- **Regular files are written atomically**: a temporary file in the same folder, flushed and
  synced, then `os.replace`; a failure (a full disk included) leaves the old file (or nothing)
  and no temporary file. The replaced file keeps its permission bits.
- **Symbolic links are followed**: the file they point to is replaced atomically (the link stays
  a link); a dangling link creates its target.
- **Read-only files are refused**: an existing file without its owner's write permission
  (`chmod a-w`, mode 0444) is not replaced, even where the process could (root): it was made
  read-only on purpose. Make it writable or choose another name.
- **This process's stdout and stderr** (`-`, `/dev/stdout`, `/dev/stderr`, `/dev/fd/1`, ...: any
  name of the same open file, a pipe or a terminal included) are written through the stream,
  never reopened or replaced.
- **Devices and pipes** (`/dev/null`, a FIFO) are opened and written in place, never replaced
  by a regular file; outputs that must be regular files (a checkpoint, which is read back) refuse
  them (`regular_only`).
- **Every OS error becomes an `OutputError`** naming the option and the path (disk full, I/O error,
  read-only folder or file system, broken pipe): one line on the command line, exit status 2.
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

from ._errors import InputError, OutputError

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


def _target(path: str) -> str:
    """The file a write to `path` lands in: symbolic links followed (a dangling one too)."""
    return os.path.realpath(path) if os.path.islink(path) else path


#: Names of an open file of this process (`/dev/stdout` is a link to `/proc/self/fd/1`).
_FD_NAMES = ("/dev/stdout", "/dev/stderr", "/dev/fd/", "/proc/self/fd/", f"/proc/{os.getpid()}/fd/")


def std_stream(path: str) -> str | None:
    """`"stdout"` or `"stderr"` when `path` is `-` or names this process's stdout or stderr
    (`/dev/stdout`, `/dev/fd/2`, `/proc/self/fd/1`, ...: a pipe, a terminal or a redirected file
    alike), else `None`. Such a path is written through the stream: reopening it would fail for a
    pipe (`/proc/PID/fd/N` is not a folder one can create files in) and truncate a redirected
    file."""
    if path == STDOUT:
        return "stdout"
    if not path.startswith(_FD_NAMES) and path not in ("/dev/stdout", "/dev/stderr"):
        return None
    try:
        st = os.stat(path)
    except (OSError, ValueError):
        return None
    for fd, name in ((1, "stdout"), (2, "stderr")):
        try:
            other = os.fstat(fd)
        except OSError:
            continue
        if (st.st_dev, st.st_ino) == (other.st_dev, other.st_ino):
            return name
    return None


def _in_place(path: str) -> bool:
    """True for targets that must be written in place: existing devices, FIFOs, sockets (links
    followed)."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return False
    return not stat.S_ISREG(mode) and not stat.S_ISDIR(mode)


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


# ------------------------------------------------------------------------------ checks up front
def check_output_path(
    path: str | os.PathLike, what: str | None = None, *, regular_only: bool = False
) -> str:
    """Check that `path` can be written, before any heavy work; return it as a string.

    **Arguments:**

    - `path`: the output file (`"-"` is stdout and always passes, as does any other name of
      this process's stdout or stderr).
    - `what`: the option or argument name used in the message (e.g. `"--json"`).
    - `regular_only`: refuse devices, pipes and sockets (an output that is read back, e.g. a
      checkpoint: opening a FIFO would block).

    **Raises:** `OutputError` when the path is empty, is a folder, its parent folder does not
    exist or cannot be written (probed by creating and removing a temporary file), an existing
    file is read-only, or an existing device cannot be opened for writing.
    """
    path = os.fspath(path)
    label = what or "output"
    if path == STDOUT:
        return path
    if not path or not path.strip():
        raise OutputError(f"{label}: the path must not be empty")
    if os.path.isdir(path):
        raise OutputError(f"{label}: {path!r} is a folder; give a file name")
    if std_stream(path) is not None:
        if regular_only:
            raise OutputError(f"{label}: {path!r} is this process's output stream; give a file")
        return path
    target = _target(path)
    if os.path.isdir(target):
        raise OutputError(f"{label}: {path!r} points to a folder; give a file name")
    if _in_place(target):
        mode = os.stat(target).st_mode
        if regular_only:
            raise OutputError(
                f"{label}: {path!r} is {_kind(mode)}, not a regular file; give a file name"
            )
        try:  # devices and pipes are written in place: they must open for writing
            if not os.access(target, os.W_OK):
                raise PermissionError(errno.EACCES, "permission denied")
        except OSError as exc:
            raise OutputError(f"{_label(label, path)}: {_reason(exc)}") from None
        return path
    folder = os.path.dirname(os.path.abspath(target)) or "."
    if not os.path.isdir(folder):
        raise OutputError(f"{label}: cannot write {path!r}: the folder {folder!r} does not exist")
    if os.path.exists(target):
        mode = os.stat(target).st_mode
        if not mode & stat.S_IWUSR or not os.access(target, os.W_OK):
            raise OutputError(
                f"{_label(label, path)}: the file is read-only (mode {stat.S_IMODE(mode):04o}); "
                "make it writable or choose another name"
            )
    try:  # a real probe: catches read-only file systems and permission bits root ignores
        fd, probe = tempfile.mkstemp(prefix=".jaxcons-probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{_label(label, path)}: folder {folder!r}: {_reason(exc)}") from None
    return path


def check_regular_or_absent(path: str | os.PathLike, what: str) -> None:
    """Refuse a `path` that exists and is not a regular file (a FIFO, a device, a folder):
    a file that is read back (a checkpoint) would block or fail there."""
    path = os.fspath(path)
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return
    except OSError as exc:
        raise OutputError(f"{what}: cannot use {path!r}: {_reason(exc)}") from None
    if stat.S_ISDIR(mode):
        raise OutputError(f"{what}: {path!r} is a folder; give a file name")
    if not stat.S_ISREG(mode):
        raise OutputError(f"{what}: {path!r} is {_kind(mode)}, not a regular file; give a file")


def _identity(path: str):
    """A key equal for two names of the same file: `(device, inode)` if it exists (links
    followed), else the resolved path; `"stdout"`/`"stderr"` for this process's streams.

    `None` for other devices and pipes (naming `/dev/null` twice is harmless).
    """
    stream = std_stream(path)
    if stream is not None:
        return stream
    try:
        st = os.stat(path)
    except OSError:
        return os.path.normcase(os.path.realpath(os.path.abspath(path)))
    if not stat.S_ISREG(st.st_mode):
        return None
    return (st.st_dev, st.st_ino)


def check_outputs(
    outputs: Mapping[str, str | os.PathLike | None],
    inputs: Mapping[str, str | os.PathLike | None] | None = None,
    *,
    regular_only: tuple[str, ...] = (),
) -> None:
    """Check every output before the work: each one writable, no file named twice, none of
    them an input.

    **Arguments:**

    - `outputs`: option name -> path (`None` entries are skipped; `"-"` is stdout, allowed once).
    - `inputs`: option name -> path of the files the command reads (e.g. `{"--graph": ...}`);
      entries that are not existing files (a graph family such as `cycle:5`) are skipped.
    - `regular_only`: the outputs that must be regular files (see `check_output_path`).

    **Raises:** `OutputError` naming the option(s) at the first problem.
    """
    read: dict[Any, tuple[str, str]] = {}
    for what, path in (inputs or {}).items():
        if path is None:
            continue
        try:
            st = os.stat(os.fspath(path))
        except (OSError, ValueError, TypeError):
            continue
        if stat.S_ISREG(st.st_mode):
            read[(st.st_dev, st.st_ino)] = (what, os.fspath(path))
    seen: dict[Any, str] = {}
    for what, path in outputs.items():
        if path is None:
            continue
        path = check_output_path(path, what, regular_only=what in regular_only)
        key = "stdout" if path == STDOUT else _identity(path)
        if key is None:
            continue
        if key in read:
            src, src_path = read[key]
            raise OutputError(
                f"{what} {path!r} is the input {src} {src_path!r} (the same file); writing it "
                "would destroy the input: give another output file"
            )
        if key in seen:
            if key in ("stdout", "stderr"):
                raise OutputError(f"{seen[key]} and {what} cannot both write to {key}")
            raise OutputError(
                f"{seen[key]} and {what} name the same file {path!r}; give two different files"
            )
        seen[key] = what


def prepare_folder(out: str | os.PathLike, what: str = "out") -> bool:
    """Make sure the output folder `out` exists and can be written, before the work: create it
    if needed (with its parents) and probe it with a temporary file. Returns whether it was
    created (so that a failed run can remove it again).

    **Raises:** `InputError` if `out` is an existing file; `OutputError` naming `what` when the
    folder cannot be created or written (read-only file system, permissions, full disk).
    """

    out = os.fspath(out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"{what} must be a folder, but {out!r} is a file")
    created = not os.path.exists(out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what}: cannot create the folder {out!r}: {_reason(exc)}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxcons-probe-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        if created:
            try:
                os.rmdir(out)
            except OSError:
                pass
        raise OutputError(f"{what}: cannot write in the folder {out!r}: {_reason(exc)}") from None
    return created


def check_folder(out: str | os.PathLike, what: str = "out") -> None:
    """Check, without creating anything, that the folder `out` can be created or written: it is
    not a file, and its nearest existing ancestor takes a temporary file (a read-only file
    system or folder is refused here, before the work).

    **Raises:** `InputError` if `out` is a file; `OutputError` naming `what` otherwise.
    """

    given = os.fspath(out)
    out = os.path.abspath(given)
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"{what} must be a folder, but {given!r} is a file")
    base = out
    while not os.path.exists(base):
        base = os.path.dirname(base)
    if not os.path.isdir(base):
        raise OutputError(f"{what}: cannot create the folder {given!r}: {base!r} is a file")
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxcons-probe-", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        verb = "write in" if base == out else "create"
        raise OutputError(f"{what}: cannot {verb} the folder {given!r}: {_reason(exc)}") from None


def stdout_alias(path):
    """`"-"` for any name of this process's stdout (`/dev/stdout` piped or redirected), else
    `path` unchanged: the command line then treats it as `-` (nothing else printed there)."""
    if path is None or path == STDOUT:
        return path
    return STDOUT if std_stream(os.fspath(path)) == "stdout" else path


def input_files(args, options=("graph", "x0")) -> dict[str, str]:
    """`{"--graph": path, ...}`: the command-line options of `args` that may name files the
    command reads (`check_outputs` skips values that are not existing files, e.g. `paper4`)."""
    out = {}
    for name in options:
        value = getattr(args, name, None)
        if isinstance(value, (str, os.PathLike)):
            out["--" + name.replace("_", "-")] = os.fspath(value)
    return out


def native_stdout_to_stderr() -> bool:
    """From now on, send what native code writes to file descriptor 1 to stderr, and keep
    Python's `sys.stdout` on the original stdout (through a duplicate of it).

    For a command whose stdout carries data (`--json -`) while a native library prints there
    (Gloo's "Rank 0 is connected to 1 peer ranks" line at the first collective of a
    multi-process run). Returns False, changing nothing, where stdout is not a real file
    descriptor (a captured stream)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError, io.UnsupportedOperation):
        return False
    if fd != 1:
        return False
    try:
        sys.stdout.flush()
        saved = os.dup(1)
        os.dup2(2, 1)
    except OSError:
        return False
    stream = io.TextIOWrapper(
        io.BufferedWriter(io.FileIO(saved, "w", closefd=True)),
        encoding=getattr(sys.stdout, "encoding", None) or "utf-8",
        line_buffering=True,
    )
    guard = sys.stdout
    if hasattr(guard, "_stream") and getattr(guard._stream, "fileno", None):
        guard._stream = stream  # the command line's guarded stdout: keep the guard
    else:
        sys.stdout = stream
    return True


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


def _write_temp(path: str, data: bytes, what: str | None, shown: str | None = None) -> str:
    """Write `data` to a temporary file next to `path` (a resolved target, not a link); return
    its name (not yet renamed). It gets the permission bits of the file it will replace, or the
    usual ones (0666 less the umask) for a new file. Messages name `shown` (the path as given,
    e.g. a link) when given."""
    folder = os.path.dirname(os.path.abspath(path))
    try:
        mode = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    else:
        if not mode & stat.S_IWUSR:  # read-only on purpose: not replaced (see the module doc)
            raise OutputError(
                f"{_label(what, shown or path)}: the file is read-only (mode {mode:04o}); make it "
                "writable or choose another name"
            )
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=folder)
    except OSError as exc:
        raise OutputError(f"{_label(what, shown or path)}: {_reason(exc)}") from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)  # mkstemp creates 0600
    except BaseException as exc:
        _remove(tmp)
        if isinstance(exc, OSError):
            raise OutputError(f"{_label(what, shown or path)}: {_reason(exc)}") from None
        raise
    return tmp


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _write_stdout(data: bytes, what: str | None, stream_name: str = "stdout") -> None:
    """Write `data` to this process's stdout or stderr through the Python stream (so that it
    stays in order with the other text written there)."""
    stream = sys.stdout if stream_name == "stdout" else sys.stderr
    try:
        buf = getattr(stream, "buffer", None)
        buf = buf if isinstance(buf, io.IOBase) or hasattr(buf, "write") else None
        if buf is not None:
            stream.flush()
            buf.write(data)
            buf.flush()
        else:  # a text stream (e.g. captured by a test)
            stream.write(data.decode("utf-8"))
            stream.flush()
    except OSError as exc:
        raise OutputError(
            f"{what or 'output'}: cannot write to {stream_name}: {_reason(exc)}"
        ) from None


def write_bytes(path: str | os.PathLike, data: bytes, what: str | None = None) -> None:
    """Write `data` to `path`: atomically for regular files, in place for devices/pipes/links.

    `"-"` writes to stdout. OS errors become `OutputError` naming `what` and the path; a failed
    write leaves no temporary file and the old content of a regular file.
    """
    write_all({what or "output": (path, data)})


@contextlib.contextmanager
def sigint_held():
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
    phase (`sigint_held`); one while a device or pipe is written, at once. A symbolic link is
    followed: its target is written to a temporary file in the target's folder and replaced.
    """
    temps: list[tuple[str, str, str, str]] = []  # (temporary, target, what, path as given)
    in_place: list[tuple[str, str, bytes]] = []
    try:
        with sigint_held():
            for what, (path, data) in items.items():
                path = os.fspath(path)
                target = path if path == STDOUT else _target(path)
                if path == STDOUT or std_stream(path) is not None or _in_place(target):
                    in_place.append((what, path, data))
                else:  # a link's target is replaced, the link stays
                    temps.append((_write_temp(target, data, what, path), target, what, path))
        for what, path, data in in_place:
            stream = std_stream(path)
            if stream is not None:
                _write_stdout(data, what, stream)
            else:
                _write_in_place(path, data, what)
        with sigint_held():
            for k, (tmp, target, what, path) in enumerate(temps):
                try:
                    os.replace(tmp, target)
                except OSError as exc:
                    for t, *_ in temps[k:]:
                        _remove(t)
                    temps = []
                    raise OutputError(f"{_label(what, path)}: {_reason(exc)}") from None
            temps = []
    finally:
        for tmp, *_ in temps:
            _remove(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, what: str | None = None) -> None:
    """Write `data` to `path` safely (see `write_bytes`); creates the parent folder if needed."""
    path = os.fspath(path)
    if path != STDOUT:
        folder = os.path.dirname(os.path.abspath(_target(path)))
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
