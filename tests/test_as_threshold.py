"""tau_as, the root of the Lyapunov exponent: a closed form and an independent re-evaluation."""

from __future__ import annotations

import math

import pytest

import jaxcons as jc

P, K, B = 256, 400, 400  # as in test_lyapunov.py: the same compiled programs are reused


def test_tau_as_single_edge_closed_form():
    # N = 2, one edge: lambda(tau) = q log|1 - tau| exactly, so tau_as = 2, with slope q at 2.
    # Here rho(T_tau) = q (1 - tau)^2 + 1 - q, so tau_dagger = 2 as well (Jensen is tight at 2).
    q = 0.3
    m = jc.IIDModel(jc.Graph(2, [(0, 1)]), q)
    r = jc.tau_as(m, tau_range=(1.5, 2.6), grid=3, levels=4, paths=P, steps=K, burn_in=B, seed=3)
    se_root = (r.tau_as_hi - r.tau_as_lo) / (2 * r.z)
    assert r.tau_as_lo < r.tau_as < r.tau_as_hi
    assert abs(r.tau_as - 2.0) <= 4 * se_root
    # The fitted slope is d/dtau q log(tau - 1) = q / (tau - 1) = q at the root; the scan's
    # errors are common to all tau (same draws), so the slope is much better than each point.
    assert r.slope == pytest.approx(q, rel=0.1)
    assert r.tau_dagger == pytest.approx(2.0, rel=1e-8)
    assert r.jensen and all(c["holds"] for c in r.jensen)
    for c in r.jensen:  # the exact Jensen pair for this graph
        t = c["tau"]
        assert c["log_rho"] == pytest.approx(math.log(q * (1 - t) ** 2 + 1 - q), rel=1e-9)
    d = r.to_dict()
    assert {"tau_as", "tau_as_lo", "tau_as_hi", "scan", "jensen"} <= set(d)
    # the default range starts at tau_dagger = 2, the root itself, where every path has
    # lambda = 0 exactly (its error is at rounding level): the fit still finds the root there
    r = jc.tau_as(m, grid=3, levels=4, paths=P, steps=K, burn_in=B, seed=3)
    assert r.tau_as_lo <= 2.0 <= r.tau_as_hi and r.tau_as_hi - r.tau_as_lo < 0.05
    assert r.slope == pytest.approx(q, rel=0.1)


def test_tau_as_paper4_brackets_an_independent_evaluation():
    m = jc.IIDModel(jc.paper4(), 0.5)
    r = jc.tau_as(m, tau_range=(1.1, 1.9), grid=3, levels=4, paths=P, steps=K, burn_in=B)
    assert r.tau_dagger == pytest.approx(1.06886, abs=1e-5)
    assert r.tau_as > r.tau_dagger  # Jensen: tau_as >= tau_dagger
    assert all(c["holds"] for c in r.jensen)
    se_root = (r.tau_as_hi - r.tau_as_lo) / (2 * r.z)
    # Re-evaluate with another seed: below the interval lambda < 0, above it > 0, and at the
    # root lambda is 0 within its own error and the root's.
    w = r.tau_as_hi - r.tau_as_lo
    check = jc.lyapunov_scan(
        m, [r.tau_as - 10 * w, r.tau_as, r.tau_as + 10 * w], paths=P, steps=K, burn_in=B, seed=77
    )
    assert check.lyapunov[0] + 4 * check.se[0] < 0 < check.lyapunov[2] - 4 * check.se[2]
    tol = 4 * math.hypot(check.se[1], r.slope * se_root)
    assert abs(check.lyapunov[1]) <= tol


def test_tau_as_bad_inputs():
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.raises(jc.InputError, match="grid must be an integer >= 3"):
        jc.tau_as(m, grid=2)
    with pytest.raises(jc.InputError, match=r"tau_range must satisfy 0 < lo < hi"):
        jc.tau_as(m, tau_range=(2.0, 1.0))
    with pytest.raises(jc.InputError, match="does not change sign"):
        jc.tau_as(m, tau_range=(1.5, 1.9), grid=3, levels=0, paths=P, steps=K, burn_in=B)
