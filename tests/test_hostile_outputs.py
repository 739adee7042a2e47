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
