"""Memory and time are checked before a run: an error that says what is needed, a projection
line for long runs, and never a different run because of the machine's free memory."""

from __future__ import annotations

import time

import numpy as np
import pytest

import jaxcons as jc
from jaxcons._engine import budget


def test_a_run_whose_statistics_do_not_fit_is_refused_before_any_work(monkeypatch):
    monkeypatch.setattr(budget, "available_bytes", lambda: 2 * 2**30)
    m = jc.IIDModel(jc.paper4(), 0.5)
    t = time.perf_counter()
    with pytest.raises(jc.InputError, match=r"needs about [0-9.]+ GiB.*2\.00 GiB free"):
        jc.simulate(m, 1.0, [1.0, 0, 0, 0], paths=1, steps=10**8, progress=False)
    assert time.perf_counter() - t < 5.0  # refused, not attempted


def test_the_estimate_counts_the_host_statistics_and_the_tiles():
    m = jc.IIDModel(jc.cycle(1000), 0.5)
    small = budget.run_bytes(m, tile=512, devices=1, chunk=512, steps=10, columns=8)
    more_steps = budget.run_bytes(m, tile=512, devices=1, chunk=512, steps=10**6, columns=8)
    more_devices = budget.run_bytes(m, tile=512, devices=4, chunk=512, steps=10, columns=8)
    # the host holds two chunks of (columns x steps+1 x blocks) float64 block statistics
    assert more_steps - small >= 2 * 8 * (10**6 - 10) * 1 * 8
    assert more_devices - small == 3 * (small - budget.run_bytes(
        m, tile=512, devices=0, chunk=512, steps=10, columns=8))  # fmt: skip


def test_free_memory_never_changes_the_numbers(monkeypatch):
    m = jc.IIDModel(jc.cycle(100), 0.6)
    kw = dict(paths=700, steps=4, progress=False, exact="off", estimator="plain")
    x0 = np.arange(100.0)
    a = jc.simulate(m, 0.3, x0, **kw)
    monkeypatch.setattr(budget, "available_bytes", lambda: 3 * 2**30)
    b = jc.simulate(m, 0.3, x0, **kw)
    monkeypatch.setattr(budget, "available_bytes", lambda: None)  # unknown: no check
    c = jc.simulate(m, 0.3, x0, **kw)
    for r in (b, c):
        np.testing.assert_array_equal(r.mean_d2, a.mean_d2)
        assert r.metadata["layout"] == a.metadata["layout"] == "arrays"


def test_a_long_run_says_so_before_it_starts(capsys, monkeypatch):
    monkeypatch.setattr(budget, "PLANNING_RATE", 1.0)  # every run is "long"
    m = jc.IIDModel(jc.cycle(70), 0.5)
    jc.simulate(m, 0.3, np.arange(70.0), paths=512, steps=2, exact="off", progress=True)
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if ln.startswith("jaxcons: simulate()"))
    assert "70 nodes, 70 edges, 512 paths x 2 steps" in line and "arrays layout" in line
    jc.simulate(m, 0.3, np.arange(70.0), paths=512, steps=2, exact="off", progress=False)
    assert "jaxcons: simulate()" not in capsys.readouterr().err
