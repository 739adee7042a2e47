"""What a hostile user tries, on every subcommand: no traceback, one line naming the argument,
the right exit status, and nothing on disk changed.

Each case runs `jaxcons._cli.main(argv)` in-process in a fresh folder that holds a few input files;
the folder's listing (names, sizes, modification times, link targets) must be the same after the
run. A few cases at the end run a subprocess: the interrupt, a full stdout, `--debug`.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import stat
import subprocess
import sys
import time

import pytest

import jaxcons as jc
from jaxcons._cli import main

SIM = "simulate --x0 5,2,1,1 --paths 100 --steps 3 --quiet"
LYA = "lyapunov --paths 64 --steps 16 --burn-in 0 --quiet"

FILES = {
    "two.csv": "src,dst\n0,1\n2,3\n",  # no directed spanning tree
    "bad.csv": "a,b,c,d\nx\n",
    "loop.csv": "0,0\n",
    "dup.json": "[[0, 1], [1, 0], [0, 1]]",
    "frac.json": "[[0, 1.5], [1, 0]]",
    "neg.csv": "src,dst\n-1,0\n0,1\n1,-1\n",
    "empty.csv": "src,dst\n",
    "badjson.json": "[[0, 1],",
    "afile.txt": "not a checkpoint\n",
    "notck.json": '{"a": 1}',
    "weighted.csv": "src,dst,weight\n0,1,2\n1,0,3\n",
    "huge.json": '{"n": 10000000000000, "edges": [[0, 1], [1, 0]]}',
}

# (argv, exit status, text the one-line message must contain)
CASES = [
    # ------------------------------------------------------------------ lists and numbers
    (f'{SIM} --tau-seq ""', 2, "--tau-seq must not be empty"),
    (f"{SIM} --tau-seq 0.5,,1", 2, "--tau-seq: item 2 of 3"),
    (f"{SIM} --tau-seq ,", 2, "--tau-seq: item 1 of 2"),
    (f"{SIM} --q 0.5,", 2, "--q: item 2 of 2"),
    (f'{SIM} --q ""', 2, "--q must not be empty"),
    ("simulate --x0 5,2,1,1, --paths 100 --steps 3", 2, "--x0: item 5 of 5"),
    ("simulate --x0 ,5,2,1 --paths 100 --steps 3", 2, "--x0: item 1 of 4"),
    ("simulate --x0 a,b --paths 100 --steps 3", 2, "--x0 must be comma-separated numbers"),
    ("simulate --x0 nan,2,1,1 --paths 100 --steps 3", 2, "--x0 must be finite"),
    ("simulate --x0 1e39,0,0,0 --paths 100 --steps 3", 2, "--x0 item 1 = 1e+39 overflows"),
    ("simulate --x0 -1,2,3,4 --paths 0", 2, "paths must be an integer"),  # -1,2,.. a value
    (f"{SIM} --weights -1,1,1,1", 2, "weights must lie in (0, inf)"),
    (f"{SIM} --q -0.5", 2, "q must lie in (0, 1]"),
    (f"{SIM} --tau -1e-3", 2, "tau (sampling interval) must lie in (0, inf)"),
    ("simulate --x0 --paths 100", 2, "argument --x0: expected one argument"),
    ("simulate --x0 1,2 --paths 100 --steps 3", 2, "--x0 has 2 values, the graph has 4 nodes"),
    ("simulate --paths 100 --steps 3", 2, "--x0 is required"),
    (f"{SIM} --x-init normal", 2, "--x0 cannot be combined with --x-init normal"),
    ("simulate --x-init uniform --x0 1,2,3,4 --paths 100", 2, "--x0 cannot be combined"),
    (f'{SIM} --weights ""', 2, "--weights must not be empty"),
    (f"{SIM} --weights 1,2", 2, "weights must have shape (4,)"),
    (f"{SIM} --weights 1,,1,1", 2, "--weights: item 2 of 4"),
    (f"{SIM} --q-node 0.5,0.5", 2, "--q-node must have shape (4,)"),
    (f"{SIM} --q 1.5", 2, "q must lie in (0, 1]"),
    (f"{SIM} --q 0", 2, "q must lie in (0, 1]"),
    (f"{SIM} --q 1e-300", 2, "2^-32"),
    (f"{SIM} --q 0.5,1e-12,0.5,0.5", 2, "--q: the edge probability 1e-12 (item 2) is below 2^-32"),
    (f"{SIM} --model markov --q 0.5 --p 0.9999999999999", 2, "--p: the edge probability 1 - p ="),
    ("simulate --x0 5e-40,2,1,1 --paths 100 --steps 3", 2, "--x0: item 1 = 5e-40 underflows"),
    (
        "simulate --x0 5e-150,2e-150,1e-150,1e-150 --dtype float64 --paths 100 --steps 3",
        2,
        "--x0: the fourth power of its disagreement",
    ),
    (f"{SIM} --tau 1e300", 2, "--tau: the step size 1e+300 overflows"),
    ("simulate --x0 5,2,1,1 --paths 1.5 --steps 3", 2, "argument --paths: expected an integer"),
    ("simulate --x0 5,2,1,1 --paths 1e400 --steps 3", 2, "argument --paths"),
    ("simulate --x0 5,2,1,1 --paths lots --steps 3", 2, "argument --paths"),
    ("simulate --x0 5,2,1,1 --paths 0 --steps 3", 2, "paths must be an integer"),
    ("simulate --x0 5,2,1,1 --paths -100 --steps 3", 2, "paths must be an integer"),
    ("simulate --x0 5,2,1,1 --paths 100 --steps 0", 2, "steps must be an integer"),
    ("simulate --x0 5,2,1,1 --paths 100 --steps 2.5", 2, "argument --steps"),
    (f"{SIM} --seed -1", 2, "seed must be an integer"),
    (f"{SIM} --keep-paths -1", 2, "--keep-paths must be an integer"),
    (f"{SIM} --every 0", 2, "--every must be >= 1"),
    (f"{SIM} --chunk-size 0", 2, "--chunk-size must be an integer >= 1"),
    (f"{SIM} --eps inf", 2, "argument --eps: expected a finite number"),
    (f"{SIM} --eps -1", 2, "eps must be"),
    (f"{SIM} --tau nan", 2, "argument --tau: expected a finite number"),
    (f"{SIM} --tau -1", 2, "tau (sampling interval) must lie in (0, inf)"),
    (f"{SIM} --tau 0", 2, "tau (sampling interval) must lie in (0, inf)"),
    (f"{SIM} --tau-seq 1,-1", 2, "--tau-seq must lie in (0, inf), got -1 (item 2)"),
    (f"{SIM} --tau 0.5 --tau-seq 1,2", 2, "--tau and --tau-seq: give one of them"),
    # ------------------------------------------------------------- choices and applicability
    (f"{SIM} --model bogus", 2, "argument --model: invalid choice"),
    (f"{SIM} --variant weird", 2, "argument --variant: invalid choice"),
    (f"{SIM} --dtype float16", 2, "argument --dtype: invalid choice"),
    (f"{SIM} --estimator magic", 2, "argument --estimator: invalid choice"),
    (f"{SIM} --exact maybe", 2, "argument --exact: invalid choice"),
    (f"{SIM} --x-init gaussian", 2, "argument --x-init: invalid choice"),
    (f"{SIM} --bogus", 2, "unrecognized arguments: --bogus"),
    (f"{SIM} --edge-init on", 2, "--edge-init is only for --model markov"),
    (f"{SIM} --p 0.5", 2, "--p is only for --model markov"),
    (f"{SIM} --init on", 2, "--init was renamed --edge-init"),
    (f"{SIM} --model markov", 2, "--model markov needs --p"),
    (f"{SIM} --model markov --p 0.5 --q-node 0.5,0.5,0.5,0.5", 2, "--q-node is only for"),
    (f"{SIM} --model markov --p 0.5 --edge-init maybe", 2, "--edge-init must be"),
    (f"{SIM} --model markov --p 0.5 --edge-init 0.5,", 2, "--edge-init: item 2 of 2"),
    (f"{SIM} --model markov --p 0.5 --edge-init 0.5,2,0,0", 2, "init (per-edge"),
    (f"{SIM} --model markov --p 1.5", 2, "p (failure probability) must lie in (0, 1)"),
    (f"{SIM} --plot f.pdf", 2, "--plot must name a .png file"),
    # ---------------------------------------------------------------------------- graphs
    (f"{SIM} --graph bad.csv", 2, "--graph: bad.csv, line 1: 'a,b,c,d' is neither an edge"),
    ("simulate --graph loop.csv --x0 1,2 --paths 100 --steps 3", 2, "--graph: loop.csv"),
    ("simulate --graph dup.json --x0 1,2 --paths 100 --steps 3", 2, "duplicates edge 0"),
    ("simulate --graph frac.json --x0 1,2 --paths 100 --steps 3", 2, "must be integers"),
    ("simulate --graph neg.csv --x0 1,2 --paths 100 --steps 3", 2, "node ids must be >= 0"),
    ("simulate --graph empty.csv --x0 1,2 --paths 100 --steps 3", 2, "no edges found"),
    ("simulate --graph badjson.json --x0 1,2 --paths 100 --steps 3", 2, "invalid JSON"),
    (f"{SIM} --graph cycle:1", 2, "--graph: cycle: N (number of nodes)"),
    (f"{SIM} --graph cycle:x", 2, "--graph: graph spec 'cycle:x'"),
    (f"{SIM} --graph cycle:1.5e0", 2, "--graph: graph spec 'cycle:1.5e0'"),
    (f"{SIM} --graph er:5:2:0", 2, "--graph: er: p (edge probability)"),
    (f"{SIM} --graph er:5:0.5", 2, "expected er:N:P:SEED"),
    (f"{SIM} --graph paper4:3", 2, "paper4 takes no arguments"),
    (f"{SIM} --graph nofile.csv", 2, "--graph: unknown graph spec 'nofile.csv'"),
    (f"{SIM} --graph adir", 2, "--graph: cannot read graph file 'adir'"),
    (f"{SIM} --graph /dev/zero", 2, "is not a regular file"),
    (f"{SIM} --graph huge.json", 2, "must be at most 2147483647"),
    (f"{SIM} --graph binary.csv", 2, "is not UTF-8 text"),
    (f'{SIM} --graph ""', 2, "--graph: graph spec must be a non-empty string"),
    ("threshold --graph two.csv", 2, "requires a directed spanning tree"),
    ("threshold --graph two.csv --tau 1", 2, "the mean-square verdict at --tau requires"),
    ("bounds --graph two.csv", 2, "does not reach nodes [2, 3]"),
    ("classify --graph two.csv --no-lyapunov", 2, "requires a directed spanning tree"),
    # ---------------------------------------------------------------------------- outputs
    (f"{SIM} --json .", 2, "--json: '.' is a folder"),
    (f"{SIM} --json adir", 2, "--json: 'adir' is a folder"),
    (f"{SIM} --csv adir", 2, "--csv: 'adir' is a folder"),
    (f"{SIM} --checkpoint adir", 2, "--checkpoint: 'adir' is a folder"),
    (f"{SIM} --plot dir.png", 2, "--plot: 'dir.png' is a folder"),
    (f"{SIM} --json nodir/x.json", 2, "--json: cannot write 'nodir/x.json'"),
    (f"{SIM} --csv nodir/x.csv", 2, "--csv: cannot write 'nodir/x.csv'"),
    (f"{SIM} --plot nodir/x.png", 2, "--plot: cannot write 'nodir/x.png'"),
    (f"{SIM} --checkpoint nodir/c.ckpt", 2, "--checkpoint: cannot write"),
    (f'{SIM} --json ""', 2, "--json: the path must not be empty"),
    (f"{SIM} --json x.json --checkpoint x.json", 2, "--checkpoint and --json name the same"),
    (f"{SIM} --json out.json --csv ./out.json", 2, "--json and --csv name the same file"),
    (f"{SIM} --json afile.txt --csv afile.txt", 2, "--json and --csv name the same file"),
    (f"{SIM} --json - --csv -", 2, "--json and --csv cannot both write to stdout"),
    (f"{SIM} --json /dev/full", 2, "--json: cannot write '/dev/full': no space left on device"),
    (f"{SIM} --csv /dev/full", 2, "--csv: cannot write '/dev/full': no space left on device"),
    (f"{SIM} --checkpoint afile.txt", 2, "checkpoint 'afile.txt' is not a readable"),
    # NumPy's own text advised allow_pickle
    (f"{SIM} --checkpoint notck.json", 2, "(not an .npz archive): give a file that a run"),
    (f"{SIM} --keep-paths 1000000000 --json out.json", 2, "--keep-paths must be an integer in"),
    ("threshold --graph weighted.csv --weights 1,1", 2, "--weights: the graph weighted.csv"),
    ("bounds --graph weighted.csv --weights 1,1", 2, "give the weights in one place"),
    # rho(T_tau) read 0 (a power iteration) or overflowed to a traceback
    ("threshold --graph cycle:3 --model markov --p .6 --q .9 --tau 1e100", 2, "above 1e+50"),
    ("threshold --tau 1e300", 2, "--tau: 1e+300 times the largest edge weight"),
    # the user's numbers, not the solve's rescaled ones (1e6 = 1.90735 2^19)
    ("threshold --graph cycle:3 --weights 1e6,1,1 --tau 1e45", 2, "largest edge weight 1e+06"),
    # the per-node value, not "--q ... (item 4)" of an edge
    (f"{SIM} --q-node 0.5,0.5,0.5,1e-12", 2, "--q-node: the probability 1e-12 (item 4)"),
    ("classify --tau-seq 0.5,1.2 --no-lyapunov", 2, "--tau-seq: classify needs a uniform"),
    (
        "simulate --graph cycle:3 --model markov --p 1e-300 --q .9 --x0 1,0,0 --paths 10",
        2,
        "--p: the failure probability 1e-300 (item 1) is below 2^-32",
    ),
    ("threshold --json nodir/y.json", 2, "--json: cannot write 'nodir/y.json'"),
    ("threshold --json /dev/full", 2, "no space left on device"),
    ("bounds --json adir", 2, "--json: 'adir' is a folder"),
    ("classify --json adir --no-lyapunov", 2, "--json: 'adir' is a folder"),
    (f"{LYA} --json nodir/l.json", 2, "--json: cannot write"),
    # -------------------------------------------------------------------------- threshold
    ("threshold --tau 0", 2, "--tau must be > 0"),
    ("threshold --tau -2", 2, "--tau must be > 0"),
    ("threshold --tol 0", 2, "argument --tol: must be a finite number > 0"),
    ("threshold --max-gib -1", 2, "argument --max-gib: must be a finite number > 0"),
    ("threshold --max-gib 0", 2, "argument --max-gib"),
    ("threshold --model markov --p 0.5 --max-gib 1e-9", 2, "more than"),
    ("threshold --method magic", 2, "argument --method: invalid choice"),
    ("threshold --radius-method magic", 2, "argument --radius-method: invalid choice"),
    ("threshold --grad --tau 1", 2, "--grad gives the threshold's gradient"),
    ("threshold --q 0.5,,0.5", 2, "--q: item 2 of 3"),
    ("threshold --edge-init off", 2, "--edge-init is only for --model markov"),
    # --------------------------------------------------------------------------- lyapunov
    ("lyapunov --paths 1 --steps 10", 2, "paths must be an integer in [2,"),
    ("lyapunov --burn-in -1", 2, "--burn-in must be an integer"),
    ("lyapunov --scan 2:1:3", 2, "--scan: need 0 < LO < HI"),
    ("lyapunov --scan 1:2:1", 2, "--scan: N (number of points) must be >= 2"),
    ("lyapunov --scan 1:2:1.5", 2, "--scan must be LO:HI:N"),
    ("lyapunov --scan a:b:c", 2, "--scan must be LO:HI:N"),
    ("lyapunov --range 1:2", 2, "--range is only for --find-threshold"),
    ("lyapunov --find-threshold --range 2:1", 2, "--range: need 0 < LO < HI"),
    ("lyapunov --find-threshold --tau 1.2", 2, "--tau cannot be combined with --find-threshold"),
    ("lyapunov --scan 1:2:3 --tau-seq 1,2", 2, "--tau-seq cannot be combined with --scan"),
    ("lyapunov --scan 1:2:3 --find-threshold", 2, "not allowed with argument --scan"),
    ("lyapunov --grid 5", 2, "--grid is only for --find-threshold"),
    ("lyapunov --float32", 2, "--float32 was replaced by --dtype float32"),
    ("lyapunov --dtype float16", 2, "argument --dtype: invalid choice"),
    (f"{LYA} --x0 1,2", 2, "--x0 has 2 values, the graph has 4 nodes"),
    (f"{LYA} --x0 1,,", 2, "--x0: item 2 of 3"),
    (f"{LYA} --chunk-size 0", 2, "--chunk-size must be an integer >= 1"),
    (f"{LYA} --q 1.5", 2, "q must lie in (0, 1]"),
    # ----------------------------------------------------------------- bounds and classify
    ("bounds --method magic", 2, "argument --method: invalid choice"),
    ("bounds --model markov", 2, "--model markov needs --p"),
    ("bounds --q 0", 2, "q must lie in (0, 1]"),
    ('bounds --q ""', 2, "--q must not be empty"),
    ("bounds --p 0.5", 2, "--p is only for --model markov"),
    ("classify --tau 0 --no-lyapunov", 2, "must lie in (0, inf)"),
    ("classify --tau-seq , --no-lyapunov", 2, "--tau-seq: item 1 of 2"),
    ("classify --float32 --no-lyapunov", 2, "--float32 was replaced"),
    ("classify --edge-init off --no-lyapunov", 2, "--edge-init is only for --model markov"),
    ("classify --paths 1", 2, "paths must be an integer in [2,"),
    # ------------------------------------------------------------------- demo, reproduce
    ("demo --paths x", 2, "argument --paths"),
    ("demo --bogus", 2, "unrecognized arguments: --bogus"),
    ("demo --out afile.txt --paths 10 --steps 2 --quiet", 2, "'afile.txt' is a file"),
    ("demo --out newdir --paths 0 --steps 2 --quiet", 2, "paths must be an integer"),
    ("reproduce", 2, "the following arguments are required: --out"),
    ("reproduce --out o --size huge", 2, "argument --size: invalid choice"),
    ("reproduce --out o --full --size tiny", 2, "--full conflicts with --size tiny"),
    ('reproduce --out o --only ""', 2, "--only must be a comma-separated list"),
    ("reproduce --out o --only section61,,design", 2, "--only must be a comma-separated list"),
    ("reproduce --out o --only nonsense --size tiny", 2, "nonsense"),
    ("reproduce --out afile.txt --size tiny --only design", 2, "'afile.txt' is a file"),
    # ---------------------------------------------------------------------- the top level
    ("bogus", 2, "invalid choice: 'bogus'"),
    ("--bogus", 2, "unrecognized arguments: --bogus"),
]


def _files(root) -> None:
    for name, text in FILES.items():
        (root / name).write_text(text)
    (root / "binary.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    (root / "adir").mkdir()
    (root / "dir.png").mkdir()


def _snapshot(root) -> dict:
    out = {}
    for folder, dirs, names in os.walk(root):
        for name in dirs + names:
            p = os.path.join(folder, name)
            st = os.lstat(p)
            link = os.readlink(p) if stat.S_ISLNK(st.st_mode) else None
            out[os.path.relpath(p, root)] = (
                stat.S_IFMT(st.st_mode),
                st.st_size,
                st.st_mtime_ns,
                link,
            )
    return out


@pytest.fixture
def folder(tmp_path, monkeypatch):
    _files(tmp_path)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_at_least_sixty_cases_over_every_subcommand():
    assert len(CASES) >= 60
    commands = {shlex.split(c[0])[0] for c in CASES}
    assert {
        "simulate",
        "threshold",
        "lyapunov",
        "bounds",
        "classify",
        "demo",
        "reproduce",
    } <= commands


@pytest.mark.parametrize("argv,status,needle", CASES, ids=[c[0] for c in CASES])
def test_hostile_input(folder, capsys, argv, status, needle):
    before = _snapshot(folder)
    rc = main(shlex.split(argv))
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == status, err
    assert len(lines) == 1, err
    assert "Traceback" not in err and "Traceback" not in out
    assert lines[0].startswith("jaxcons"), lines[0]
    assert needle in lines[0], lines[0]
    assert _snapshot(folder) == before  # nothing written, nothing left behind


# ------------------------------------------------------------ errors that are not user errors
def test_internal_errors_show_a_traceback_and_exit_1(folder, capsys, monkeypatch):
    """A ValueError from inside the library (a NumPy/SciPy bug, say) is not a user error."""
    import jaxcons._almost_sure.bounds as bounds_mod

    def broken(*a, **k):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(jc, "almost_sure_bounds", broken)
    monkeypatch.setattr(bounds_mod, "almost_sure_bounds", broken, raising=False)
    assert main(["bounds"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ValueError: operands could not be broadcast" in err
    assert err.strip().splitlines()[-1].startswith("jaxcons bounds: internal error")


def test_solver_errors_are_one_line_exit_1(folder, capsys, monkeypatch):
    def no_convergence(*a, **k):
        raise jc.SolverError("ARPACK did not converge in 300 iterations (residual 1e-3)")

    monkeypatch.setattr("jaxcons._spectral.tau_dagger", no_convergence)
    assert main(["threshold"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        "jaxcons threshold: solver error: ARPACK did not converge in 300 iterations (residual 1e-3)"
    )


def test_debug_shows_the_traceback_of_a_user_error(folder, capsys):
    assert main(["--debug", "bounds", "--q", "0"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].endswith(
        "q must lie in (0, 1], got 0"
    )
    assert main(["bounds", "--q", "0", "--debug"]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_keyboard_interrupt_is_one_line_exit_130(folder, capsys, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(jc, "almost_sure_bounds", interrupted)
    assert main(["bounds"]) == 130
    assert capsys.readouterr().err.strip() == "jaxcons bounds: interrupted"


# ------------------------------------------------------------ outputs: safe, all or nothing
def test_a_failed_plot_leaves_neither_the_json_nor_a_png(folder, capsys, monkeypatch):
    import jaxcons.plotting as plotting

    def broken(*a, **k):
        raise RuntimeError("the renderer failed")

    monkeypatch.setattr(plotting, "plot_mean_square", broken)
    before = _snapshot(folder)
    rc = main(SIM.split() + ["--json", "r.json", "--csv", "r.csv", "--plot", "f.png"])
    assert rc == 1 and "RuntimeError: the renderer failed" in capsys.readouterr().err
    assert _snapshot(folder) == before


def test_a_failed_rename_leaves_no_file_and_no_temporary(folder, capsys, monkeypatch):
    import errno

    real = os.replace
    calls = []

    def full(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", full)
    before = _snapshot(folder)
    (folder / "old.json").write_text("old")
    before = _snapshot(folder)
    rc = main(SIM.split() + ["--json", "old.json", "--csv", "r.csv"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.endswith("no space left on device") and len(err.splitlines()) == 1
    after = _snapshot(folder)
    # the first file was renamed before the second failed; no temporary file is left either way
    assert not [p for p in after if os.path.basename(p).startswith(".tmp-")]
    assert set(after) - set(before) <= {"old.json"}


@pytest.mark.parametrize("when", ["temporary file created", "first file renamed"])
def test_ctrl_c_while_writing_leaves_no_temporary(tmp_path, monkeypatch, when):
    """A SIGINT that arrives between creating a temporary file and renaming it (here: sent from
    inside `mkstemp`, or after the first of two renames) is held back until that phase is
    over: the KeyboardInterrupt still comes, and no temporary file is left."""
    import signal
    import tempfile

    from jaxcons import _io

    real_mkstemp, real_replace = tempfile.mkstemp, os.replace

    def mkstemp(*a, **k):
        out = real_mkstemp(*a, **k)
        if when == "temporary file created":
            os.kill(os.getpid(), signal.SIGINT)
        return out

    def replace(src, dst):
        real_replace(src, dst)
        if when == "first file renamed":
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "replace", replace)
    items = {"a": (tmp_path / "a.json", b"1"), "b": (tmp_path / "b.json", b"2")}
    with pytest.raises(KeyboardInterrupt):
        _io.write_all(items)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert not [n for n in names if n.startswith(".tmp-")], names
    # held during the temporary files: nothing renamed; during the renames: both renamed
    assert names == ([] if when == "temporary file created" else ["a.json", "b.json"])
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_while_a_checkpoint_is_written_keeps_the_new_checkpoint(tmp_path, monkeypatch):
    """A SIGINT that arrives while a checkpoint is serialised (here: sent from inside
    `np.savez`; in a real run it can land inside NumPy's zip writer, whose clean-up then fails
    with its own error) is held back until the file is written: the KeyboardInterrupt comes
    after, and the checkpoint on disk is the complete new one."""
    import signal

    import numpy as np

    from jaxcons import _checkpoint
    from jaxcons._estimate import StreamingMoments

    real_savez = np.savez

    def savez(*a, **k):
        os.kill(os.getpid(), signal.SIGINT)
        return real_savez(*a, **k)

    monkeypatch.setattr(np, "savez", savez)
    acc = StreamingMoments.zeros(3)
    acc.paths_done = 7
    path, fp = tmp_path / "run.ckpt.npz", {"seed": 1}
    with pytest.raises(KeyboardInterrupt):
        _checkpoint.save_checkpoint(path, fp, acc, None)
    monkeypatch.setattr(np, "savez", real_savez)
    loaded, traj = _checkpoint.load_checkpoint(path, fp)
    assert loaded.paths_done == 7 and traj is None
    assert [p.name for p in tmp_path.iterdir()] == ["run.ckpt.npz"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_devices_and_symlinks_are_written_in_place(folder, capsys):
    (folder / "real.json").write_text("")
    os.symlink("real.json", folder / "link.json")
    assert main(SIM.split() + ["--json", "link.json", "--csv", "/dev/null"]) == 0
    assert os.path.islink(folder / "link.json")
    doc = json.loads((folder / "real.json").read_text())
    assert doc["metadata"]["paths"] == 100
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    err = capsys.readouterr().err
    assert ": error:" not in err and "Traceback" not in err


def test_stdout_json_is_the_only_stdout(folder, capsys):
    assert main(SIM.split() + ["--json", "-", "--csv", "t.csv"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    rows = (folder / "t.csv").read_text().splitlines()
    assert rows[0].split(",")[:2] == ["k", "mean_X"] and len(rows) == 1 + 4
    assert [float(r.split(",")[1]) for r in rows[1:]] == [d["mean_X"] for d in doc["data"]]


# ------------------------------------------------------------------------ accepted, and read right
def test_counts_accept_integral_scientific_notation(folder, capsys):
    assert main(SIM.split()[:-5] + ["--paths", "1e3", "--steps", "3", "--json", "-"]) == 0
    assert json.loads(capsys.readouterr().out)["metadata"]["paths"] == 1000


def test_chunk_size_is_capped_at_the_path_count(folder, capsys):
    t0 = time.perf_counter()
    assert main(SIM.split() + ["--chunk-size", "1000000000000", "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["metadata"]["chunk_size"] < 10_000 and time.perf_counter() - t0 < 30


def test_file_node_ids_are_renumbered_in_sorted_order_and_said(folder, capsys):
    (folder / "ids.csv").write_text("src,dst\n5,9\n9,7\n7,5\n")
    argv = ["simulate", "--graph", "ids.csv", "--x0", "1,2,3", "--paths", "100", "--steps", "2"]
    assert main(argv + ["--quiet", "--json", "-"]) == 0
    cap = capsys.readouterr()
    assert "node ids [5, 7, 9] renumbered 0..2" in cap.err
    doc = json.loads(cap.out)
    # 5 -> 0, 7 -> 1, 9 -> 2: the edges 5->9, 9->7, 7->5 are 0->2, 2->1, 1->0
    assert doc["metadata"]["edge_order"] == [[0, 2], [2, 1], [1, 0]]


def test_parameters_are_recorded_in_float64_without_x64(folder, capsys):
    """With float64 disabled (as for a user): `--tau 0.9` is 0.9, bounds match the float64 API."""
    import jax

    with jax.enable_x64(False):
        assert main(SIM.split() + ["--tau", "0.9", "--json", "-"]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["metadata"]["schedule"]["tau"] == [0.9]
        assert main(["bounds", "--graph", "paper4", "--q", "0.5", "--json", "-"]) == 0
        assert json.loads(capsys.readouterr().out)["tau_flat"] == 1 + 3 * 8**7  # 2593 (exact)


# ------------------------------------------------------------ subprocesses: the real exit
def _run(args, stdout=subprocess.PIPE, **kw):
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="1")
    return subprocess.run(
        [sys.executable, "-m", "jaxcons", *args],
        env=env,
        stdout=stdout,
        stderr=subprocess.PIPE,
        text=True,
        timeout=120,
        **kw,
    )


def test_sigint_is_one_line_exit_130_and_keeps_the_checkpoint(tmp_path):
    ck = tmp_path / "run.ckpt"
    args = [
        "simulate",
        "--x0",
        "5,2,1,1",
        "--paths",
        "4e7",
        "--steps",
        "50",
        "--chunk-size",
        "16384",
        "--estimator",
        "plain",
        "--exact",
        "off",
        "--quiet",
        "--checkpoint",
        str(ck),
        "--json",
        str(tmp_path / "r.json"),
    ]
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxcons", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not ck.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    running = proc.poll() is None
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert running, "the run ended before it could be interrupted; make it longer"
    assert proc.returncode == 130, err
    assert err.strip() == "jaxcons simulate: interrupted"
    assert ck.exists() and not (tmp_path / "r.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["run.ckpt"]  # no temporary file left


def test_full_stdout_and_debug_in_a_real_process(tmp_path):
    with open("/dev/full", "w") as full:
        r = _run(["bounds"], stdout=full, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "jaxcons bounds: error: cannot write to stdout: No space left on device"
    ]
    r = _run(["--debug", "bounds", "--q", "0"], cwd=tmp_path)
    assert r.returncode == 2 and "Traceback (most recent call last)" in r.stderr
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------- tau_as where the paths are deterministic (q = 1)
@pytest.mark.float64
def test_tau_as_with_identical_paths_brackets_the_exact_root():
    # q = 1: W = I - tau L every step, lambda(tau) = log of the largest |1 - tau mu| over the
    # nonzero eigenvalues mu of L (paper4: mu = 1, (3 +- sqrt 5)/2), so tau_as = tau_dagger =
    # 2 / ((3 + sqrt 5) / 2). The search from tau_dagger refused ("lambda >= 0 at the lower
    # end"), and a given range gave a zero-width interval beside the root (standard errors ~0,
    # the fit's curvature ignored; se = 0 made the weighted fit fail)
    import numpy as np

    exact = 2.0 / ((3.0 + 5.0**0.5) / 2.0)
    mu = np.linalg.eigvals(np.asarray(jc.paper4().laplacian()))
    mu = mu[np.abs(mu) > 1e-9]  # the consensus direction's 0 does not count
    assert np.isclose(max(abs(1 - exact * m) for m in mu), 1.0)
    model = jc.IIDModel(jc.paper4(), 1.0)
    kw = dict(paths=4, steps=200, burn_in=50, grid=5, levels=1, jensen=False)
    for rng in (None, (0.5, 1.0)):
        r = jc.tau_as(model, tau_range=rng, **kw)
        assert r.tau_as_lo < r.tau_as_hi and r.tau_as_lo <= exact <= r.tau_as_hi, (rng, r)
        assert r.tau_as_hi - r.tau_as_lo < 0.05 * exact  # not a vacuous interval
