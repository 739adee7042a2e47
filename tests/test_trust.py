"""The trust status of every step's estimates and the probability `frac_below_eps`."""

from __future__ import annotations

import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _selfcheck as sc
from jaxcons import _tail
from jaxcons._estimate import EPS_ULPS, effective_eps
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_harness as GH
from jaxcons._estimators.tables import guided_tables

X0 = [5.0, 2.0, 1.0, 1.0]


def _status(**kw):
    base = dict(
        estimator="plain", paths=1000, n_finite=np.full(4, 1000), mean_d2=np.ones(4),
        se_d2=np.full(4, 0.1), mean_X2=np.ones(4), se_X2=np.full(4, 0.1), mean_X=np.ones(4),
        se_X=np.full(4, 0.1), k_hat=np.array([-np.inf, 0.2, 0.2, 0.2]), n_nodes=4,
    )  # fmt: skip
    base.update(kw)
    return sc.trust_status(**base)


def test_trust_rule_truth_table():
    """The rule on constructed statistics: each test that fails makes the step unreliable."""
    lim = _tail.khat_limit(1000)  # 0.667
    # no exact value, light tail: diagnosed everywhere (k_hat = -inf: no tail at all)
    t = _status()
    assert list(t["d2"]) == ["diagnosed"] * 4 and list(t["X"]) == ["diagnosed"] * 4
    # no exact value, heavy tail at step 2 (X's tail is half as heavy: still quiet there)
    t = _status(k_hat=np.array([0.1, 0.2, lim + 0.05, 2 * lim + 0.1]))
    assert list(t["d2"]) == ["diagnosed", "diagnosed", "unreliable", "unreliable"]
    assert list(t["X2"]) == list(t["d2"])
    assert list(t["X"]) == ["diagnosed", "diagnosed", "diagnosed", "unreliable"]
    # no fit (NaN k_hat) and nothing else: unreliable; a non-finite path: unreliable
    t = _status(k_hat=np.array([np.nan, 0.1, 0.1, 0.1]), n_finite=np.array([1000, 999, 1000, 1000]))
    assert list(t["d2"]) == ["unreliable", "unreliable", "diagnosed", "diagnosed"]
    # exact known: agreement -> checked, |z| > 3 -> unreliable, z NaN (exact beyond float64)
    # -> judged by the tail alone; a heavy tail fails a step whose z agrees
    ex = np.ones(4)
    z = np.array([0.0, 3.5, np.nan, 1.0])
    t = _status(exact_d2=ex, z=z, k_hat=np.array([0.1, 0.1, 0.1, lim + 0.1]))
    assert list(t["d2"]) == ["checked", "unreliable", "diagnosed", "unreliable"]
    # E[X^2] must meet the exact bracket [m / N, 2 m] within 3 se
    t = _status(exact_d2=ex, z=np.zeros(4), mean_X2=np.array([1.0, 0.25 - 0.31, 2.29, 2.31]))
    assert list(t["X2"]) == ["checked", "unreliable", "checked", "unreliable"]
    # guided: the wider limit on z
    t = _status(estimator="guided", exact_d2=ex, z=np.array([0.0, 4.0, 4.6, 0.0]))
    assert list(t["d2"]) == ["checked", "checked", "unreliable", "checked"]
    assert sc.first_unreliable(t) == 2 and sc.first_unreliable(_status()) is None


def _sim(tau, **kw):
    base = dict(paths=2000, steps=40, seed=5, progress=False, estimator="plain")
    base.update(kw)
    return jc.simulate(jc.IIDModel(jc.paper4(), 0.5), tau, X0, **base)


def test_exact_known_and_violated():
    """Plain Monte Carlo at tau = 1.14 (mean-square divergent), 2000 paths, 40 steps: the
    estimate drifts below the exact value; those steps are unreliable, the first one named in
    one warning with the suggestion, and no step that disagrees with the exact value is
    reported as checked."""
    r = _sim(1.14)
    assert r.trust_d2[0] == "checked"
    bad = np.abs(r.z_d2) > sc.Z_PLAIN
    assert bad.any()
    assert np.all(r.trust_d2[bad] == "unreliable")
    assert r.first_untrusted_step is not None and r.first_untrusted_step <= np.argmax(bad)
    warns = [w for w in r.warnings if w.startswith("trust:")]
    assert len(warns) == 1 and f"from step {r.first_untrusted_step} on" in warns[0]
    assert "guided" in warns[0]


def test_exact_unknown_and_heavy_tailed():
    """The same run without the exact value: nothing compares it, the tail diagnostic flags the
    late steps (the relative variance of ||d(k)||^2 grows geometrically there)."""
    r = _sim(1.14, exact="off")
    assert r.exact_d2 is None and r.z_d2 is None
    assert set(r.trust_d2) <= {"diagnosed", "unreliable"}
    assert r.first_untrusted_step is not None
    assert np.mean(r.trust_d2[30:] == "unreliable") >= 0.8
    assert np.all(r.k_hat[r.trust_d2 == "unreliable"] > _tail.khat_limit(2000))


def test_exact_unknown_and_light_tailed():
    """A small step (tau = 0.3) and few steps: light tails, every step diagnosed."""
    r = _sim(0.3, exact="off", steps=8, paths=20000)
    assert list(r.trust_d2) == ["diagnosed"] * 9, (r.k_hat, r.trust_d2)
    assert r.first_untrusted_step is None
    assert not [w for w in r.warnings if w.startswith("trust:")]


def test_a_run_nothing_checked_is_not_trusted():
    """Without the exact value and with too few paths for the tail fit, nothing checks the
    error bars: first_untrusted_step is not None (the rule the README states)."""
    r = _sim(1.0, exact="off", paths=8, steps=5)
    assert list(r.trust_d2) == ["unreliable"] * 6 and r.first_untrusted_step == 0
    assert any("nothing checked it" in w for w in r.warnings)


def test_markov_fallback_run_is_not_silently_trusted():
    """A Markov run where auto falls back to plain Monte Carlo without the exact column: its
    steps are diagnosed or unreliable, never checked, and the result says which."""
    m = jc.MarkovModel(jc.cycle(16), p=0.3, q=0.8)
    r = jc.simulate(m, 1.2, np.arange(16.0), paths=2000, steps=30, progress=False,
                    estimator="plain")  # fmt: skip
    assert r.estimator == "plain" and r.exact_d2 is None
    assert r.trust_d2 is not None and "checked" not in set(r.trust_d2)


def test_trust_columns_in_json_csv_and_the_table():
    r = _sim(1.14, steps=12)
    doc = r.to_dict()
    fields = {f["name"]: f["type"] for f in doc["schema"]["fields"]}
    assert fields["trust_d2"] == "string" and fields["k_hat"] == "number"
    back = jc.SimulationResult.from_dict(doc)
    assert list(back.trust_d2) == list(r.trust_d2)
    assert (
        np.array_equal(back.k_hat, r.k_hat) and back.first_untrusted_step == r.first_untrusted_step
    )
    header, first = r.to_csv().splitlines()[:2]
    assert "trust_d2" in header.split(",") and "checked" in first.split(",")
    from jaxcons._cli.simulate import format_table

    table = format_table(r)
    assert "trust_d2" in table and "k_hat" in table


# ------------------------------------------------------------------ frac_below_eps
def _exact_below(tau, K, eps):
    """P(X(k) <= eps), k = 0..K, on paper4 with q = 0.5 by enumerating all 16^K mode
    sequences (float64, the exact-copy update of the engine)."""
    g = jc.paper4()
    W = []
    for b in itertools.product([0, 1], repeat=g.num_edges):
        L = np.zeros((4, 4))
        for on, (j, i) in zip(b, g.edges, strict=True):
            if on:
                L[i, i] += 1.0
                L[i, j] -= 1.0
        W.append(np.eye(4) - tau * L)
    W = np.asarray(W)
    x = np.asarray(X0)[None, :]
    out = []
    for k in range(K + 1):
        X = x.max(1) - x.min(1)
        out.append(np.mean(X <= eps))
        if k < K:
            x = np.einsum("mij,pj->pmi", W, x).reshape(-1, 4)
    return np.asarray(out)


def test_frac_below_eps_guided_is_a_probability_with_honest_error_bars():
    """Guided estimator, paper4 at tau = 1 (exact copies: X(k) = 0 with positive probability)
    and tau = 1.3: in [0, 1], and its 95% interval covers the exact probability (enumerated)
    in at least 90% of 200 independent groups of 256 paths at every step k = 1..4."""
    K, R, n = 4, 200, 256
    for tau in (1.0, 1.3):
        model = jc.IIDModel(jc.paper4(), 0.5)
        tab = guided_tables(model, tau, K, x0=np.asarray(X0))
        est = G.GuidedEstimator.build(model, tab, x0=np.asarray(X0), dtype=jnp.float64)
        obs, *_ = GH.run_tile(est, 3, R * n)
        truth = _exact_below(tau, K, est.eps)
        a = obs["above"].reshape(K + 1, R, n)
        frac = np.clip(1.0 - a.mean(2), 0.0, 1.0)
        se = a.std(2, ddof=1) / np.sqrt(n)
        cover = (np.abs(frac - truth[:, None]) <= 1.96 * se + 1e-12).mean(1)
        assert np.all((frac >= 0) & (frac <= 1))
        assert np.all(cover[1:] >= 0.9), (tau, cover, truth)
        if tau == 1.0:
            assert truth[2:].max() > 0.05  # the test covers probabilities away from 0


def test_frac_below_eps_through_simulate_both_estimators():
    """Through simulate: in [0, 1] with a standard error, and within 4 se of the exact value,
    for both estimators; a run whose every path overflows has frac_below_eps = 0 (a non-finite
    path is never within eps)."""
    truth = _exact_below(1.0, 4, 1e-6)
    for est in ("plain", "guided"):
        r = jc.simulate(
            jc.IIDModel(jc.paper4(), 0.5), 1.0, X0, paths=4000, steps=4, seed=2,
            progress=False, estimator=est, dtype=jnp.float64,
        )  # fmt: skip
        assert r.se_frac_below_eps is not None
        assert np.all((r.frac_below_eps >= 0) & (r.frac_below_eps <= 1))
        assert np.all(np.abs(r.frac_below_eps - truth) <= 4 * r.se_frac_below_eps + 1e-12), est
    for est in ("plain", "guided"):
        with np.errstate(over="ignore", invalid="ignore"):  # the guided tables overflow too
            r = jc.simulate(
                jc.IIDModel(jc.paper4(), 0.5), 1e30, X0, paths=600, steps=12, seed=2,
                progress=False, estimator=est,
            )  # fmt: skip
        gone = r.n_finite == 0
        assert gone.any() and np.all(r.frac_below_eps[gone] == 0.0), est


def test_effective_eps_and_kernel_independence():
    """eps is raised to EPS_ULPS units of the dtype's last place at the states' magnitude, so
    float32 runs of the native kernel and the XLA program (which round differently) agree on
    frac_below_eps within its standard error."""
    assert effective_eps(1e-6, np.float64, "fixed", X0) == 1e-6
    assert effective_eps(1e-6, np.float32, "fixed", X0) == pytest.approx(
        EPS_ULPS * np.finfo(np.float32).eps * 5.0
    )
    assert effective_eps(0.5, np.float32, "normal", None) == 0.5
    from jaxcons import _native

    if not _native.available():
        pytest.skip("native kernel not built")
    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=20000, steps=80, seed=7, progress=False, estimator="plain")
    a = jc.simulate(m, 0.6, X0, kernel="xla", **kw)
    b = jc.simulate(m, 0.6, X0, kernel="native", **kw)
    assert a.metadata["eps"] == b.metadata["eps"] > 1e-6 and a.metadata["eps_requested"] == 1e-6
    diff = np.abs(a.frac_below_eps - b.frac_below_eps)
    assert diff.max() <= a.se_frac_below_eps.max(), diff.max()
    assert a.frac_below_eps[-1] > 0.05  # the threshold is reached by many paths


def test_z_is_nan_where_the_exact_moments_leave_float64():
    """tau = 1e30: the exact moments overflow; z_d2 is NaN there (not -0.0), with a note."""
    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5), 1e30, X0, paths=600, steps=12, progress=False,
        estimator="plain", dtype=jnp.float64,
    )  # fmt: skip
    assert r.exact_d2 is not None
    beyond = ~np.isfinite(r.exact_d2) | np.isposinf(r.se_d2)
    assert beyond.any() and np.all(np.isnan(r.z_d2[beyond]))
    assert not np.any((r.z_d2 == 0) & np.signbit(r.z_d2))
    assert any("beyond float64" in w for w in r.warnings)
    assert math.isnan(float(sc.z_scores([1.0], [0.1], [np.inf])[0]))
    assert math.isnan(float(sc.z_scores([1e300], [np.inf], [2e300])[0]))  # se overflowed
    assert math.isnan(float(sc.z_scores([1.0], [0.1], [0.0])[0]))
    assert float(sc.z_scores([0.0], [0.0], [0.0])[0]) == 0.0


def test_guided_warning_asks_for_a_report_only_when_the_weights_fail():
    """A guided step flagged by the tail diagnostic alone (few paths) asks for more paths; one
    whose estimate disagrees with the exact value asks for a report (the weights are exact, so
    a disagreement beyond Z_GUIDED is a defect)."""
    import dataclasses

    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5), 1.0, X0, paths=64, steps=6, seed=3, progress=False,
        estimator="guided",
    )  # fmt: skip
    K = len(r.mean_d2)
    unrel = {q: np.array(["unreliable"] * K) for q in ("d2", "X2", "X")}
    heavy = dataclasses.replace(r, k_hat=np.full(K, 5.0))
    w = sc.trust_warning(heavy, unrel, 2, z=np.zeros(K))
    assert "heavy tail" in w and "more paths" in w and "report" not in w
    w = sc.trust_warning(heavy, unrel, 2, z=np.full(K, 10.0 * sc.Z_GUIDED))
    assert "disagrees with the exact value" in w and "please report" in w
    # the same disagreement where some paths overflowed: the overflow explains it
    few = dataclasses.replace(r, n_finite=np.where(np.arange(K) >= 2, r.paths - 5, r.paths))
    w = sc.trust_warning(few, unrel, 2, z=np.full(K, 10.0 * sc.Z_GUIDED))
    assert "non-finite" in w and "overflow" in w and "report" not in w


def test_underflowing_exact_values_and_error_bars_are_not_checks():
    """An exact E||d||^2 below float64's normal range (subnormal) is not compared with an
    estimate that reads 0 there, and one below sqrt(tiny) has a sample variance that underflows:
    z is NaN at such steps, never 0 or a spurious disagreement."""
    tiny = np.finfo(np.float64).tiny
    assert math.isnan(float(sc.z_scores([0.0], [0.0], [1e-319])[0]))  # subnormal exact, 0 read
    assert math.isnan(float(sc.z_scores([0.99e-160], [0.0], [1e-160])[0]))  # se underflowed
    assert float(sc.z_scores([1.0e-150], [1e-152], [1.0e-150])[0]) == 0.0  # still comparable
    assert sc.se_underflows(np.array([0.0, 1e-160, math.sqrt(tiny) * 2])).tolist() == [
        False, True, False,
    ]  # fmt: skip


def test_all_zero_contributions_are_not_a_light_tail():
    """Every path at 0 gives no tail fit (NaN, not -inf): where the truth is positive that is a
    rare-event estimate. Where the truth is 0 too (consensus), the step is checked."""
    m = 20
    assert math.isnan(_tail.khat_of_top(np.zeros(m + 1), m))
    assert math.isnan(float(_tail.khat_rows(np.zeros((1, m + 1)), m)[0]))
    assert _tail.khat_of_top(np.full(m + 1, 3.0), m) == -math.inf
    z4 = np.zeros(4)
    nan4 = np.full(4, np.nan)
    # truth 0 and every path 0: checked; truth positive and every path 0, no z: unreliable
    t = _status(mean_d2=z4, se_d2=z4, k_hat=nan4, exact_d2=z4, z=z4)
    assert list(t["d2"]) == ["checked"] * 4
    t = _status(mean_d2=z4, se_d2=z4, k_hat=nan4, exact_d2=np.full(4, 1e-319), z=nan4)
    assert list(t["d2"]) == ["unreliable"] * 4
    # a consensus x0 through simulate: every step checked
    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5), 1.0, [2.0] * 4, paths=256, steps=5, progress=False,
        estimator="plain",
    )  # fmt: skip
    assert list(r.trust_d2) == ["checked"] * 6 and r.first_untrusted_step is None


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("kernel", ["xla", "native"])
def test_consensus_x0_whose_mean_rounds_is_exactly_zero(dtype, kernel):
    """Three entries 0.1: their float64 mean is 0.1 + 2^-56, not 0.1, so `x - mean(x)` is a
    tiny nonzero while the state is a consensus state (`L x = 0` exactly, it never moves):
    every moment is 0, exact and estimated, and nothing warns."""
    if kernel == "native" and not jc.native_status().available:
        pytest.skip("native kernel not built")
    x0 = [0.1] * 3
    assert np.mean(x0) != 0.1  # the case this test is about
    model = jc.IIDModel(jc.cycle(3), 0.5)
    ex = jc.exact_second_moments(model, 1.0, x0, steps=4)
    assert np.all(np.asarray(ex.d2) == 0.0)
    r = jc.simulate(
        model, 1.0, x0, paths=256, steps=4, progress=False, estimator="plain", dtype=dtype,
        kernel=kernel, exact="on",
    )  # fmt: skip
    assert np.all(r.mean_d2 == 0.0) and np.all(r.exact_d2 == 0.0)
    assert np.all(np.asarray(r.se_d2_exact) == 0.0)
    assert list(r.trust_d2) == ["checked"] * 5 and r.first_untrusted_step is None
    assert [w for w in r.warnings if not w.startswith("estimator:")] == []
