"""Hostile but realistic inputs and outputs: overflowing inputs, symlinked, read-only, shared or
non-regular output files, read-only folders, warnings that are not the user's business.

Each case stands for a class: the test names the class, the parametrisation the cases.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import subprocess
import sys
import threading

import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _io
from jaxcons._cli import main
from jaxcons._overflow import check_state_fits, dtype_max

LYA = ["--paths", "64", "--steps", "32", "--burn-in", "100"]


def one_line_error(capsys, argv, status=2):
    rc = main(argv)
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert rc == status, (rc, captured.err)
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in captured.err, lines
    return lines[0]


# ---------------------------------------------------- inputs that overflow the state dtype
@pytest.mark.parametrize(
    "argv,what",
    [
        # lyapunov: one step at tau = 1e30 grows ||d|| by ~1e30, whose square overflows float32
        (["lyapunov", "--dtype", "float32", "--tau", "1e30", *LYA], "tau"),
        (["lyapunov", "--dtype", "float32", "--x0", "1e39,0,0,0", *LYA], "x0"),
        (["lyapunov", "--dtype", "float32", "--weights", "1e39,1,1,1", *LYA], "weights"),
        (["classify", "--dtype", "float32", "--tau", "1e30", *LYA], "tau"),
        (["simulate", "--dtype", "float32", "--tau", "1e308", "--x0", "5,2,1,1"], "tau"),
        (["simulate", "--dtype", "float32", "--weights", "1e39,1,1,1", "--x0", "5,2,1,1"],
         "weights"),
        # a float64 x0 whose square / fourth power (in the statistics) overflows float64
        (["simulate", "--dtype", "float64", "--x0", "1e200,0,0,0"], "x0"),
        (["simulate", "--dtype", "float64", "--x0", "1e100,0,0,0"], "x0"),
        # a float64 run whose first step's growth (tau times the weighted in-degree) overflows
        # the statistics: the weights are named beside tau
        (["simulate", "--dtype", "float64", "--weights", "1e300,1,1,1", "--x0", "5,2,1,1"],
         "tau and weights"),
        # the bounds form L'JL: weights whose squares overflow float64
        (["bounds", "--weights", "1e200,1,1,1"], "weights"),
    ],
)  # fmt: skip
def test_inputs_that_overflow_the_state_dtype_are_refused_on_every_subcommand(capsys, argv, what):
    line = one_line_error(capsys, [*argv, "--quiet"])
    assert "overflows" in line and what in line


def test_the_overflow_check_against_numpy():
    # accepted: NumPy forms x0 and ||J x0||^2 in the dtype without overflow; refused: NumPy
    # overflows, or N max|x|^2 (the check's bound, within a factor N of ||J x||^2) does
    for dt in (np.float32, np.float64):
        top = dtype_max(dt)
        assert top == float(np.finfo(dt).max)
        for x in (1.0, 1e18, 1e19, 1e38, 1e39, 1e150, 1e154, 1e155, 1e300):
            x0 = np.array([x, 0.0, 0.0, 0.0])
            with np.errstate(over="ignore", invalid="ignore"):
                xs = x0.astype(dt)
                d = xs - xs.mean()
                fits = bool(np.isfinite(xs).all() and np.isfinite(np.sum(d * d)))
            try:
                check_state_fits(dt, x0=x0, squares="state")
                accepted = True
            except jc.InputError:
                accepted = False
            bound_over = 2 * math.log(x) + math.log(4) > math.log(top)
            assert accepted == (not bound_over), (dt, x)
            assert fits or not accepted, (dt, x)
    # an accepted run gives finite numbers at k = 0 (the probe's "mean_X2 nan" row is refused)
    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5), 1.0, [1e60, 0, 0, 0], paths=16, steps=2,
        progress=False, dtype=np.float64, estimator="plain",
    )  # fmt: skip
    assert np.isfinite(r.mean_X2[0]) and r.mean_X2[0] == pytest.approx(1e120)


# ------------------------------------------------------------------------------ output files
@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


BOUNDS = ["bounds", "--graph", "complete:2", "--quiet"]


def no_temporaries(*folders):
    for f in folders:
        left = [p.name for p in f.iterdir() if p.name.startswith((".tmp-", ".jaxcons-probe-"))]
        assert not left, left


def test_a_symlink_is_followed_and_its_target_replaced_atomically(folder, capsys):
    # the link lives in one folder, its target in another: the temporary file goes next to the
    # target (os.replace cannot cross file systems), the link stays a link
    (folder / "a").mkdir()
    (folder / "b").mkdir()
    (folder / "b" / "real.json").write_text("OLD")
    os.symlink("../b/real.json", folder / "a" / "link.json")
    assert main([*BOUNDS, "--json", "a/link.json"]) == 0
    assert os.path.islink(folder / "a" / "link.json")
    assert json.loads((folder / "b" / "real.json").read_text())["tau_sharp"] == 2.0
    no_temporaries(folder / "a", folder / "b")
    # a dangling link creates its target
    os.symlink("../b/new.json", folder / "a" / "dangling.json")
    assert main([*BOUNDS, "--json", "a/dangling.json"]) == 0
    assert json.loads((folder / "b" / "new.json").read_text())["tau_sharp"] == 2.0


@pytest.mark.parametrize("failing", ["write", "fsync", "replace"])
def test_a_failed_write_through_a_symlink_keeps_the_old_content(folder, capsys, monkeypatch,
                                                                 failing):  # fmt: skip
    # a full disk (ENOSPC) at any stage: one line, exit 2, the target's old bytes intact, no
    # temporary file, the link still a link
    (folder / "real.json").write_text("OLD CONTENT")
    os.symlink("real.json", folder / "link.json")

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    if failing == "write":
        real_fdopen = os.fdopen

        class Full:
            def __init__(self, fh):
                self.fh = fh

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.fh.close()

            def write(self, data):
                self.fh.write(data[: len(data) // 2])
                raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(_io.os, "fdopen", lambda fd, mode: Full(real_fdopen(fd, mode)))
    elif failing == "fsync":
        monkeypatch.setattr(_io.os, "fsync", full)
    else:
        monkeypatch.setattr(_io.os, "replace", full)
    line = one_line_error(capsys, [*BOUNDS, "--json", "link.json"])
    assert line.endswith("no space left on device") and "link.json" in line
    assert (folder / "real.json").read_text() == "OLD CONTENT"
    assert os.path.islink(folder / "link.json")
    no_temporaries(folder)


def test_read_only_targets_are_refused_and_modes_kept(folder, capsys):
    # decided: an existing file without its owner's write bit is not replaced (it was made
    # read-only on purpose), even by root; a writable file keeps its mode when replaced
    ro = folder / "ro.json"
    ro.write_text("KEEP")
    ro.chmod(0o444)
    line = one_line_error(capsys, [*BOUNDS, "--json", "ro.json"])
    assert "read-only (mode 0444)" in line
    assert ro.read_text() == "KEEP" and stat.S_IMODE(ro.stat().st_mode) == 0o444
    os.symlink("ro.json", folder / "ro-link.json")  # through a link as well
    assert "read-only" in one_line_error(capsys, [*BOUNDS, "--json", "ro-link.json"])
    with pytest.raises(jc.OutputError, match="read-only"):  # the library's writes as well
        _io.write_json(ro, {"a": 1})
    assert ro.read_text() == "KEEP"
    rw = folder / "rw.json"
    rw.write_text("x")
    rw.chmod(0o640)
    assert main([*BOUNDS, "--json", "rw.json"]) == 0
    assert stat.S_IMODE(rw.stat().st_mode) == 0o640 and json.loads(rw.read_text())
    no_temporaries(folder)


GRAPH = '{"n": 2, "edges": [[0, 1], [1, 0]]}'


@pytest.mark.parametrize("how", ["same name", "symlink", "hard link", "relative path"])
@pytest.mark.parametrize(
    "command",
    [
        ["bounds", "--quiet"],
        ["threshold"],
        ["lyapunov", *LYA, "--quiet"],
        ["classify", "--no-lyapunov"],
        ["simulate", "--x0", "1,2", "--steps", "2", "--paths", "8", "--quiet"],
    ],
    ids=lambda c: c[0],
)
def test_an_output_that_is_an_input_is_refused(folder, capsys, how, command):
    (folder / "sub").mkdir()
    g = folder / "g.json"
    g.write_text(GRAPH)
    out = {"same name": "g.json", "relative path": "sub/../g.json"}.get(how, "alias.json")
    if how == "symlink":
        os.symlink("g.json", folder / out)
    elif how == "hard link":
        os.link(g, folder / out)
    line = one_line_error(capsys, [*command, "--graph", "g.json", "--json", out])
    assert "is the input --graph" in line
    assert g.read_text() == GRAPH  # untouched


STREAM_CODE = "import sys; from jaxcons._cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("name", ["/dev/stdout", "/dev/fd/1", "/dev/stderr"])
def test_stdout_and_stderr_by_name_are_written_through_the_stream(name):
    # piped into another program: the JSON is all that reaches the pipe (the text goes to
    # stderr as with '-'), never a refusal naming /proc/PID/fd
    p = subprocess.run(
        [sys.executable, "-c", STREAM_CODE, "bounds", "--graph", "complete:2", "--json", name],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stderr if name == "/dev/stderr" else p.stdout)
    assert doc["tau_sharp"] == 2.0


def test_stdout_named_twice_is_refused(folder, capsys):
    line = one_line_error(capsys, ["simulate", "--x0", "1,2,3,4", "--json", "-", "--csv", "-"])
    assert "cannot both write to stdout" in line


@pytest.mark.parametrize("command", ["reproduce", "demo"])
def test_out_folder_on_a_read_only_file_system_is_one_line(folder, capsys, monkeypatch, command):
    # a read-only file system: creating a folder or a file there fails with EROFS
    import tempfile

    def erofs(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkstemp", erofs)
    monkeypatch.setattr(os, "makedirs", erofs)
    argv = [command, "--out", "new/folder"]
    argv += ["--size", "tiny"] if command == "reproduce" else ["--paths", "10"]
    line = one_line_error(capsys, argv)
    assert line.startswith(f"jaxcons {command}: error: --out: cannot create the folder")
    assert line.endswith("Read-only file system")
    assert not (folder / "new").exists()
    (folder / "existing").mkdir()
    argv[2] = "existing"
    assert "cannot write in the folder" in one_line_error(capsys, argv)


def test_a_fifo_checkpoint_is_refused_without_blocking(folder, capsys):
    # opening a FIFO to read a checkpoint back would block forever: refused up front, in the
    # API and on the command line, like --graph
    os.mkfifo(folder / "fifo")
    done: list = []

    def api():
        try:
            jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.0, [5, 2, 1, 1], paths=8, steps=2,
                        checkpoint="fifo", progress=False)  # fmt: skip
        except jc.InputError as exc:
            done.append(str(exc))

    t = threading.Thread(target=api, daemon=True)
    t.start()
    t.join(60)
    assert done and "named pipe (FIFO), not a regular file" in done[0]
    line = one_line_error(capsys, ["simulate", "--x0", "5,2,1,1", "--checkpoint", "fifo"])
    assert "--checkpoint: 'fifo' is a named pipe (FIFO)" in line
    assert "is a device" in one_line_error(
        capsys, ["simulate", "--x0", "5,2,1,1", "--checkpoint", "/dev/null"]
    )


# ------------------------------------------------------------------ warnings that are noise
def test_interpreter_and_numpy_warnings_do_not_reach_the_user(folder, capsys, monkeypatch):
    # a ResourceWarning ("unclosed file") or a NumPy RuntimeWarning ("overflow encountered")
    # raised inside a command is not printed; the library's own UserWarnings are
    import warnings

    from jaxcons._cli import bounds as bounds_cli

    real = bounds_cli.run

    def noisy(args):
        warnings.warn(
            "unclosed file <_io.TextIOWrapper name='g.json'>", ResourceWarning, stacklevel=2
        )
        with np.errstate(over="warn"):
            np.float32(3e38) * np.float32(10)
        warnings.warn("a message for the user", UserWarning, stacklevel=2)
        return real(args)

    monkeypatch.setattr(bounds_cli, "run", noisy)  # registered by main's parser
    assert main(BOUNDS) == 0
    err = capsys.readouterr().err
    assert "unclosed" not in err and "overflow" not in err
    assert "warning: a message for the user" in err


def test_the_estimator_line_is_information_and_quiet_hides_it(folder, capsys):
    argv = ["simulate", "--x0", "5,2,1,1", "--steps", "2", "--paths", "64"]
    assert main([*argv, "--quiet"]) == 0
    assert "estimator:" not in capsys.readouterr().err
    assert main([*argv, "--json", "-"]) == 0
    err = capsys.readouterr().err
    assert "warning: estimator:" not in err and "note: estimator:" in err
    assert main(argv) == 0  # the printed table says it the same way
    out = capsys.readouterr().out
    assert "warning: estimator:" not in out and "note: estimator:" in out


def test_json_to_stdout_in_a_two_process_run_is_only_json():
    # Gloo prints "Rank 0 is connected to 1 peer ranks" on file descriptor 1 at the first
    # collective: the command line sends native stdout to stderr, so stdout is the JSON alone
    from test_distributed import JAXCONS, _dist, _env, _free_ports, _Group

    (port,) = _free_ports(1)
    lya = "lyapunov --graph paper4 --q 0.5 --tau 1.2 --paths 101 --steps 20 --seed 3".split()
    cmds = [JAXCONS + lya + _dist(port, 2, i) + ["--json", "-"] for i in range(2)]
    (rc0, out0, err0), (rc1, out1, err1) = _Group(cmds, _env(1)).wait()
    assert rc0 == 0 and rc1 == 0, (err0[-2000:], err1[-2000:])
    assert out0.startswith("{") and json.loads(out0)["paths"] == 101
    assert out1 == ""  # only process 0 writes results
    assert "Gloo" not in out0


# ----------------------------------------------------------- outputs too large to build
def test_an_output_too_large_for_memory_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    # the run itself is small (10 paths); the JSON of every step is what would not fit: refused
    # before the work instead of failing after it
    from jaxcons import _simulate
    from jaxcons._cli import simulate as sim_cli
    from jaxcons._engine import budget

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(budget, "available_bytes", lambda: 2**30)

    def no_work(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(_simulate, "simulate", no_work)
    rows = 2**30 // sim_cli.JSON_ROW_BYTES + 1  # one row more than 1 GiB holds
    argv = ["simulate", "--x0", "5,2,1,1", "--paths", "10", "--steps", str(rows - 1), "--quiet"]
    line = one_line_error(capsys, [*argv, "--json", "o.json"])
    assert f"--json of {rows} rows (one per step) needs about 1.00 GiB" in line
    assert "1.00 GiB free: use fewer --steps" in line
    assert not (tmp_path / "o.json").exists()
    # the CSV is smaller per row: the same steps fit
    sim_cli.check_output_memory(
        type("A", (), {"steps": rows - 1, "json": None, "csv": "o.csv", "keep_paths": 0}), 4
    )
    # kept paths count in the JSON
    a = type("A", (), {"steps": 9, "json": "o.json", "csv": None, "keep_paths": 10**6})
    with pytest.raises(jc.InputError, match="--json of 10 rows"):
        sim_cli.check_output_memory(a, 4, available=2**30)
