"""The self-check: exact moments, the exact fourth moment, z-scores and the untrusted step."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons import _selfcheck as sc

TRI = jc.Graph(3, [(0, 1), (1, 2), (2, 0)], weights=[1.0, 0.7, 1.3])
Q3 = np.array([0.3, 0.6, 0.8])
SCHED = jc.Schedule([0.7, 1.3])


def _modes(E):
    return np.array(list(itertools.product([0, 1], repeat=E)), dtype=np.int64)


def _pi(p, q):
    out = np.ones((1, 1))
    for pe, qe in zip(p, q, strict=True):
        out = np.kron(out, np.array([[1 - qe, qe], [pe, 1 - pe]]))
    return out


def _brute_moments(model, x0, K):
    """E||d(k)||^2 and E||d(k)||^4 by enumeration of every mode sequence (numpy only)."""
    g = model.graph
    E = g.num_edges
    modes = _modes(E)
    Le = edge_laplacians_np(g)
    s = np.asarray(SCHED.step_sizes(K), float)
    if model.kind == "iid":
        pm = np.prod(np.where(modes == 1, np.asarray(model.q), 1 - np.asarray(model.q)), 1)
    else:
        Pi = _pi(np.asarray(model.p), np.asarray(model.q))
        on = np.asarray(model.initial_on_prob())
        mu = np.prod(np.where(modes == 1, on, 1 - on), 1)
    m2, m4 = np.zeros(K + 1), np.zeros(K + 1)
    for seq in itertools.product(range(1 << E), repeat=K):
        x = np.asarray(x0, float)
        if model.kind == "iid":
            P = np.prod(pm[list(seq)])
        else:
            P = mu[seq[0]] * np.prod([Pi[a, b] for a, b in itertools.pairwise(seq)])
        for k in range(K + 1):
            d2 = np.sum((x - x.mean()) ** 2)
            m2[k] += P * d2
            m4[k] += P * d2 * d2
            if k < K:
                x = (np.eye(g.n) - s[k] * np.tensordot(modes[seq[k]], Le, 1)) @ x
    return m2, m4


@pytest.mark.parametrize("kind", ["iid", "markov"])
def test_exact_fourth_moment_matches_enumeration(kind):
    model = (
        jc.IIDModel(TRI, Q3)
        if kind == "iid"
        else jc.MarkovModel(TRI, p=[0.6, 0.3, 0.5], q=[0.9, 0.4, 0.7])
    )
    x0 = np.array([1.0, -2.0, 0.5])
    K = 3
    m2, m4 = _brute_moments(model, x0, K)
    np.testing.assert_allclose(sc.exact_fourth_moment(model, SCHED, K, x0=x0), m4, rtol=1e-11)
    ex, note = sc.exact_moments(model, SCHED, K, x_init="fixed", x0=x0, exact="on")
    assert note is None
    np.testing.assert_allclose(ex, m2, rtol=1e-11)
    np.testing.assert_allclose(ex, jc.exact_second_moments(model, SCHED, x0, K).d2, rtol=1e-12)


@pytest.mark.parametrize("x_init", ["normal", "uniform"])
def test_exact_fourth_moment_random_initial_state(x_init):
    """Product Gauss quadrature is exact for the degree-4 polynomial x0 -> E||d(k)||^4."""
    model = jc.IIDModel(TRI, Q3)
    K = 3
    if x_init == "normal":
        z, w = np.polynomial.hermite_e.hermegauss(4)
        w = w / w.sum()
    else:
        z, w = np.polynomial.legendre.leggauss(4)
        z, w = (z + 1) / 2, w / 2
    ref = np.zeros(K + 1)
    ref2 = np.zeros(K + 1)
    for idx in itertools.product(range(4), repeat=3):
        x0 = z[list(idx)]
        wt = np.prod(w[list(idx)])
        ref += wt * sc.exact_fourth_moment(model, SCHED, K, x0=x0)
        ref2 += wt * jc.exact_second_moments(model, SCHED, x0, K).d2
    np.testing.assert_allclose(
        sc.exact_fourth_moment(model, SCHED, K, x_init=x_init), ref, rtol=1e-10
    )
    ex, _ = sc.exact_moments(model, SCHED, K, x_init=x_init, x0=None, exact="on")
    np.testing.assert_allclose(ex, ref2, rtol=1e-10)


@pytest.mark.parametrize("kind", ["iid", "markov"])
def test_exact_fourth_moment_in_batches_of_modes(kind, monkeypatch):
    """The modes are processed in batches: batches of 3 of the 8 modes (3, 3, 2) give the
    enumeration's values too, also with an always-on edge (i.i.d.: modes of zero probability
    are skipped)."""
    model = (
        jc.IIDModel(TRI, [0.3, 1.0, 0.8])
        if kind == "iid"
        else jc.MarkovModel(TRI, p=[0.6, 0.3, 0.5], q=[0.9, 0.4, 0.7])
    )
    x0 = np.array([1.0, -2.0, 0.5])
    K = 3
    _, m4 = _brute_moments(model, x0, K)
    monkeypatch.setattr(sc, "_FOURTH_BATCH_NUMBERS", 3 * 3**4)
    np.testing.assert_allclose(sc.exact_fourth_moment(model, SCHED, K, x0=x0), m4, rtol=1e-11)


def test_exact_auto_skips_a_costly_fourth_moment_with_a_note(monkeypatch):
    """Under exact='auto' the fourth moment (se_d2_exact) is left out, with a note, when its
    recursion would take more than AUTO_MAX_WORK operations; exact='on' computes it."""
    model = jc.IIDModel(TRI, Q3)
    x0 = np.array([1.0, -2.0, 0.5])
    kw = dict(paths=256, steps=5, seed=0, progress=False, estimator="plain")
    assert sc.fourth_work(model, 5) == 4 * 5 * 8 * 3**6
    monkeypatch.setattr(sc, "AUTO_MAX_WORK", sc.fourth_work(model, 5) - 1)
    auto = jc.simulate(model, 0.5, x0, **kw)
    assert auto.se_d2_exact is None and auto.exact_d2 is not None
    assert any("se_d2_exact not computed" in w for w in auto.warnings)
    on = jc.simulate(model, 0.5, x0, exact="on", **kw)
    assert on.se_d2_exact is not None
    assert not any("se_d2_exact not computed" in w for w in on.warnings)


def test_exact_auto_skips_costly_recursion_with_a_note():
    model = jc.MarkovModel(jc.complete(5), p=0.5, q=0.5)  # 20 edges: 2^20 * 25 numbers
    ex, note = sc.exact_moments(model, 1.0, 50, x_init="fixed", x0=np.arange(5.0), exact="auto")
    assert ex is None and "exact='on'" in note
    assert sc.exact_moments(model, 1.0, 50, x_init="fixed", x0=None, exact="off") == (None, None)
    with pytest.raises(jc.InputError, match="exact must be one of"):
        sc.exact_moments(model, 1.0, 5, x_init="fixed", x0=np.arange(5.0), exact="maybe")


def test_z_scores_and_first_untrusted_step():
    exact = np.array([4.0, 3.0, 2.0, 1.0, 0.5])
    mean = np.array([4.0, 3.1, 1.9, 0.2, 0.1])
    se = np.array([0.0, 0.1, 0.1, 0.1, 0.2])
    out = sc.check("plain", mean, se, exact)
    np.testing.assert_allclose(out["z_d2"], [0.0, 1.0, -1.0, -8.0, -2.0])
    assert out["first_untrusted_step"] == 3
    (msg,) = out["warnings"]
    assert "step 3" in msg and 'estimator="guided"' in msg and "--estimator guided" in msg
    assert sc.check("plain", exact, se, exact)["first_untrusted_step"] is None
    # a zero standard error with a wrong mean is untrusted
    assert sc.check("plain", mean, np.zeros(5), exact)["first_untrusted_step"] == 1
    g = sc.check("guided", mean, se, exact)
    assert g["first_untrusted_step"] == 3 and "self-check failed" in g["warnings"][0]


def test_plain_coverage_run_is_flagged_exactly_where_it_misses():
    """A coverage run of plain Monte Carlo (R = 200 groups of 500 paths, paper4, tau = 1.14,
    K = 40, simulated here in NumPy): the self-check flags every (group, step) whose interval
    misses the exact E||d||^2 by more than 3 se, and at most 10% of the others; the exact
    fourth moment shows the sample standard error understating the true one."""
    g = jc.paper4()
    model = jc.IIDModel(g, 0.5)
    K, R, n = 40, 200, 500
    x0 = np.array([5.0, 2.0, 1.0, 1.0])
    exact, _ = sc.exact_moments(model, 1.14, K, x_init="fixed", x0=x0, exact="on")
    rng = np.random.default_rng(7)
    Le = edge_laplacians_np(g)
    x = np.repeat(x0[:, None], R * n, 1)
    d2 = np.empty((K + 1, R * n))
    for k in range(K + 1):
        d2[k] = ((x - x.mean(0)) ** 2).sum(0)
        b = rng.random((g.num_edges, R * n)) < 0.5
        x = x - 1.14 * np.einsum("eij,jt,et->it", Le, x, b)
    grp = d2.reshape(K + 1, R, n)
    mean = grp.mean(2)
    se = grp.std(2, ddof=1) / np.sqrt(n)
    flagged = np.zeros((R, K + 1), bool)
    for r in range(R):
        z = sc.check("plain", mean[:, r], se[:, r], exact)["z_d2"]
        flagged[r] = np.abs(z) > sc.Z_PLAIN
    miss = (np.abs(mean - exact[:, None]) > 3 * se).T
    assert np.all(flagged[miss])
    assert np.mean(flagged[~miss]) <= 0.10
    assert miss[:, K].mean() > 0.3  # the plain error bar does fail at k = 40
    m4 = sc.exact_fourth_moment(model, 1.14, K, x0=x0)
    se_true = np.sqrt((m4 - exact**2) / n)
    assert np.median(se_true[K] / se[K]) > 3


def _brute_variance(graph, q, tau, x0, K):
    """Var ||d(k)||^2 by enumeration of every edge sequence, centred (no cancellation)."""
    E = graph.num_edges
    modes = _modes(E)
    Le = edge_laplacians_np(graph)
    pm = np.prod(np.where(modes == 1, q, 1 - q), 1)
    out = np.zeros(K + 1)
    for k in range(K + 1):
        vals, probs = [], []
        for seq in itertools.product(range(1 << E), repeat=k):
            x = np.asarray(x0, float)
            for m in seq:
                x = (np.eye(graph.n) - tau * np.tensordot(modes[m], Le, 1)) @ x
            vals.append(np.sum((x - x.mean()) ** 2))
            probs.append(np.prod(pm[list(seq)]))
        v, p = np.array(vals), np.array(probs)
        mean = np.dot(p, v)
        out[k] = np.dot(p, (v - mean) ** 2)
    return out


@pytest.mark.parametrize("tau", [1e-7, 0.5])
def test_exact_standard_error_is_right_or_nan(tau):
    """`se_d2_exact` is `sqrt((E||d||^4 - m^2) / n)`: at tau = 1e-7 the variance is far below
    either term and the difference is cancellation (it read 10% high at k = 2): NaN there, and
    where it is given it matches the centred enumeration."""
    g, q, x0, n = jc.paper4(), np.full(4, 0.5), [5.3, 2.1, -1.7, 1.0], 1000
    r = jc.simulate(
        jc.IIDModel(g, q), tau, x0, paths=n, steps=2, estimator="plain", progress=False,
        exact="on", dtype="float64",
    )  # fmt: skip
    ref = np.sqrt(_brute_variance(g, q, tau, x0, 2) / n)
    se = np.asarray(r.se_d2_exact)
    assert se[0] == 0.0
    given = np.isfinite(se)
    np.testing.assert_allclose(se[given], ref[given], rtol=1e-6)
    if tau == 0.5:
        assert given.all()
    assert not any("understates" in w for w in r.warnings)


def test_deterministic_run_has_zero_exact_standard_error():
    """q = 1: every path is the same, the true standard error is 0 (rounding gave 1e-8 and a
    warning that the sample standard error, 0, understates it 'by infx')."""
    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 1.0), 0.6, [5.3, 2.1, -1.7, 1.0], paths=1000, steps=2,
        estimator="plain", progress=False, dtype="float64", exact="on",
    )  # fmt: skip
    assert np.all(np.asarray(r.se_d2_exact) == 0.0)
    assert r.warnings == ()


@pytest.mark.parametrize("dtype, advice", [("float32", "float64 states reach further"),
                                           ("float64", "no state dtype resolves it")])  # fmt: skip
def test_trust_warning_names_the_states_rounding(dtype, advice):
    """A disagreement where E||d(k)||^2 has decayed to the states' resolution is their rounding,
    not the estimator: the warning says so (a guided run said "please report this run")."""
    from types import SimpleNamespace

    K = 4
    exact = np.array([1.0, 1e-3, 1e-20, 1e-40, 1e-60])
    res = SimpleNamespace(
        paths=1000, n_finite=np.full(K + 1, 1000), k_hat=np.zeros(K + 1), estimator="guided",
        mean_d2=exact * 1.1, exact_d2=exact, metadata={"dtype": dtype},
    )  # fmt: skip
    trust = {q: ["unreliable"] * (K + 1) for q in ("d2", "X2", "X")}
    z = np.full(K + 1, 9.0)
    k = 3 if dtype == "float64" else 2
    text = sc.trust_warning(res, trust, k, z)
    assert advice in text and "please report" not in text
    assert "please report" in sc.trust_warning(res, trust, 1, z)  # d(1) is well resolved
