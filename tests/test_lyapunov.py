"""The Lyapunov estimator against closed forms, brute-force spectral radii and invariances.

Statistical tolerances are k standard errors computed from the samples (or from the exact
per-step variance where the closed form gives it). Runs share (paths, steps, burn_in) so that
few programs are compiled.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs

import jaxcons as jc

# Paths, steps, burn-in shared by the runs (each distinct configuration compiles once). The
# burn-in is long enough to leave the subdominant directions of the deterministic tests at
# (rho_2/rho)^400 < 1e-20 of the top one.
P, K, B = 256, 400, 400


def ms_radius_brute(g: jc.Graph, q: float, tau: float) -> float:
    """rho(E[W (x) W] (J (x) J)) by summing over all 2^E subgraphs."""
    pats = subgraphs(g.num_edges)
    Le = edge_laplacians_np(g)
    n = g.n
    J = np.eye(n) - 1.0 / n
    M = np.zeros((n * n, n * n))
    for b in pats:
        pr = np.prod(np.where(b, q, 1 - q))
        W = np.eye(n) - tau * np.tensordot(b.astype(float), Le, axes=1)
        M += pr * np.kron(W, W)
    return float(max(abs(np.linalg.eigvals(M @ np.kron(J, J)))))


# ------------------------------------------------------------------------ closed forms, N = 2
def test_single_edge_closed_forms():
    # N = 2, one edge 0 -> 1: d = x1 - x0 is multiplied by (1 - tau) when the edge is on, else
    # by 1, so lambda = q log|1 - tau| exactly, and each step's log-growth has variance
    # q (1 - q) log^2|1 - tau|: the per-path exponent has variance q(1-q) log^2|1-tau| / K.
    q = 0.3
    g = jc.Graph(2, [(0, 1)])
    taus = np.array([1.0, 1.7, 2.6])
    scan = jc.lyapunov_scan(jc.IIDModel(g, q), taus, paths=P, steps=K, burn_in=B, seed=3)
    exact = q * np.log(np.abs(1 - taus[1:]))
    se_exact = np.sqrt(q * (1 - q)) * np.abs(np.log(np.abs(1 - taus[1:]))) / math.sqrt(P * K)
    assert np.all(np.abs(scan.lyapunov[1:] - exact) <= 4 * scan.se[1:])
    # The sample standard error estimates the true one: relative error ~ 1/sqrt(2P) = 4.4%.
    np.testing.assert_allclose(scan.se[1:], se_exact, rtol=4 / math.sqrt(2 * P))
    assert np.all(scan.frac_exact_consensus[1:] == 0)
    # tau = 1: d = 0 exactly at the first step with the edge on, so P(consensus by step k) =
    # 1 - (1 - q)^k, and lambda = -inf.
    r = scan.results[0]
    assert r.lyapunov == -math.inf and r.se == 0.0
    ks = np.array([1, 2, 3, 5, 8])
    expect = 1 - (1 - q) ** ks
    got = r.frac_exact_by(ks)
    assert np.all(np.abs(got - expect) <= 4 * np.sqrt(expect * (1 - expect) / P))
    assert r.frac_exact_consensus == 1.0
    assert not np.isnan(r.per_path).any()
    hit = r.consensus_steps
    assert hit.min() >= 1 and r.consensus_step_max == hit.max()


def test_single_edge_markov_closed_form():
    # Same graph, Markov edge: the factor depends on the current state only, so lambda is the
    # stationary average pi_on log|1 - tau| (ergodic theorem).
    p, q = 0.2, 0.1
    g = jc.Graph(2, [(0, 1)])
    taus = np.array([0.5, 1.7, 2.6])
    scan = jc.lyapunov_scan(jc.MarkovModel(g, p, q), taus, paths=P, steps=K, burn_in=B, seed=5)
    exact = q / (p + q) * np.log(np.abs(1 - taus))
    assert np.all(np.abs(scan.lyapunov - exact) <= 4 * scan.se)


# ------------------------------------------------------------------ q = 1: deterministic W
@pytest.mark.parametrize("name", ["paper4", "cycle4"])
def test_deterministic_graph_gives_log_radius(name):
    g = jc.paper4() if name == "paper4" else jc.cycle(4)
    taus = np.array([0.3, 0.9, 1.6])
    scan = jc.lyapunov_scan(jc.IIDModel(g, 1.0), taus, paths=P, steps=K, burn_in=B, seed=1)
    L = edge_laplacians_np(g).sum(axis=0)
    n = g.n
    J = np.eye(n) - 1.0 / n
    for tau, lam, res in zip(taus, scan.lyapunov, scan.results, strict=True):
        A = J @ (np.eye(n) - tau * L)
        vals, vecs = np.linalg.eig(A)
        keep = np.abs(vecs.sum(axis=0)) < 1e-8 * np.abs(vecs).sum(axis=0)  # 1-perp eigvectors
        rho = float(np.max(np.abs(vals[keep])))
        # d (after burn-in) lies in the top invariant subspace, where ||A^K d|| / ||d|| is within
        # a factor cond(V) of rho^K: |error| <= log(cond) / K.
        cond = np.linalg.cond(vecs[:, keep])
        tol = math.log(cond) / K + 1e-9
        assert abs(lam - math.log(rho)) <= tol, (tau, lam, math.log(rho), tol)
        assert abs(res.per_path - math.log(rho)).max() <= tol


# ------------------------------------------------------------------------- Jensen, i.i.d.
@pytest.mark.parametrize("name,q", [("paper4", 0.5), ("cycle4", 0.7)])
def test_jensen_two_lambda_below_log_rho(name, q):
    g = jc.paper4() if name == "paper4" else jc.cycle(4)
    taus = np.array([0.3, 0.9, 1.6])
    scan = jc.lyapunov_scan(jc.IIDModel(g, q), taus, paths=P, steps=K, burn_in=B, seed=2)
    for tau, lam, se in zip(taus, scan.lyapunov, scan.se, strict=True):
        logrho = math.log(ms_radius_brute(g, q, tau))
        assert 2 * lam <= logrho + 3 * (2 * se), (tau, 2 * lam, logrho)


# ------------------------------------------------------------- exact consensus on paper4
def test_paper4_tau1_is_minus_inf_and_consensus_fraction_tends_to_one():
    m = jc.IIDModel(jc.paper4(), 0.5)
    scan = jc.lyapunov_scan(m, [1.0, 0.9, 1.6], paths=P, steps=K, burn_in=B)
    r = scan.results[0]
    assert r.lyapunov == -math.inf and scan.lyapunov[0] == -math.inf
    assert r.se == 0.0
    assert r.lyapunov_finite is None  # every path reached d = 0 exactly
    fr = r.frac_exact_by(np.array([2, 5, 10, 20, 40, 80, 800]))
    assert np.all(np.diff(fr) >= 0) and fr[0] < 0.5 and fr[-1] == 1.0
    for res in scan.results:
        assert not np.isnan(res.per_path).any()
    assert np.all(np.isfinite(scan.lyapunov[1:]))
    d = r.to_dict()
    assert d["lyapunov"] == -math.inf and d["frac_exact_consensus"] == 1.0
    assert isinstance(d["consensus_step_max"], int)


# ------------------------------------------------------------------------------ invariances
def test_chunk_size_does_not_change_the_numbers_and_scan_matches_single():
    m = jc.IIDModel(jc.paper4(), 0.7)
    a = jc.lyapunov_exponent(m, 1.5, paths=P, steps=K, burn_in=B, seed=4)
    b = jc.lyapunov_exponent(m, 1.5, paths=P, steps=K, burn_in=B, seed=4, chunk_size=64)
    np.testing.assert_array_equal(a.per_path, b.per_path)
    assert a.lyapunov == b.lyapunov and a.se == b.se
    c = jc.lyapunov_exponent(m, 1.5, paths=P, steps=K, burn_in=B, seed=5)
    assert c.lyapunov != a.lyapunov
    # A grid shares the draws of single evaluations: the same paths at each tau.
    scan = jc.lyapunov_scan(m, [1.5, 1.0, 1.6], paths=P, steps=K, burn_in=B, seed=4)
    np.testing.assert_allclose(scan.results[0].per_path, a.per_path, rtol=1e-13)


def test_one_compiled_program_serves_every_step_count_burn_in_and_period():
    """The step count, the burn-in and the renormalisation period are operands of the compiled
    program: runs that differ only in them compile nothing new. And they are honoured: the
    exponents differ, and a run with the burn-in of another run's horizon folded in is the
    same paths (its sum over steps 11..40 is that run's sum over steps 1..40 less its first
    10 steps')."""
    import jax.monitoring

    compiles = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(kw.get("fun_name"))

    m = jc.IIDModel(jc.paper4(), 0.6)
    kw = dict(paths=256, seed=3)
    first = jc.lyapunov_exponent(m, 1.2, steps=40, burn_in=0, **kw)
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        short = jc.lyapunov_exponent(m, 1.2, steps=10, burn_in=0, **kw)
        later = jc.lyapunov_exponent(m, 1.2, steps=30, burn_in=10, **kw)
        other = jc.lyapunov_exponent(m, 1.2, steps=40, burn_in=0, renorm_every=3, **kw)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert "jit(_device_run)" not in compiles
    assert short.renorm_every == first.renorm_every and other.renorm_every == 3
    # per-path log-growth sums: (steps 1..40) = (steps 1..10) + (steps 11..40)
    np.testing.assert_allclose(
        40 * first.per_path, 10 * short.per_path + 30 * later.per_path, rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(other.per_path, first.per_path, rtol=1e-12, atol=1e-12)


def test_markov_memoryless_matches_iid():
    g = jc.paper4()
    taus = [1.5, 1.0, 1.6]
    iid = jc.lyapunov_scan(jc.IIDModel(g, 0.7), taus, paths=P, steps=K, burn_in=B, seed=4)
    mk = jc.lyapunov_scan(jc.MarkovModel(g, 0.3, 0.7), taus, paths=P, steps=K, burn_in=B, seed=4)
    # The same draws (bitwise: the exact-consensus steps agree path by path at tau = 1 ...)
    np.testing.assert_array_equal(iid.results[1].consensus_steps, mk.results[1].consensus_steps)
    # ... and the same numbers up to the rounding of two differently compiled programs.
    np.testing.assert_allclose(iid.lyapunov, mk.lyapunov, rtol=1e-12)
    for a, b in zip(iid.results, mk.results, strict=True):
        np.testing.assert_allclose(a.per_path, b.per_path, rtol=1e-12)


def test_renormalisation_period_is_a_detail_and_large_tau_does_not_overflow():
    # Renormalisation is by powers of two (exact) and the consensus component is removed every
    # step, so the period only changes where the (exact-shift) projections fall: the per-path
    # numbers agree to rounding.
    m = jc.IIDModel(jc.paper4(), 0.5)
    taus = [0.9, 1.5, 2.0]
    a = jc.lyapunov_scan(m, taus, paths=P, steps=K, burn_in=B, seed=6)
    b = jc.lyapunov_scan(m, taus, paths=P, steps=K, burn_in=B, seed=6, renorm_every=1)
    assert a.results[0].renorm_every == 16 and b.results[0].renorm_every == 1
    for ra, rb in zip(a.results, b.results, strict=True):
        np.testing.assert_allclose(ra.per_path, rb.per_path, rtol=1e-12, atol=1e-12)
    # At tau = 1e7 one step can grow ||d|| by ~3e7 (||W|| <= 1 + tau ||L||_F): 16 steps without
    # renormalisation reach ~1e120, below float64's overflow; every path stays finite.
    big = jc.lyapunov_scan(m, [0.9, 1e6, 1e7], paths=P, steps=K, burn_in=B, seed=6)
    for r in big.results:
        assert np.all(np.isfinite(r.per_path))
    assert 0 < big.lyapunov[1] < big.lyapunov[2] < math.log(1 + 1e7 * math.sqrt(10))
    assert big.lyapunov[0] == a.lyapunov[0]  # same draws, same tau: the same number


def test_bad_inputs_have_specific_errors():
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.raises(jc.ModelError, match=r"tau \(sampling interval\) must lie in \(0, inf\)"):
        jc.lyapunov_exponent(m, 0.0, paths=P, steps=K)
    with pytest.raises(jc.ModelError, match=r"tau \(sampling interval\) must lie in \(0, inf\)"):
        jc.lyapunov_scan(m, [1.0, -2.0], paths=P, steps=K)
    with pytest.raises(jc.InputError, match=r"paths must be an integer in \[2, "):
        jc.lyapunov_exponent(m, 1.0, paths=1, steps=K)
    with pytest.raises(jc.InputError, match="steps must be an integer"):
        jc.lyapunov_exponent(m, 1.0, paths=P, steps=0)
    with pytest.raises(jc.InputError, match="burn_in must be an integer"):
        jc.lyapunov_exponent(m, 1.0, paths=P, steps=K, burn_in=-1)
    with pytest.raises(jc.InputError, match="consensus state"):
        jc.lyapunov_exponent(m, 1.0, paths=P, steps=K, x0=[2.0, 2.0, 2.0, 2.0])
    with pytest.raises(jc.InputError, match=r"x0 must have shape \(4,\)"):
        jc.lyapunov_exponent(m, 1.0, paths=P, steps=K, x0=[1.0, 2.0])
    with pytest.raises(jc.InputError, match="seed must be an integer"):
        jc.lyapunov_exponent(m, 1.0, paths=P, steps=K, seed=-1)
    with pytest.raises(jc.InputError, match="share their period"):
        jc.lyapunov_scan(m, [jc.Schedule(1.0), jc.Schedule([1.0, 2.0])], paths=P, steps=K)
    with pytest.raises(jc.InputError, match="model must be a jaxcons network model"):
        jc.lyapunov_exponent(jc.paper4(), 1.0)
    with pytest.raises(jc.ModelError, match=r"q must lie in \(0, 1\]"):
        jc.IIDModel(jc.paper4(), 0.0)


@pytest.mark.parametrize("layout", ["sorted", "arrays"])
def test_flat_layouts_give_the_same_numbers(monkeypatch, layout):
    # Graphs beyond the kernel's unrolled size run with the schedules flattened into the path
    # axis; force each of those layouts on paper4 and compare with the broadcast layout. The
    # layout is a static field of the estimator (part of the compiled program's cache key), so
    # no cache needs clearing.
    import jaxcons._almost_sure.lyapunov as alyap

    m = jc.IIDModel(jc.paper4(), 0.5)
    taus = [0.9, 1.5, 2.0]
    a = jc.lyapunov_scan(m, taus, paths=P, steps=K, burn_in=B, seed=6)
    assert a.results[0].layout == "rows" and a.results[0].to_dict()["layout"] == "rows"
    monkeypatch.setattr(alyap, "lyapunov_layout", lambda model: layout)
    b = jc.lyapunov_scan(m, taus, paths=P, steps=K, burn_in=B, seed=6)
    assert b.results[0].layout == layout
    for ra, rb in zip(a.results, b.results, strict=True):
        np.testing.assert_allclose(ra.per_path, rb.per_path, rtol=1e-12, atol=1e-12)


def test_layout_is_chosen_from_the_graph_and_the_model_type():
    from jaxcons._estimators.lyapunov import LAYOUTS, LyapunovEstimator, lyapunov_layout
    from jaxcons._kernels import UNROLL_MAX_EDGES

    small = jc.IIDModel(jc.paper4(), 0.5)
    big = jc.IIDModel(jc.from_spec(f"cycle:{UNROLL_MAX_EDGES + 1}"), 0.5)
    assert lyapunov_layout(small) == "rows" and lyapunov_layout(big) == "arrays"
    assert set(LAYOUTS) == {"rows", "sorted", "arrays"}
    with pytest.raises(ValueError, match="layout must be one of"):
        LyapunovEstimator(
            model=small,
            step_sizes=jnp.ones((1, 1)),
            x0=jnp.zeros(4),
            x_init="normal",
            dtype=jnp.float32,
            steps=1,
            burn_in=0,
            renorm=1,
            layout="wide",
        )


def test_device_count_does_not_change_the_numbers():
    # Two host devices in a fresh process (the device count is fixed when JAX starts).
    import json
    import os
    import subprocess
    import sys

    code = (
        "import jax, json; jax.config.update('jax_enable_x64', True)\n"
        "import jaxcons as jc\n"
        "assert len(jax.devices()) == 2\n"
        f"r = jc.lyapunov_exponent(jc.IIDModel(jc.paper4(), 0.7), 1.5, paths={P}, steps={K},"
        f" burn_in={B}, seed=4, chunk_size=192)\n"
        "print(json.dumps(r.per_path.tolist()))\n"
    )
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="2", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    two = np.array(json.loads(out.stdout.strip().splitlines()[-1]))
    one = jc.lyapunov_exponent(
        jc.IIDModel(jc.paper4(), 0.7), 1.5, paths=P, steps=K, burn_in=B, seed=4
    )
    np.testing.assert_array_equal(two, one.per_path)


def test_no_spanning_tree_is_refused():
    """Without (A1) the exponent of d says nothing about consensus: refuse, naming the nodes."""
    g = jc.Graph(3, [(0, 1), (2, 1)])
    with pytest.raises(jc.SpanningTreeError, match="Lyapunov exponent"):
        jc.lyapunov_exponent(jc.IIDModel(g, 0.5), 1.0, paths=8, steps=4)


# ------------------------------------------------------------- Remark 1's variant (exp)
@pytest.mark.float64
def test_exp_variant_scan_is_the_plain_scan_at_the_step_sizes():
    # the exponent depends on the step size s = 1 - exp(-tau) only: same seed, same draws, so
    # the exp scan at tau is the plain scan at s, bit for bit, and differs from plain at tau
    m = jc.IIDModel(jc.paper4(), 0.5)
    taus = np.array([1.0, 1.5, 2.0])
    ex = jc.lyapunov_scan(m, taus, variant="exp", paths=P, steps=K, burn_in=B, seed=6)
    pl = jc.lyapunov_scan(m, -np.expm1(-taus), paths=P, steps=K, burn_in=B, seed=6)
    np.testing.assert_array_equal(ex.lyapunov, pl.lyapunov)
    np.testing.assert_array_equal(ex.se, pl.se)
    assert all(r.variant == "exp" for r in ex.results) and ex.to_dict()["variant"] == "exp"
    plain_at_tau = jc.lyapunov_scan(m, taus, paths=P, steps=K, burn_in=B, seed=6)
    assert not np.array_equal(ex.lyapunov, plain_at_tau.lyapunov)
    one = jc.lyapunov_exponent(m, 1.5, variant="exp", paths=P, steps=K, burn_in=B, seed=6)
    assert one.lyapunov == ex.lyapunov[1]
    with pytest.raises(jc.InputError, match="contradicts"):
        jc.lyapunov_scan(m, [jc.Schedule(1.0, "plain")], variant="exp")


def test_exp_variant_without_a_boundary_says_so():
    # paper4, q = 0.5: tau_dagger of the step size is 1.0689 > 1 > every s = 1 - exp(-tau),
    # so rho(T_s) < 1 at every tau (checked here by enumeration of the 16 subgraphs, up to
    # s = 1 - 1e-9): there is no a.s. boundary, and none may be printed
    m = jc.IIDModel(jc.paper4(), 0.5)
    for s in (0.5, 0.9, 0.999, 1 - 1e-9):
        assert ms_radius_brute(jc.paper4(), 0.5, s) < 1
    r = jc.tau_as(m, variant="exp", paths=P, steps=K, burn_in=B)
    assert r.tau_as == r.tau_as_lo == r.tau_as_hi == math.inf
    assert "no almost-sure boundary" in r.note and r.taus.size == 0
    assert r.to_dict()["variant"] == "exp"
    # Lemma 1's form: a graph with max in-degree 1 (a cycle) at weight 1: s < 1 = 1/max indeg
    r = jc.tau_as(jc.IIDModel(jc.cycle(5), 0.5), variant="exp", jensen=False)
    assert r.tau_as == math.inf and "Lemma 1" in r.note


def test_exp_variant_boundary_is_the_plain_boundary_mapped():
    # complete(3), q = 0.9: the plain tau_as is below 1, so the exp variant has a boundary at
    # tau with 1 - exp(-tau) = tau_as(plain); the two searches use different grids, so their
    # intervals (mapped to step sizes) must overlap
    m = jc.IIDModel(jc.complete(3), 0.9)
    kw = dict(grid=5, paths=P, steps=K, burn_in=B)
    pl = jc.tau_as(m, **kw)
    ex = jc.tau_as(m, variant="exp", **kw)
    assert pl.tau_as < 1 and ex.note == "" and ex.variant == "exp"
    s_lo, s_hi = -math.expm1(-ex.tau_as_lo), -math.expm1(-ex.tau_as_hi)
    assert s_lo <= pl.tau_as_hi and pl.tau_as_lo <= s_hi
    assert ex.tau_dagger == pytest.approx(-math.log1p(-jc.tau_dagger(m).tau), rel=1e-12)
    assert all(c["holds"] for c in ex.jensen) and ex.jensen


# ------------------------------------------------------------------- the interval's coverage
def test_interval_covers_the_closed_form_over_many_seeds():
    # N = 2, edges 0 -> 1 and 1 -> 0: d = x1 - x0 is multiplied by 1 - tau (b_01 + b_10), so
    # lambda = sum over the 4 patterns of P log|1 - tau (.)| exactly, and there is no transient
    # (d is one number): the 95% interval must cover it in about 95% of independent runs.
    q, tau = 0.4, 0.7
    exact = sum(
        (q if a else 1 - q) * (q if b else 1 - q) * math.log(abs(1 - tau * (a + b)))
        for a in (0, 1)
        for b in (0, 1)
    )
    m = jc.IIDModel(jc.complete(2), q)
    seeds = 120
    hits = 0
    for seed in range(seeds):
        # steps a multiple of the renormalisation period: one scan per segment
        r = jc.lyapunov_exponent(m, tau, paths=32, steps=48, burn_in=B, seed=seed)
        lo, hi = r.ci()
        hits += lo <= exact <= hi
        assert not r.warnings
    # binomial(120, 0.95): mean 114, sd 2.4; the t-quantile for 31 degrees of freedom is a
    # little above 1.96, so the nominal coverage is slightly below 95%
    assert 104 <= hits <= 120, hits


def test_no_burn_in_is_flagged_where_the_transient_is_outside_the_interval():
    # paper4, q = 1, tau = 0.5: W is fixed, lambda = log rho(J W) exactly. With no burn-in the
    # random start biases the estimate by O(1/steps), far outside the interval: the result says
    # so; with the default burn-in the estimate is the closed form and there is no warning.
    g = jc.paper4()
    L = edge_laplacians_np(g).sum(axis=0)
    J = np.eye(4) - 0.25
    exact = math.log(max(abs(np.linalg.eigvals(J @ (np.eye(4) - 0.5 * L)))))
    m = jc.IIDModel(g, 1.0)
    r0 = jc.lyapunov_exponent(m, 0.5, paths=P, steps=K, burn_in=0)
    lo, hi = r0.ci()
    assert not lo <= exact <= hi  # the reason for the warning
    assert len(r0.warnings) == 1 and "transient" in r0.warnings[0]
    assert r0.to_dict()["warnings"] == list(r0.warnings)
    r = jc.lyapunov_exponent(m, 0.5, paths=P, steps=K, burn_in=B)
    assert abs(r.lyapunov - exact) < 1e-12 and not r.warnings


def test_float32_agrees_with_float64_where_no_warning_is_given():
    # the rounding warning marks where float32 stops following float64 (checked: within 4
    # combined standard errors at every tau without a warning, flagged where it is far off)
    m = jc.IIDModel(jc.paper4(), 0.5)
    taus = [1.5, 30.0, 1e3, 1e7]
    kw = dict(paths=P, steps=K, burn_in=B)
    # the float64 numbers by a scan of three and a single evaluation (programs the tests above
    # compiled), on the same draws as a scan of all four
    a = jc.lyapunov_scan(m, taus[:3], dtype=jnp.float64, **kw).results
    a = (*a, jc.lyapunov_exponent(m, taus[3], dtype=jnp.float64, **kw))
    b = jc.lyapunov_scan(m, taus, dtype=jnp.float32, **kw)
    for ra, rb in zip(a, b.results, strict=True):
        z = abs(ra.lyapunov - rb.lyapunov) / math.hypot(ra.se, rb.se)
        assert not ra.warnings
        if not rb.warnings:
            assert z < 4, (ra.tau, z)
    assert b.results[-1].warnings and "rounding" in b.results[-1].warnings[0]
    big = abs(a[-1].lyapunov - b.results[-1].lyapunov)
    assert big > 4 * math.hypot(a[-1].se, b.results[-1].se)  # the warning is needed


def test_inputs_that_overflow_the_state_dtype_are_refused_up_front():
    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=P, steps=K, burn_in=B)
    # one step at tau = 1e30 grows ||d|| by ~1e30: its square overflows float32
    with pytest.raises(jc.InputError, match="tau: .*overflows the state dtype float32"):
        jc.lyapunov_exponent(m, 1e30, dtype=jnp.float32, **kw)
    with pytest.raises(jc.InputError, match="x0: index 0 = 1e\\+39 overflows .*float32"):
        jc.lyapunov_exponent(m, 1.5, x0=[1e39, 0, 0, 0], dtype=jnp.float32, **kw)
    big = jc.IIDModel(jc.paper4().with_weights([1e39, 1, 1, 1]), 0.5)
    with pytest.raises(jc.InputError, match="weights: edge 0 has weight 1e\\+39"):
        jc.lyapunov_exponent(big, 1.0, dtype=jnp.float32, **kw)
    with pytest.raises(jc.InputError, match="overflows"):
        jc.classify(m, 1e30, dtype=jnp.float32, **kw)
    with pytest.raises(jc.InputError, match="overflows"):
        jc.tau_as(m, tau_range=(1e30, 2e30), grid=3, dtype=jnp.float32, **kw)
    # float64 holds them; the exponent does not see the scale of x0 (exact prescaling)
    x = np.array([1.0, 2.0, 3.0, 5.0])
    r1 = jc.lyapunov_exponent(m, 1.5, x0=x, **kw)
    r2 = jc.lyapunov_exponent(m, 1.5, x0=x * 2.0**700, **kw)
    r3 = jc.lyapunov_exponent(m, 1.5, x0=x * 2.0**100, dtype=jnp.float32, **kw)
    r4 = jc.lyapunov_exponent(m, 1.5, x0=x, dtype=jnp.float32, **kw)
    assert r1.lyapunov == r2.lyapunov and r3.lyapunov == r4.lyapunov
