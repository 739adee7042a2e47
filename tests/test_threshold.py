"""Thresholds tau_dagger / tilde_tau_dagger: closed forms, brute force, methods, derivatives."""

from __future__ import annotations

import itertools
import json
import os
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import subgraphs, zoo
from test_spectral import bf_markov_matrix, bf_rho_iid, bf_rho_markov

import jaxcons as jc


def test_paper_example_and_closed_forms():
    # paper4 q = 0.5 -> 1.06886 (the paper rounds to 1.07); cycle:3 q = 0.6 -> 15/13
    assert abs(jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5)).tau - 1.06886) < 1e-5
    assert abs(jc.tau_dagger(jc.IIDModel(jc.cycle(3), 0.6)).tau - 15 / 13) < 1e-12
    # Markov cycle:3 p = 0.6, q = 0.9 -> 1.0531 (Figure 6's caption values)
    r = jc.tau_dagger(jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9))  # tilde_tau_dagger
    assert abs(r.tau - 1.0531) < 5e-5 and r.method == "newton" and r.monotone
    # rho(1.07) > 1 on paper4: tau = 1.07 diverges (docs/theory/errata.md)
    assert jc.spectral_radius(jc.IIDModel(jc.paper4(), 0.5), 1.07).rho > 1.002


@pytest.mark.parametrize(
    "name", ["paper4", "cycle3", "cycle4", "cycle5", "complete3", "complete4", "path4"]
)
def test_iid_threshold_brute_force_and_methods_agree(name):
    g = zoo()[name]
    rng = np.random.default_rng(len(name) + 1)
    q = rng.uniform(0.3, 0.9, g.num_edges)
    g = g.with_weights(rng.uniform(0.5, 1.5, g.num_edges))
    m = jc.IIDModel(g, q)
    ge = jc.tau_dagger(m, method="geneig")
    bi = jc.tau_dagger(m, method="bisect", tol=1e-12)
    br = jc.tau_dagger(m, method="brent", tol=1e-12)
    assert abs(ge.tau - bi.tau) < 1e-9 and abs(ge.tau - br.tau) < 1e-9
    assert br.evaluations < bi.evaluations
    # brute-force enumeration of the 2^E subgraphs on both sides of the threshold
    t = ge.tau
    assert bf_rho_iid(g, q, t * (1 - 1e-7)) < 1 < bf_rho_iid(g, q, t * (1 + 1e-7))
    lo, hi = ge.bracket
    assert lo < ge.tau < hi and ge.rho_at_bracket[0] < 1 <= ge.rho_at_bracket[1]
    assert bi.rho_at_bracket[0] < 1 <= bi.rho_at_bracket[1] and bi.monotone


@pytest.mark.parametrize(
    "name,p,q",
    [("paper4", 0.6, 0.9), ("cycle3", 0.3, 0.5), ("cycle4", 0.6, 0.9), ("complete3", 0.5, 0.4)],
)
def test_markov_threshold_brute_force(name, p, q):
    g = zoo()[name]
    rng = np.random.default_rng(3)
    qe = np.clip(q + 0.1 * rng.standard_normal(g.num_edges), 0.1, 0.95)
    m = jc.MarkovModel(g, p, qe)
    br = jc.tau_dagger(m, tol=1e-12)
    bi = jc.tau_dagger(m, method="bisect", tol=1e-12, scan=0)
    assert abs(br.tau - bi.tau) < 1e-9 and br.evaluations < bi.evaluations
    t = br.tau
    assert bf_rho_markov(g, p, qe, t * (1 - 1e-7)) < 1 < bf_rho_markov(g, p, qe, t * (1 + 1e-7))


def test_markov_memoryless_gives_the_iid_threshold():
    g = jc.paper4()
    q = np.array([0.3, 0.5, 0.6, 0.8])
    a = jc.tau_dagger(jc.MarkovModel(g, 1 - q, q), tol=1e-12).tau
    b = jc.tau_dagger(jc.IIDModel(g, q)).tau
    assert abs(a - b) < 1e-9


def test_cycle_matrix_free_geneig_against_brent_and_dense_rho():
    # N = 20: the state has 400 numbers, so both methods run matrix-free (Arnoldi)
    m = jc.IIDModel(jc.cycle(20), 0.6)
    ge = jc.tau_dagger(m, method="geneig")
    ar = jc.tau_dagger(m, method="brent", tol=1e-12, scan=0)
    assert ge.radius_method == "arnoldi" and ar.radius_method == "arnoldi"
    assert abs(ge.tau - ar.tau) < 1e-9
    lo = jc.spectral_radius(m, ge.tau * (1 - 1e-7), method="dense").rho
    hi = jc.spectral_radius(m, ge.tau * (1 + 1e-7), method="dense").rho
    assert lo < 1 < hi


def test_spanning_tree_required_and_bad_options():
    g = jc.Graph(3, [(0, 1), (2, 1)])
    with pytest.raises(jc.SpanningTreeError, match=r"\[2\]|\[0\]"):
        jc.tau_dagger(jc.IIDModel(g, 0.5))
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.raises(jc.InputError, match="method must be one of"):
        jc.tau_dagger(m, method="secant")
    with pytest.raises(jc.InputError, match="tol"):
        jc.tau_dagger(m, tol=0.5)
    with pytest.raises(jc.InputError, match="does not straddle"):
        jc.tau_dagger(m, method="bisect", bracket=(0.1, 0.2))
    # the Markov eigenproblem is dense: refused past its size, naming it
    with pytest.raises(jc.InputError, match=r"2\^\|E\| \(N-1\)\^2 = 12544"):
        jc.tau_dagger(jc.MarkovModel(jc.cycle(8), 0.5, 0.5), method="geneig")


def test_float64_policy():
    # the cycle closed form tau_dagger = N / (N - 1 + q) (an independent truth; q = 0.625 is
    # exact in float32): host-side results are float64 whatever the x64 flag says
    with jax.enable_x64(False):
        m = jc.IIDModel(jc.cycle(5), 0.625)
        assert abs(jc.tau_dagger(m).tau - 5 / 4.625) < 1e-12
        assert abs(jc.tau_dagger(m, method="brent", tol=1e-13).tau - 5 / 4.625) < 1e-12
        with pytest.raises(jc.Float64RequiredError, match="enable_x64"):
            jc.tau_dagger_value(m)


@pytest.mark.parametrize("n", [4, 7, 12])
def test_cycle_closed_form_every_method(n):
    # tau_dagger(cycle(N), q) = N / (N - 1 + q): geneig (dense for N = 4, 7; Arnoldi for 12),
    # Brent and bisection
    q = 0.35
    m = jc.IIDModel(jc.cycle(n), q)
    for method in ("geneig", "brent", "bisect") if n < 12 else ("geneig",):
        assert abs(jc.tau_dagger(m, method=method, tol=1e-12, scan=0).tau - n / (n - 1 + q)) < 1e-9


@pytest.mark.parametrize("q", [1e-6, 1e-10, 1e-15, 1e-300])
def test_small_q_threshold_is_right_or_refused(q):
    # cycle closed form N / (N - 1 + q) -> N / (N - 1) as q -> 0; before the rescaling geneig
    # gave 1/0 at q = 1e-300 and "verification failed" at 1e-6 .. 1e-15
    r = jc.tau_dagger(jc.IIDModel(jc.cycle(5), q))
    assert abs(r.tau - 5 / (4 + q)) < 1e-9
    # paper4: the limit 1.3944487245... (the value at q = 1e-3 by Brent, an independent method,
    # is within O(q) of it)
    r = jc.tau_dagger(jc.IIDModel(jc.paper4(), q))
    ref = jc.tau_dagger(jc.IIDModel(jc.paper4(), 1e-3), method="brent", tol=1e-13).tau
    assert abs(r.tau - ref) < 2e-3 and abs(r.tau - 1.3944487245) < 1e-6 + 2 * q


def _paper4_T(tau, q, w):
    """The matrix of T_tau on paper4 by enumeration (independent of the library)."""
    g = jc.paper4()
    n = g.n
    J = np.eye(n) - 1.0 / n
    T = np.zeros((n * n, n * n))
    for bits in itertools.product([0, 1], repeat=g.num_edges):
        pr = np.prod([qq if b else 1 - qq for b, qq in zip(bits, q, strict=True)])
        L = np.zeros((n, n))
        for b, ww, (j, i) in zip(bits, w, g.edges, strict=True):
            if b:
                L[i, i] += ww
                L[i, j] -= ww
        W = np.eye(n) - tau * L
        T += pr * np.kron(W, W)
    return T @ np.kron(J, J)


def _near_zero_limit(kind, edge=0):
    """tau_dagger as one edge's q (or weight) tends to 0 on paper4, from first-order
    perturbation theory: the edge is its node's only link, so at 0 the operator has the
    eigenvalue 1 (the offset between the two parts that no longer reach each other), and for a
    small eps it is 1 + eps h(tau) with h(tau) = <l, D r> / <l, r> (l, r its left and right
    eigenvectors, D the derivative of T in eps, exact: T is affine in q and quadratic in the
    weight). The threshold tends to the root of h or to the threshold of the rest of the
    network (the other eigenvalues of the operator at 0), whichever comes first."""
    from scipy.optimize import brentq

    def T(tau, e):
        small = [e if i == edge else v for i, v in enumerate([0.5] * 4)]
        if kind == "q":
            return _paper4_T(tau, small, [1.0] * 4)
        return _paper4_T(tau, [0.5] * 4, [e if i == edge else 1.0 for i in range(4)])

    def h(tau):
        T0 = T(tau, 0.0)
        D = T(tau, 1.0) - T0 if kind == "q" else (T(tau, 1.0) - T(tau, -1.0)) / 2.0
        ev, vl, vr = scipy.linalg.eig(T0, left=True, right=True)
        i = int(np.argmin(np.abs(ev - 1.0)))
        r, l = vr[:, i], vl[:, i]
        return float((np.vdot(l, D @ r) / np.vdot(l, r)).real)

    def rest(tau):  # the other eigenvalues: those of the followers' own network
        ev = np.linalg.eigvals(T(tau, 0.0))
        return float(np.delete(np.abs(ev), int(np.argmin(np.abs(ev - 1.0)))).max() - 1.0)

    grid = np.linspace(0.3, 3.0, 55)
    roots = []
    for fn in (h, rest):
        vals = [fn(t) for t in grid]
        i = next((k for k in range(len(grid) - 1) if vals[k] < 0 <= vals[k + 1]), None)
        if i is not None:
            roots.append(brentq(fn, grid[i], grid[i + 1], xtol=1e-14))
    return min(roots)


@pytest.mark.parametrize(
    "kind,edge,eps",
    [("q", 0, 1e-12), ("q", 0, 1e-6), ("q", 1, 1e-12), ("w", 0, 1e-9), ("w", 0, 1e-6)],
)
def test_threshold_with_an_edge_near_zero_brackets_the_truth(kind, edge, eps):
    """One edge (the only link into its node) with a q or a weight close to 0: rho(T_tau) - 1
    is of the order of eps near the root, so float64 resolves the threshold only so far. The
    bracket is the claim: it holds the truth (the eps -> 0 limit from perturbation theory,
    which the threshold approaches as O(eps); at eps = 1e-6 also the root of the enumerated
    rho, which float64 still resolves), and a bracket wider than tol says why in the note."""
    from scipy.optimize import brentq

    small = [eps if i == edge else 1.0 for i in range(4)]
    q = [v * 0.5 if v == 1.0 else v for v in small] if kind == "q" else [0.5] * 4
    w = [1.0] * 4 if kind == "q" else small
    r = jc.tau_dagger(jc.IIDModel(jc.paper4().with_weights(w), q))
    lo, hi = r.bracket
    assert 0 < lo <= r.tau <= hi
    limit = _near_zero_limit(kind, edge)
    if eps < 1e-8:  # the O(eps) shift is far inside the resolution
        assert lo <= limit <= hi, (limit, r.bracket)
    else:
        rho = lambda t: np.abs(np.linalg.eigvals(_paper4_T(t, q, w))).max() - 1.0  # noqa: E731
        ref = brentq(rho, limit - 1e-3, limit + 1e-3, xtol=1e-15)
        assert abs(ref - limit) < 100 * eps  # the reference is the perturbed root
        assert lo - 1e-10 <= ref <= hi + 1e-10 and abs(r.tau - ref) < 1e-8
    if hi - lo > 4 * 1e-10 * hi:
        assert "resolves the threshold only" in r.note


def test_root_at_the_end_of_the_first_bracket():
    """A memoryless chain (p + q = 1) is the i.i.d. model: on path:3 at q = 0.5 the threshold
    is 1, the first bracket's upper end, where rho is 1 to rounding (brent refused it when an
    iterative solve gave the other sign there on a second evaluation)."""
    iid = jc.tau_dagger(jc.IIDModel(jc.path(3), 0.5), method="brent", tol=1e-12).tau
    assert abs(iid - 1.0) < 1e-10
    for method in ("brent", "bisect", "newton"):
        r = jc.tau_dagger(jc.MarkovModel(jc.path(3), 0.5, 0.5), method=method)
        lo, hi = r.bracket
        assert lo <= 1.0 <= hi and hi - lo < 1e-8, (method, r.bracket)
        assert r.rho_at_bracket[0] < 1.0 < r.rho_at_bracket[1]


def test_markov_threshold_below_float64_resolution_is_refused():
    # recovery probability 1e-300: rho(T_tau) - 1 is rounding noise at every tau; the root
    # finders must say so instead of returning a root of the noise
    for method in ("newton", "brent", "bisect"):
        with pytest.raises(jc.SolverError, match="cannot be resolved in float64"):
            jc.tau_dagger(jc.MarkovModel(jc.paper4(), 0.5, 1e-300), method=method)


def test_unverifiable_threshold_is_an_error(monkeypatch):
    from jaxcons._spectral import threshold as thr

    # force the verification to see rho = 1 at both ends of the bracket on a large state: it
    # must refuse, not return the number with a note
    monkeypatch.setattr(thr, "_SHIFTED_DENSE_MAX", 0)
    with pytest.raises(jc.SolverError, match="could not be verified"):
        jc.tau_dagger(jc.IIDModel(jc.cycle(5), 1e-12), method="geneig", verify=True)


def test_solver_non_convergence_raises_or_is_marked(monkeypatch):
    # (on a cycle the start J is already the Perron vector; a random graph is not that kind)
    m = jc.IIDModel(jc.erdos_renyi(20, 0.3, 1), 0.6)
    for method in ("power", "arnoldi"):
        with pytest.raises(jc.SolverError, match="did not converge"):
            jc.spectral_radius(m, 1.0, method=method, maxiter=1)
    r = jc.spectral_radius(m, 1.0, method="power", maxiter=1, throw=False)
    assert r.converged is False and r.residual > 1e-12
    # the root finder inherits it: every rho of the Markov threshold by one power step
    from jaxcons._spectral import radius

    orig = radius.solve_radius
    monkeypatch.setattr(
        radius, "solve_radius", lambda *a, **k: orig(*a, **{**k, "maxiter": 1, "method": "power"})
    )
    m4 = jc.MarkovModel(jc.cycle(4), 0.6, 0.9)
    with pytest.raises(jc.SolverError, match="did not converge"):
        jc.tau_dagger(m4, method="brent")
    # under auto, a small mode space still has the quadratic eigenproblem (no eigen-solve of
    # rho in the root): the same threshold as without the failing solver, and the note says so
    r = jc.tau_dagger(m4)
    monkeypatch.undo()
    assert r.method == "geneig" and "failed its check" in r.note
    assert abs(r.tau - jc.tau_dagger(m4).tau) <= 1e-9 * r.tau


def test_spanning_tree_refused_by_every_mean_square_analysis():
    # 0 -> 1, 2 -> 3: no directed spanning tree; rho(T_1) is 1 up to rounding, not a verdict
    g = jc.Graph(4, [(0, 1), (2, 3)])
    m = jc.IIDModel(g, 0.5)
    calls = [
        lambda: jc.spectral_radius(m, 1.0),
        lambda: jc.tau_dagger(m),
        lambda: jc.tau_dagger(jc.MarkovModel(g, 0.5, 0.5)),
        lambda: jc.exact_second_moments(m, 1.0, [1.0, 0, 0, 0], 3),
        lambda: jc.threshold_gradient(m),
        lambda: jc.almost_sure_bounds(m),
        lambda: jc.classify(m, 1.0, lyapunov=False),
        lambda: jc.tau_as(m),
        lambda: jc.design_reliabilities(m, 1.0, steps=1),
    ]
    for call in calls:
        with pytest.raises(jc.SpanningTreeError, match="requires a directed spanning tree"):
            call()


def test_size_guard_refuses_before_the_work():
    import time

    t0 = time.perf_counter()
    with pytest.raises(jc.ProblemTooLargeError, match=r"8 \* 28 \* 100000\^2 bytes.*GiB"):
        jc.tau_dagger(jc.IIDModel(jc.cycle(100_000), 0.5), method="geneig")
    with pytest.raises(jc.ProblemTooLargeError, match="GiB"):
        jc.spectral_radius(jc.IIDModel(jc.cycle(100_000), 0.5), 1.0)
    assert time.perf_counter() - t0 < 30


# ------------------------------------------------------------------------------- derivatives
def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def _host_tau(model):
    return jc.tau_dagger(model, tol=1e-13, scan=0).tau


def _close(a, b, rel=1e-4):
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.abs(a - b) <= rel * np.maximum(np.abs(b), 1e-3)), (a, b)


@pytest.mark.float64
def test_gradient_scalar_and_per_edge_q_iid():
    g = jc.paper4().with_weights([1.0, 0.7, 1.3, 1.1])
    d = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(g, q)))(0.5)
    _close(d, _fd(lambda q: _host_tau(jc.IIDModel(g, q)), 0.5, 1e-5))
    q0 = np.array([0.4, 0.5, 0.6, 0.7])
    m = jc.IIDModel(g, q0)
    grads = eqx.filter_grad(jc.tau_dagger_value)(m)  # gradient w.r.t. every leaf: q and weights
    fd_q = [
        _fd(lambda h: _host_tau(jc.IIDModel(g, q0 + h * np.eye(4)[e])), 0.0, 1e-5) for e in range(4)
    ]
    _close(grads.q, fd_q)
    w0 = np.asarray(g.weights)
    fd_w = [
        _fd(lambda h: _host_tau(jc.IIDModel(g.with_weights(w0 + h * np.eye(4)[e]), q0)), 0.0, 1e-5)
        for e in range(4)
    ]
    _close(grads.graph.weights, fd_w)
    # per-node q (q_node maps to the edges into each node) and forward mode agree with reverse
    qn = jnp.array([0.5, 0.6, 0.7, 0.8])
    jf = jax.jacfwd(lambda qn: jc.tau_dagger_value(jc.IIDModel(g, q_node=qn)))(qn)
    jr = jax.grad(lambda qn: jc.tau_dagger_value(jc.IIDModel(g, q_node=qn)))(qn)
    np.testing.assert_allclose(jf, jr, rtol=1e-10, atol=1e-14)
    fd_n = [
        _fd(
            lambda h: _host_tau(jc.IIDModel(g, q_node=np.asarray(qn) + h * np.eye(4)[k])), 0.0, 1e-5
        )
        for k in range(4)
    ]
    _close(jr, fd_n)


@pytest.mark.float64
def test_gradient_markov_p_q_weights():
    g = jc.cycle(3).with_weights([1.0, 1.2, 0.8])
    p0, q0 = np.array([0.6, 0.5, 0.7]), np.array([0.9, 0.8, 0.85])
    m = jc.MarkovModel(g, p0, q0)
    grads = eqx.filter_grad(jc.tau_dagger_value)(m)
    for e in range(3):
        de = np.eye(3)[e]
        _close(grads.q[e], _fd(lambda h: _host_tau(jc.MarkovModel(g, p0, q0 + h * de)), 0.0, 1e-5))
        _close(grads.p[e], _fd(lambda h: _host_tau(jc.MarkovModel(g, p0 + h * de, q0)), 0.0, 1e-5))
        _close(
            grads.graph.weights[e],
            _fd(
                lambda h: _host_tau(
                    jc.MarkovModel(g.with_weights(np.asarray(g.weights) + h * de), p0, q0)
                ),
                0.0,
                1e-5,
            ),
        )

    # scalar p through a lambda building the model (q and the weights traced with it: the
    # derivative has the tangents of the one above, whose compiled programs it reuses)
    def f(p, q, w):
        return jc.tau_dagger_value(jc.MarkovModel(jc.cycle(3).with_weights(w), p, q))

    dp, dq, dw = jax.grad(f, argnums=(0, 1, 2))(0.6, 0.9, jnp.ones(3))
    _close(dp, _fd(lambda p: _host_tau(jc.MarkovModel(jc.cycle(3), p, 0.9)), 0.6, 1e-5))
    _close(dq, _fd(lambda q: _host_tau(jc.MarkovModel(jc.cycle(3), 0.6, q)), 0.9, 1e-5))
    # tau_dagger(c a) = tau_dagger(a) / c, so sum_e d tau / d a_e = -tau at unit weights
    _close(dw.sum(), -_host_tau(jc.MarkovModel(jc.cycle(3), 0.6, 0.9)))


@pytest.mark.float64
def test_jit_and_vmap_over_parameters():
    g = jc.paper4()
    f = lambda q: jc.tau_dagger_value(jc.IIDModel(g, q))  # noqa: E731
    qs = jnp.array([0.3, 0.5, 0.7])
    vals = jax.jit(jax.vmap(f))(qs)
    grads = jax.jit(jax.vmap(jax.grad(f)))(qs)
    for k, q in enumerate(np.asarray(qs)):
        assert abs(vals[k] - jc.tau_dagger(jc.IIDModel(g, float(q))).tau) < 1e-12
        assert abs(grads[k] - jax.grad(f)(float(q))) < 1e-10
    gm = jax.vmap(lambda p: jc.tau_dagger_value(jc.MarkovModel(jc.cycle(3), p, 0.9)))(
        jnp.array([0.4, 0.6])
    )
    assert abs(gm[1] - jc.tau_dagger(jc.MarkovModel(jc.cycle(3), 0.6, 0.9)).tau) < 1e-9


# ------------------------------------------------------------------------------------ the CLI
def test_cli_threshold(capsys):
    from jaxcons._cli import main

    assert (
        main(
            [
                "threshold",
                "--graph",
                "cycle:3",
                "--model",
                "iid",
                "--q",
                "0.6",
                "--grad",
                "--json",
                "-",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert abs(out["tau_dagger"] - 15 / 13) < 1e-12 and out["method"] == "circulant"
    # d/dq of the scalar q is the sum of the per-edge derivatives: the derivative of the
    # closed form N / (N - 1 + q), -N / (N - 1 + q)^2; the weights' sum is -tau (scaling)
    assert abs(out["grad"]["q"] + 3 / (2 + 0.6) ** 2) < 1e-10
    assert abs(out["grad"]["weights"] + out["tau_dagger"]) < 1e-10
    assert (
        main(["threshold", "--graph", "paper4", "--q", "0.5", "--tau", "1.07", "--json", "-"]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["rho_at_tau"] > 1 and out["mean_square_consensus"] is False
    assert (
        main(["threshold", "--graph", "cycle:3", "--model", "markov", "--p", "0.6", "--q", "0.9"])
        == 0
    )
    assert "tilde_tau_dagger = 1.0530" in capsys.readouterr().out
    assert main(["threshold", "--graph", "paper4", "--tau", "-1"]) == 2
    assert "--tau must be > 0" in capsys.readouterr().err


# ------------------------------------------------------------------------ threshold_gradient
def test_threshold_gradient_iid_against_finite_differences():
    g = jc.paper4().with_weights([1.0, 0.7, 1.3, 1.1])
    q0 = np.array([0.4, 0.5, 0.6, 0.7])
    r = jc.threshold_gradient(jc.IIDModel(g, q0))
    assert r.d_p is None and r.d_q.shape == (4,) and r.d_weights.shape == (4,)
    assert abs(r.tau - _host_tau(jc.IIDModel(g, q0))) < 1e-10
    w0 = np.asarray(g.weights)
    for e in range(4):
        de = np.eye(4)[e]
        _close(r.d_q[e], _fd(lambda h: _host_tau(jc.IIDModel(g, q0 + h * de)), 0.0, 1e-5))
        _close(
            r.d_weights[e],
            _fd(lambda h: _host_tau(jc.IIDModel(g.with_weights(w0 + h * de), q0)), 0.0, 1e-5),
        )
    # scaling: tau_dagger(c a) = tau_dagger(a) / c, so sum_e a_e d tau / d a_e = -tau
    assert abs(float(r.d_weights @ w0) + r.tau) < 1e-8


def test_threshold_gradient_markov_against_finite_differences():
    g = jc.cycle(3)
    p0, q0 = np.array([0.6, 0.5, 0.7]), np.array([0.9, 0.8, 0.85])
    r = jc.threshold_gradient(jc.MarkovModel(g, p0, q0))
    for e in range(3):
        de = np.eye(3)[e]
        _close(r.d_q[e], _fd(lambda h: _host_tau(jc.MarkovModel(g, p0, q0 + h * de)), 0.0, 1e-5))
        _close(r.d_p[e], _fd(lambda h: _host_tau(jc.MarkovModel(g, p0 + h * de, q0)), 0.0, 1e-5))


@pytest.mark.parametrize("graph", ["cycle:10", "path:12", "complete:12"])
def test_threshold_gradient_beyond_the_dense_size(graph):
    # N >= 10 leaves the dense radius method; the derivative callback used to fail with
    # "Incorrect output dtype ... Expected: float64, Actual: float32" (a worker thread without
    # the caller's scoped x64)
    g = jc.as_graph(graph)
    q = 0.75
    r = jc.threshold_gradient(jc.IIDModel(g, q))
    if graph.startswith("cycle"):
        n = g.n  # closed form N / (N - 1 + q), derivative -N / (N - 1 + q)^2
        assert abs(r.tau - n / (n - 1 + q)) < 1e-10
        assert abs(r.d_q.sum() + n / (n - 1 + q) ** 2) < 1e-8
    else:
        fd = _fd(lambda x: _host_tau(jc.IIDModel(g, x)), q, 1e-5)
        _close(r.d_q.sum(), fd)


def test_threshold_gradient_exp_variant_and_errors():
    # Remark 1: s = 1 - exp(-tau); complete(4), q = 0.1: s_dagger > 1, so no threshold on tau
    # (the graph of the case below: one compiled derivative for both)
    low = jc.IIDModel(jc.complete(4), 0.1)
    assert jc.tau_dagger(low).tau > 1
    r = jc.threshold_gradient(low, variant="exp")
    assert r.tau == float("inf") and not np.any(r.d_q)
    # complete(4), q = 0.9: s_dagger < 1, so tau = -log(1 - s_dagger), d tau = d s / (1 - s)
    m = jc.IIDModel(jc.complete(4), 0.9)
    plain = jc.threshold_gradient(m)
    assert plain.tau < 1
    e = jc.threshold_gradient(m, variant="exp")
    assert abs(e.tau + np.log1p(-plain.tau)) < 1e-12
    _close(e.d_q, plain.d_q / (1 - plain.tau), rel=1e-9)
    with pytest.raises(jc.InputError, match="variant"):
        jc.threshold_gradient(m, variant="log")


def test_verdict_at_tau_near_an_edge_close_to_zero_uses_the_verified_bracket(capsys):
    """`threshold --tau` where rho rounds to 1 decides by the side of tau_dagger: that must be
    the verified threshold (an unverified geneig root was 0.0054 here, and tau = 1.1711 was
    called divergent), so a tau inside its float64 bracket is undecided."""
    import json as _json

    from jaxcons._cli import main

    assert main(["threshold", "--graph", "paper4", "--q", "1e-12,0.5,0.5,0.5", "--tau", "1.1711",
                 "--json", "-"]) == 0  # fmt: skip
    d = _json.loads(capsys.readouterr().out)
    assert d["mean_square_consensus"] is None and "within the bracket" in d["decided_by"]
    assert main(["threshold", "--graph", "paper4", "--q", "1e-12,0.5,0.5,0.5", "--tau", "0.9",
                 "--json", "-"]) == 0  # fmt: skip
    assert _json.loads(capsys.readouterr().out)["mean_square_consensus"] is True
    # eigenvalues near rho nearly coincide (a weight 1e-6 at tau near 2): rho's own rounding
    # is far above float64's epsilon, and its side of 1 decides nothing
    assert main(["threshold", "--graph", "paper4", "--q", "0.5", "--weights", "1,1,1e-6,1",
                 "--tau", "1.9999936810307961", "--json", "-"]) == 0  # fmt: skip
    d = _json.loads(capsys.readouterr().out)
    assert d["mean_square_consensus"] is None, d["decided_by"]


def test_verdict_at_tau_where_no_threshold_resolves_is_undecided(capsys):
    """Markov links with q = 1e-15: rho(T_tau) is 1 to rounding at tau = 1 and the threshold's
    root find refuses for the same reason; `threshold --tau` says undecided (exit 0) instead of
    ending in the root find's error, and prints rho with the digits that tell it from 1."""
    import json as _json

    from jaxcons._cli import main

    argv = ["threshold", "--model", "markov", "--p", "0.3", "--q", "1e-15", "--tau", "1.0"]
    assert main(argv + ["--json", "-"]) == 0
    d = _json.loads(capsys.readouterr().out)
    assert abs(d["rho_at_tau"] - 1.0) < 1e-13
    assert d["mean_square_consensus"] is None
    assert "cannot be resolved in float64" in d["decided_by"]
    assert main(argv) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "mean square undecided" in first
    assert float(first.split(" = ")[1].split()[0]) == d["rho_at_tau"]


@pytest.mark.parametrize(
    "weights,q",
    [([1e-7, 1.0, 1.0], 0.9), ([1.0, 1.0, 1.0], 1e-9)],
    ids=["weight-1e-7", "q-1e-9"],
)
def test_markov_threshold_near_zero_brackets_hold_by_enumeration(weights, q):
    """Markov cycle:3 with a weight 1e-7 (near-coinciding eigenvalues at tau ~ 2, where an
    Arnoldi rho is off by far more than radius_tol: the Newton bracket excluded the root) and
    with q = 1e-9 (Newton refused; auto now falls back to brent's widened bracket): rho of the
    enumerated operator is below 1 at the bracket's lower end and above 1 at its upper end."""
    g = jc.cycle(3).with_weights(weights)
    r = jc.tau_dagger(jc.MarkovModel(g, 0.6 if q == 0.9 else 0.5, q))
    lo, hi = r.bracket
    assert 0 < lo <= r.tau <= hi
    assert (
        bf_rho_markov(g, 0.6 if q == 0.9 else 0.5, q, lo)
        < 1.0
        < bf_rho_markov(g, 0.6 if q == 0.9 else 0.5, q, hi)
    )
    if hi - lo > 4e-10 * hi:
        assert "resolves the threshold only" in r.note


def _paper4_q_small(eps):
    return jc.IIDModel(jc.paper4(), np.array([eps, 0.5, 0.5, 0.5]))


@pytest.mark.parametrize("eps", [1e-4, 1e-8])
def test_differentiable_threshold_near_a_small_edge(eps):
    """`tau_dagger_value` is the verified threshold (inside `tau_dagger`'s bracket; an
    unchecked geneig root was outside it at eps = 1e-8), and its derivative is given only where
    float64 resolves it: at 1e-4 it matches a central difference of the threshold, at 1e-8 the
    root is known only to a bracket across which the slope changes by O(width / eps), and the
    derivative is NaN (`threshold_gradient` raises)."""
    model = _paper4_q_small(eps)
    ref = jc.tau_dagger(model)
    lo, hi = ref.bracket
    with jax.enable_x64(True):
        val = float(jc.tau_dagger_value(model))
        q = jnp.asarray([eps, 0.5, 0.5, 0.5])
        g = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(jc.paper4(), q)))(q)
    assert lo <= val <= hi
    if eps == 1e-4:
        h = 1e-6
        up = jc.tau_dagger(_paper4_q_small(eps + h), tol=1e-13).tau
        dn = jc.tau_dagger(_paper4_q_small(eps - h), tol=1e-13).tau
        assert abs(float(g[0]) - (up - dn) / (2 * h)) < 1e-4 * abs(float(g[0]))
        assert abs(jc.threshold_gradient(model).d_q[0] - float(g[0])) < 1e-9
    else:
        assert np.all(np.isnan(np.asarray(g)))
        with pytest.raises(jc.SolverError, match="no derivative that float64 resolves"):
            jc.threshold_gradient(model)


def test_gradient_where_the_threshold_is_not_differentiable():
    """A directed path of unit weights: every edge's own threshold is 2 (whatever its q), so
    tau_dagger = min_e 2 / a_e has no derivative in the weights at equal weights (the one-sided
    derivatives are 0 and -2): refused, not a number that is no subgradient."""
    model = jc.IIDModel(jc.Graph(4, [(0, 1), (1, 2), (2, 3)]), np.array([0.3, 0.5, 0.7]))
    assert jc.tau_dagger(model).bracket[0] <= 2.0 <= jc.tau_dagger(model).bracket[1]
    with pytest.raises(jc.SolverError, match="not differentiable"):
        jc.threshold_gradient(model)


@pytest.mark.parametrize("p, q", [(0.3, 0.4), (0.5, 0.5), (0.1, 0.2)])
@pytest.mark.parametrize("method", ["auto", "brent", "bisect"])
def test_markov_directed_path_defective_eigenvalue(p, q, method):
    """A directed path of identical Markov edges: in the coordinates x_i - x_{i-1} the operator
    is block-triangular with the single edge's operator on every diagonal block, so the Perron
    eigenvalue is multiple (defective: Arnoldi stalls at a residual of about eps^(1/3)) and the
    threshold is the single edge's, exactly 2 (rho < 1 iff tau < 2 for one edge, whatever p, q).
    Every method's bracket contains 2 (brent's excluded it, by 3e-6, with no note): the root
    finders on the whole operator as wide as float64 resolves, `auto` tight, block by block
    (the network is not strongly connected and every node but the root is its own block)."""
    model = jc.MarkovModel(jc.Graph(4, [(0, 1), (1, 2), (2, 3)]), p=p, q=q)
    r = jc.tau_dagger(model, method=method)
    lo, hi = r.bracket
    assert lo <= 2.0 <= hi, r
    if method == "auto":
        assert r.method == "components" and hi - lo <= 1e-9 and abs(r.tau - 2.0) <= 1e-12
    else:
        assert "resolves the threshold only" in r.note


def test_solver_error_inside_the_differentiable_threshold_is_itself():
    """A refusal raised by the host solver inside `tau_dagger_value` reaches the caller as the
    library's `SolverError` (JAX would wrap it in a `JaxRuntimeError` with a traceback of its
    callback machinery)."""
    model = jc.IIDModel(jc.paper4(), np.array([1e-30, 0.5, 0.5, 0.5]))
    with pytest.raises(jc.SolverError):
        jc.tau_dagger(model)
    with jax.enable_x64(True), pytest.raises(jc.SolverError):
        jc.tau_dagger_value(model)
    with pytest.raises(jc.SolverError):
        jc.threshold_gradient(model)


def test_radius_method_is_honoured_or_refused():
    """newton and circulant have their own eigen-solvers: a radius_method asked for with them
    by name is refused; under auto the general root finder runs instead (it was ignored)."""
    markov = jc.MarkovModel(jc.paper4(), p=0.6, q=0.9)
    r = jc.tau_dagger(markov, radius_method="dense")
    assert (r.method, r.radius_method) == ("brent", "dense") and "instead of newton" in r.note
    assert abs(r.tau - jc.tau_dagger(markov).tau) < 1e-9
    r = jc.tau_dagger(jc.IIDModel(jc.cycle(5), 0.6), radius_method="dense")
    assert (r.method, r.radius_method) == ("geneig", "dense")
    assert abs(r.tau - 5 / (4 + 0.6)) < 1e-9  # a directed cycle: N / (N - 1 + q)
    for method, model in (("newton", markov), ("circulant", jc.IIDModel(jc.cycle(5), 0.6))):
        with pytest.raises(jc.InputError, match="radius_method"):
            jc.tau_dagger(model, method=method, radius_method="dense")


@pytest.mark.parametrize("method", ["geneig", "brent", "newton"])
def test_tol_is_the_brackets_relative_width(method):
    r = jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5), method=method, tol=1e-4)
    lo, hi = r.bracket
    assert (hi - lo) / r.tau <= 1e-4 * (1 + 1e-9) and lo <= r.tau <= hi


def test_cli_gradient_per_node_q_is_the_per_node_derivative(capsys):
    """`--q-node` with `--grad`: one derivative per node (the edges into a node share its q),
    against a central difference of the threshold in each node's q (it printed the per-edge
    values under the label q)."""
    from jaxcons._cli import main

    qn = np.array([0.3, 0.6, 0.9, 0.4])
    assert main(["threshold", "--q-node", ",".join(map(str, qn)), "--grad", "--json", "-"]) == 0
    grad = json.loads(capsys.readouterr().out)["grad"]
    assert set(grad) == {"q_node", "weights"}

    def f(v):
        return jc.tau_dagger(jc.IIDModel(jc.paper4(), q_node=v), tol=1e-13).tau

    h = 1e-6
    fd = [(f(qn + h * e) - f(qn - h * e)) / (2 * h) for e in np.eye(4)]
    np.testing.assert_allclose(grad["q_node"], fd, atol=1e-6)


@pytest.mark.parametrize(
    "call, text",
    [
        (lambda m: jc.spectral_radius(m, 1.0, tol=-1), "tol must be a number in"),
        (lambda m: jc.spectral_radius(m, 1.0, method="power", tol=-1), "tol must be"),
        (lambda m: jc.spectral_radius(m, 1.0, maxiter=0), "maxiter must be an integer >= 1"),
        (lambda m: jc.tau_dagger(m, bracket=(2.0, 1.0)), "bracket must be (lo, hi)"),
        (lambda m: jc.tau_dagger(m, bracket=(-1.0, 2.0)), "bracket must be (lo, hi)"),
        (lambda m: jc.tau_dagger(m, scan=-1), "scan must be an integer >= 0"),
        (lambda m: jc.tau_dagger(m, verify="yes"), "verify must be True, False or None"),
        (lambda m: jc.tau_dagger(m, radius_method="qr"), "radius_method must be one of"),
        (lambda m: jc.design_reliabilities(m, 2.0, optimizer="adam"), "optimizer must be an"),
    ],
)
def test_solver_arguments_are_checked_before_the_work(call, text):
    """Each was accepted (and ignored by the method that ran, or `verify='yes'` skipped the
    check it asks for), or failed inside optax."""
    with pytest.raises(jc.InputError, match=re.escape(text)):
        call(jc.IIDModel(jc.paper4(), 0.5))


@pytest.mark.parametrize(
    "graph,p,q,weights",
    [
        ("paper4", 0.3, 0.5, None),
        ("cycle3", [0.2, 0.5, 0.7], [0.9, 0.4, 0.6], None),
        ("cycle3", 0.6, 0.9, [0.5, 1.0, 1.5]),
    ],
)
def test_markov_geneig_is_the_threshold_where_newton_is_exact(graph, p, q, weights):
    """method='geneig' for the Markov model: the first positive root of the quadratic
    eigenproblem (T0 - I) + tau T1 + tau^2 T2 is newton's threshold, and its bracket holds by
    enumeration of the edge modes."""
    g = {"paper4": jc.paper4(), "cycle3": jc.cycle(3)}[graph]
    g = g if weights is None else g.with_weights(weights)
    m = jc.MarkovModel(g, p, q)
    r, nt = jc.tau_dagger(m, method="geneig"), jc.tau_dagger(m, method="newton")
    assert (r.method, r.radius_method) == ("geneig", "dense") and r.monotone
    assert abs(r.tau - nt.tau) <= 1e-9 * nt.tau
    lo, hi = r.bracket
    assert lo <= r.tau <= hi and hi - lo <= 4e-10 * hi
    assert bf_rho_markov(g, p, q, lo) < 1.0 < bf_rho_markov(g, p, q, hi)


def _transient_limit(g, p):
    """The `q -> 0` limit of a Markov threshold set by the modes with an edge on: `rho = 1`
    of the enumerated operator at `q = 0` restricted to the modes other than all-off (which
    at `q = 0` nothing enters), by bisection."""
    n2, modes = g.n * g.n, subgraphs(g.num_edges)
    keep = np.concatenate(
        [np.arange(i * n2, (i + 1) * n2) for i, s in enumerate(modes) if np.any(s)]
    )

    def rho(t):
        K = bf_markov_matrix(g, p, 0.0, t)[np.ix_(keep, keep)]
        return np.abs(np.linalg.eigvals(K)).max()

    lo, hi = 0.5, 3.0
    assert rho(lo) < 1.0 < rho(hi)
    for _ in range(55):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rho(mid) < 1.0 else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize(
    "graph,q", [("paper4", 1e-7), ("paper4", 1e-9), ("paper4", 1e-10), ("cycle3", 1e-10)]
)
def test_markov_threshold_with_a_tiny_recovery_probability(graph, q):
    """A recovery probability far below the failure one: below the threshold rho is the
    eigenvalue of the all-off modes, 1 - O(q), and the threshold is where an eigenvalue of
    the modes with an edge on (stationary weight O(q)) crosses 1 with a slope of order 1. A
    root find on rho from the stationary law converged to the smaller eigenvalue and
    returned a threshold off by up to 1e-4 inside a bracket of 1e-11; the threshold is the
    q -> 0 limit (computed here by enumeration) up to O(q), and its bracket's upper end is
    above 1 by enumeration."""
    g = {"paper4": jc.paper4(), "cycle3": jc.cycle(3)}[graph]
    m = jc.MarkovModel(g, 0.3, q)
    r = jc.tau_dagger(m)
    lim = _transient_limit(g, 0.3)
    lo, hi = r.bracket
    assert lo <= r.tau <= hi
    assert abs(r.tau - lim) <= 1e-6 * lim, (r.tau, lim, r.note)
    assert bf_rho_markov(g, 0.3, q, hi) > 1.0


def _random_tree(rng, n):
    """A directed tree on `n` nodes (every node but the root listens to exactly one other)."""
    perm = rng.permutation(n)
    return [(int(perm[rng.integers(0, v)]), int(perm[v])) for v in range(1, n)]


def _tree_rho(q, tau):
    """`rho(T_tau)` of an i.i.d. model on a directed tree of unit weights, by hand: in the
    coordinates `y = x - x_root 1` the operator is triangular (a node's disagreement depends
    only on its own and its ancestors'), with diagonal entries `E[(1 - tau b_i)^2] =
    1 - q_i tau (2 - tau)` and `(1 - tau q_i)(1 - tau q_l)` for pairs of nodes `i != l`."""
    q = np.asarray(q, float)
    own = 1.0 - q * tau * (2.0 - tau)
    pairs = np.abs(np.outer(1.0 - tau * q, 1.0 - tau * q))[~np.eye(q.size, dtype=bool)]
    return float(max(own.max(), pairs.max(initial=0.0)))


#: directed trees whose eigen-solves lose the most digits at the crossing: the eigenproblem's
#: root (first) and brent's (second) were once confidently wrong by a few parts in 10^6
TREES = {
    "geneig": ([(0, 1), (0, 4), (3, 2), (2, 0)], [0.3720054823, 0.99, 0.5049205061, 0.4941081139]),
    "brent": ([(1, 4), (4, 0), (4, 2), (2, 3)], [0.254232070165, 0.001, 0.457850346567, 0.01]),
}


@pytest.mark.float64
@pytest.mark.parametrize("case", [*TREES, *range(6)])
def test_threshold_on_a_directed_tree_of_unit_weights_is_two(case):
    """Every node's diagonal entry crosses 1 at tau = 2 together: the eigenvalue 1 of T_2 is
    multiple, and float64 eigenvalues near it are off by far more than a few units of
    rounding. The bracket must hold 2 whatever the method found, each end on its side of 1 by
    the closed form, and a verdict is given only outside it."""
    if case in TREES:
        edges, q = TREES[case]
        n = 5
    else:
        rng = np.random.default_rng(case)
        n = 3 + case % 4
        edges = _random_tree(rng, n)
        q = rng.uniform(0.1, 0.9, n - 1) if case % 2 else np.full(n - 1, 0.5)
    g = jc.Graph(n, edges)
    models = [jc.IIDModel(g, q)]
    if n <= 4:  # the Markov model's edges recover with q: its blocks cross at 2 too
        models.append(jc.MarkovModel(g, p=0.4, q=q))
    for m in models:
        r = jc.tau_dagger(m)
        lo, hi = r.bracket
        assert lo <= 2.0 <= hi, (type(m).__name__, r.tau, r.bracket, r.note)
        assert hi - lo < 0.02 and abs(r.tau - 2.0) <= hi - lo
        if isinstance(m, jc.IIDModel):
            assert _tree_rho(q, lo) < 1.0 < _tree_rho(q, hi)
        for t, holds in ((0.98 * lo, True), (1.02 * hi, False)):
            v = jc.classify(m, t, lyapunov=False).verdicts[0]
            assert v.regime == "mean-square consensus" and v.holds is holds, v
        v = jc.classify(m, 0.5 * (lo + hi), lyapunov=False).verdicts[0]
        assert v.holds is None


@pytest.mark.float64
def test_spectral_radius_rounding_covers_its_error_near_a_multiple_eigenvalue():
    """`rounding` is the claim that `|rho - 1| > rounding` decides the side of 1: near tau = 2
    on a directed tree of unit weights (a multiple eigenvalue) the computed rho is off by far
    more than float64's epsilon, and the rounding must cover that error. Taken block by block
    (the default on such a network), rho is each block's closed form, exact to rounding."""
    edges, q = TREES["geneig"]
    m = jc.IIDModel(jc.Graph(5, edges), q)
    worst = 0.0
    for t in 2.0 + np.array([-1e-2, -1e-4, -5e-6, -1e-7, 0.0, 1e-7, 5e-6, 1e-4, 1e-2]):
        exact = _tree_rho(q, float(t))
        s = jc.spectral_radius(m, float(t), method="dense")
        err = abs(s.rho - exact)
        worst = max(worst, err)
        assert err <= s.rounding, (t, s.rho, err, s.rounding)
        b = jc.spectral_radius(m, float(t))
        assert b.method == "components" and abs(b.rho - exact) <= b.rounding <= 1e-12
    assert worst > 1e-9  # the case is the one it is meant to be: float64 loses digits here


def _hierarchy(rng, root_size, extra):
    """A strongly connected group of `root_size` nodes (a directed cycle and a chord), and
    `extra` nodes downstream, each listening to one to three earlier nodes: not strongly
    connected, every component but the source one node."""
    edges = [(i, (i + 1) % root_size) for i in range(root_size)] if root_size > 1 else []
    if root_size > 2:
        edges.append((0, 2))
    for v in range(root_size, root_size + extra):
        for u in rng.choice(v, size=min(v, int(rng.integers(1, 4))), replace=False):
            edges.append((int(u), v))
    return jc.Graph(root_size + extra, edges, weights=rng.uniform(0.4, 1.6, len(edges)))


@pytest.mark.float64
@pytest.mark.parametrize("seed", range(8))
def test_threshold_of_a_network_that_is_not_strongly_connected_by_brute_force(seed):
    """The block-triangular reduction (a source component and single nodes downstream)
    against the brute-force spectral radius of the whole operator: rho straddles 1 across
    the threshold, and the whole operator's own root find (brent) agrees where its
    eigenvalues are simple (random weights)."""
    rng = np.random.default_rng(100 + seed)
    g = _hierarchy(rng, root_size=int(rng.integers(1, 4)), extra=int(rng.integers(1, 4)))
    q = rng.uniform(0.2, 0.95, g.num_edges)
    m = jc.IIDModel(g, q)
    r = jc.tau_dagger(m)
    assert r.note.startswith("the network is not strongly connected")
    t = r.tau
    assert bf_rho_iid(g, q, t * (1 - 1e-7)) < 1 < bf_rho_iid(g, q, t * (1 + 1e-7))
    lo, hi = r.bracket
    assert lo < t < hi and r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    whole = jc.tau_dagger(m, method="brent", tol=1e-12)
    assert abs(whole.tau - t) <= 1e-8 * t, (whole.tau, t)
    # which block sets it: a downstream node (closed form), or the source component
    assert (r.method == "components") == (r.radius_method == "closed form")


@pytest.mark.float64
@pytest.mark.parametrize("seed", range(6))
def test_markov_threshold_of_a_network_that_is_not_strongly_connected_by_brute_force(seed):
    """The Markov model's block reduction: each downstream node's block lives on the chains of
    its own in-edges; against the brute-force Gamma Theta of the whole network (every mode of
    every edge) on small hierarchies, and against a directed tree of unit weights, whose
    threshold is 2 (at tau = 2 every block is the transition matrix of its chains)."""
    rng = np.random.default_rng(200 + seed)
    g = _hierarchy(rng, root_size=int(rng.integers(1, 3)), extra=int(rng.integers(1, 3)))
    while g.num_edges > 5:  # the brute force's modes: 2^|E|
        g = _hierarchy(rng, root_size=int(rng.integers(1, 3)), extra=int(rng.integers(1, 3)))
    p, q = rng.uniform(0.1, 0.8, g.num_edges), rng.uniform(0.2, 0.9, g.num_edges)
    r = jc.tau_dagger(jc.MarkovModel(g, p=p, q=q))
    assert r.note.startswith("the network is not strongly connected"), r.note
    t = r.tau
    assert bf_rho_markov(g, p, q, t * (1 - 1e-7)) < 1 < bf_rho_markov(g, p, q, t * (1 + 1e-7))
    assert r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    n = 6 + seed
    tree = jc.Graph(n, _random_tree(rng, n))
    r = jc.tau_dagger(jc.MarkovModel(tree, p=0.3, q=rng.uniform(0.2, 0.9, n - 1)))
    assert r.method == "components" and r.bracket[0] <= 2.0 <= r.bracket[1]
    assert abs(r.tau - 2.0) <= 1e-12


def _fd_gradient(make, arrays, which, h=1e-6):
    """Central differences of `tau_dagger(make(*arrays))` in entry `k` of `arrays[j]`, for
    `(j, k)` in `which`."""
    out = []
    for j, k in which:
        up = [a.copy() for a in arrays]
        dn = [a.copy() for a in arrays]
        up[j][k] += h
        dn[j][k] -= h
        t_up = jc.tau_dagger(make(*up), tol=1e-13).tau
        t_dn = jc.tau_dagger(make(*dn), tol=1e-13).tau
        out.append((t_up - t_dn) / (2 * h))
    return np.array(out)


@pytest.mark.float64
@pytest.mark.parametrize("kind", ["iid", "markov"])
@pytest.mark.parametrize("sets", ["source", "node"])
@pytest.mark.parametrize("seed", range(2))
def test_threshold_gradient_of_a_network_that_is_not_strongly_connected(kind, sets, seed):
    """Block by block, the threshold's derivative is that of the block setting it (a node's
    closed form or its small Markov block's Perron pair; the source component's own), zero in
    every other edge: against central differences of `tau_dagger` (itself checked against the
    brute-force operator above) in every parameter of the edges that move it and a few that do
    not, and, on small networks, against the whole operator's own implicit derivative."""
    rng = np.random.default_rng(400 + 10 * seed + (kind == "markov"))
    g = _hierarchy(rng, root_size=2 + seed, extra=2 + int(rng.integers(0, 3)))
    w = np.asarray(g.weights, float).copy()
    into_root = np.array([b < 2 + seed for _, b in g.edges])
    # the heavier part crosses first (thresholds scale as 1 / weight)
    w[into_root if sets == "source" else ~into_root] *= 3.0
    q, p = rng.uniform(0.3, 0.9, g.num_edges), rng.uniform(0.2, 0.6, g.num_edges)

    def make(w, q, p):
        graph = jc.Graph(g.n, g.edges, weights=w)
        return jc.IIDModel(graph, q) if kind == "iid" else jc.MarkovModel(graph, p=p, q=q)

    r = jc.tau_dagger(make(w, q, p))
    assert (r.method == "components") == (sets == "node"), r.note
    grad = jc.threshold_gradient(make(w, q, p))
    assert abs(grad.tau - r.tau) <= 1e-10 * r.tau
    moving = np.flatnonzero(into_root) if sets == "source" else np.flatnonzero(np.abs(grad.d_q))
    fam = [grad.d_weights, grad.d_q] + ([grad.d_p] if kind == "markov" else [])
    which = [(j, int(k)) for j in range(len(fam)) for k in moving]
    still = np.flatnonzero(~np.isin(np.arange(g.num_edges), moving))
    which += [(1, int(k)) for k in rng.choice(still, 2)]
    fd = _fd_gradient(make, [w, q, p], which)
    got = np.array([fam[j][k] for j, k in which])
    np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-7)
    if g.num_edges <= (12 if kind == "iid" else 7):
        whole = jc.threshold_gradient(make(w, q, p), method="newton")
        np.testing.assert_allclose(grad.d_q, whole.d_q, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(grad.d_weights, whole.d_weights, rtol=1e-7, atol=1e-9)


@pytest.mark.float64
def test_markov_threshold_gradient_on_a_network_past_the_whole_operator():
    """A hierarchy of 30 nodes and about 60 Markov edges: the whole operator (2^|E| N^2
    numbers) is far out of reach, the blocks are small; the gradient is given, under `jit`
    too, and matches central differences of `tau_dagger`."""
    rng = np.random.default_rng(7)
    g = _hierarchy(rng, root_size=1, extra=29)
    q, p = rng.uniform(0.3, 0.9, g.num_edges), rng.uniform(0.2, 0.6, g.num_edges)
    w = np.asarray(g.weights, float).copy()

    def make(w, q, p):
        return jc.MarkovModel(jc.Graph(g.n, g.edges, weights=w), p=p, q=q)

    grad = jc.threshold_gradient(make(w, q, p))
    k = np.flatnonzero(grad.d_q)
    assert 1 <= k.size <= 3  # the in-edges of the one node that sets the threshold
    which = [(j, int(e)) for j in range(3) for e in k]
    fd = _fd_gradient(make, [w, q, p], which)
    fam = [grad.d_weights, grad.d_q, grad.d_p]
    np.testing.assert_allclose([fam[j][e] for j, e in which], fd, rtol=1e-5, atol=1e-7)
    with jax.enable_x64(True):
        wj, pj = jnp.asarray(w), jnp.asarray(p)
        f = jax.jit(jax.grad(lambda q: jc.tau_dagger_value(make(wj, q, pj))))
        np.testing.assert_allclose(np.asarray(f(jnp.asarray(q))), grad.d_q, rtol=1e-12, atol=0)


@pytest.mark.float64
@pytest.mark.parametrize("seed", range(6))
def test_spectral_radius_of_a_network_that_is_not_strongly_connected_by_brute_force(seed):
    """`spectral_radius` block by block (the largest of the source component's radius and the
    single nodes' blocks) against the brute-force operator of the whole network, far from the
    threshold as well as near it (the reduction holds at every tau, not only where rho = 1),
    within the rounding it states."""
    rng = np.random.default_rng(500 + seed)
    g = _hierarchy(rng, root_size=int(rng.integers(1, 4)), extra=int(rng.integers(1, 3)))
    while g.num_edges > 6:  # the brute force's modes: 2^|E|
        g = _hierarchy(rng, root_size=int(rng.integers(1, 4)), extra=int(rng.integers(1, 3)))
    q, p = rng.uniform(0.2, 0.9, g.num_edges), rng.uniform(0.1, 0.7, g.num_edges)
    for m, bf in (
        (jc.IIDModel(g, q), lambda t: bf_rho_iid(g, q, t)),
        (jc.MarkovModel(g, p=p, q=q), lambda t: bf_rho_markov(g, p, q, t)),
    ):
        for t in (0.05, 0.4, 1.0, 1.7, 3.0, 10.0):
            r = jc.spectral_radius(m, t)
            assert r.method == "components"
            assert abs(r.rho - bf(t)) <= max(r.rounding, 1e-13 * r.rho), (t, r, bf(t))


@pytest.mark.float64
def test_markov_tree_past_the_whole_operator_is_classified():
    """A directed tree of 30 nodes under Markov links: the whole operator (2^29 modes) is out of
    reach, its blocks are not; rho crosses 1 at tau_dagger and `classify` certifies both sides
    (it had no radius to go on)."""
    rng = np.random.default_rng(3)
    tree = jc.Graph(30, _random_tree(rng, 30), weights=rng.uniform(0.5, 1.5, 29))
    m = jc.MarkovModel(tree, p=0.3, q=rng.uniform(0.3, 0.9, 29))
    r = jc.tau_dagger(m)
    lo, hi = r.bracket
    assert jc.spectral_radius(m, lo).rho < 1.0 <= jc.spectral_radius(m, hi).rho
    for t, holds in ((0.9 * r.tau, True), (1.1 * r.tau, False)):
        v = jc.classify(m, t, lyapunov=False).verdicts[0]
        assert v.regime == "mean-square consensus" and v.holds is holds, v


@pytest.mark.float64
def test_cli_threshold_and_gradient_of_a_markov_tree_past_the_whole_operator(tmp_path, capsys):
    """The command line on a Markov tree of 24 edges: the memory check before the solve looks
    at the part solved as one operator (here none: every node is its own block), so the
    threshold, the radius at a tau and the gradient are given, equal to the API's."""
    from jaxcons._cli import main

    rng = np.random.default_rng(11)
    edges = _random_tree(rng, 25)
    w = rng.uniform(0.5, 1.5, 24)
    path = tmp_path / "tree.json"
    path.write_text(json.dumps([[a, b, float(x)] for (a, b), x in zip(edges, w, strict=True)]))
    m = jc.MarkovModel(jc.Graph(25, edges, weights=w), p=0.3, q=0.6)
    ref, grad = jc.tau_dagger(m), jc.threshold_gradient(m)
    args = ["threshold", "--graph", str(path), "--model", "markov", "--p", "0.3", "--q", "0.6"]
    assert main([*args, "--grad", "--json", "-"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tau_dagger"] == ref.tau and out["method"] == "components"
    assert abs(out["grad"]["q"] - grad.d_q.sum()) <= 1e-12 * abs(grad.d_q.sum())
    assert main([*args, "--tau", str(0.95 * ref.tau), "--json", "-"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rho_at_tau"] < 1 and out["mean_square_consensus"] is True


def _tree_model(n, seed, back=None):
    """A random directed tree rooted at 0 (weights on [0.5, 1.5], q on [0.3, 0.9]); with
    `back`, every leaf also feeds the root with weight `back` (q = 0.5): strongly connected,
    nearly the tree."""
    rng = np.random.default_rng(seed)
    edges = [(int(rng.integers(0, v)), v) for v in range(1, n)]
    w, q = list(rng.uniform(0.5, 1.5, n - 1)), list(rng.uniform(0.3, 0.9, n - 1))
    if back is not None:
        leaves = sorted(set(range(n)) - {a for a, _ in edges})
        edges += [(v, 0) for v in leaves]
        w += [back] * len(leaves)
        q += [0.5] * len(leaves)
    return jc.IIDModel(jc.Graph(n, edges, weights=w), q)


@pytest.mark.float64
def test_newton_does_not_return_the_root_of_an_eigenvalue_below_the_largest():
    """On a directed tree many blocks' eigenvalues lie close to the largest; the Newton root
    find, each solve warm-started from the last vector, can follow one of them and converge
    to its root, above the threshold, with a tight bracket (here it did). The lower end is
    solved again from the operator's own start, and such a root is refused; the block-by-block
    default and brent on the whole operator give the threshold."""
    m = _tree_model(80, 80_002)
    with pytest.raises(jc.SolverError, match="not the spectral radius"):
        jc.tau_dagger(m, method="newton")
    ref = jc.tau_dagger(m)
    assert ref.method == "components"
    brent = jc.tau_dagger(m, method="brent")
    assert brent.bracket[0] <= ref.tau <= brent.bracket[1] or abs(brent.tau - ref.tau) <= 1e-9


@pytest.mark.float64
def test_newton_on_a_strongly_connected_network_of_nearly_decoupled_parts():
    """A directed tree of 256 nodes whose leaves feed the root back with weight 1e-3: strongly
    connected, so `auto` solves the whole operator by Newton (a large graph of small hop
    radius). Its first point, from the nonlinear power iteration, once went to 1e-4, where
    the eigen-solve did not converge; now the bracket straddles 1, by solves of rho from the
    operator's own start."""
    m = _tree_model(256, 1, back=1e-3)
    r = jc.tau_dagger(m)
    assert r.method == "newton"
    lo, hi = r.bracket
    assert hi - lo <= 1e-9 * hi
    assert jc.spectral_radius(m, lo).rho < 1.0 <= jc.spectral_radius(m, hi).rho


@pytest.mark.float64
def test_auto_retries_a_failed_newton_by_brent_on_a_large_iid_state(monkeypatch):
    """Under `auto` a Newton root find that fails (here made to) is retried, with a note, on
    an i.i.d. state of any size (it was retried only on small ones; a large one raised): by
    the eigenproblem, and where that fails too (made to), by brent on rho itself."""
    import jaxcons._spectral.iid_forward as fwd
    import jaxcons._spectral.threshold as thr
    from jaxcons._spectral.eigensolve import DENSE_FALLBACK_MAX

    m = jc.IIDModel(jc.erdos_renyi(80, 0.08, 1), 0.7)
    assert m.graph.n**2 > DENSE_FALLBACK_MAX
    ref = jc.tau_dagger(m, method="brent")
    monkeypatch.setattr(fwd, "FORWARD_MIN_N", 1)  # auto takes newton on this graph
    assert thr.threshold_method_of(m) == "newton"

    def failing(*args, **kwargs):
        raise jc.SolverError("made to fail")

    monkeypatch.setattr(thr, "_newton_threshold", failing)
    r = jc.tau_dagger(m)
    assert r.method == "geneig" and "made to fail" in r.note and "(geneig)" in r.note
    assert r.bracket[0] <= ref.tau <= r.bracket[1] or abs(r.tau - ref.tau) <= 1e-9 * ref.tau
    real = thr._host_threshold

    def no_geneig(core, *, method, **kw):
        if method == "geneig":
            raise jc.SolverError("geneig made to fail")
        return real(core, method=method, **kw)

    monkeypatch.setattr(thr, "_host_threshold", no_geneig)
    r = jc.tau_dagger(m)
    assert r.method == "brent" and "found by brent" in r.note and "geneig made to fail" in r.note
    assert r.tau == ref.tau


def _clusters(seed, k, lo, hi):
    """A 2-cycle feeding `k` downstream clusters (directed cycles of `lo` to `hi` nodes with a
    few chords, one edge in each from upstream): not strongly connected, its components
    downstream of several nodes each, so no block is in closed form."""
    rng = np.random.default_rng(seed)
    edges, w, n = [(0, 1), (1, 0)], [1.0, 1.0], 2
    for _ in range(k):
        m, base = int(rng.integers(lo, hi)), n
        for i in range(m):
            edges.append((base + i, base + (i + 1) % m))
            w.append(float(rng.uniform(0.5, 1.5)))
        for _ in range(3):
            a, b = (int(x) for x in rng.integers(0, m, 2))
            if a != b and (a + 1) % m != b and (base + a, base + b) not in edges:
                edges.append((base + a, base + b))
                w.append(float(rng.uniform(0.5, 1.5)))
        edges.append((int(rng.integers(0, n)), base))
        w.append(1.0)
        n += m
    return jc.IIDModel(jc.Graph(n, edges, weights=w), rng.uniform(0.3, 0.9, len(edges)))


@pytest.mark.float64
@pytest.mark.skipif(not os.environ.get("JAXCONS_SLOW"), reason="slow: set JAXCONS_SLOW=1")
def test_brent_does_not_return_the_root_of_an_eigenvalue_below_the_largest():
    """The same on a network of several clusters downstream of a 2-cycle: brent's warm-started
    solves followed a cluster's eigenvalue past the crossing and returned its root, 1e-3 above
    the threshold (the eigenproblem's, whose largest eigenvalue comes from a cold start);
    now refused."""
    m = _clusters(6, 4, 30, 45)
    ref = jc.tau_dagger(m)
    assert ref.method == "geneig"
    with pytest.raises(jc.SolverError, match="not the spectral radius"):
        jc.tau_dagger(m, method="brent")
    assert (
        jc.spectral_radius(m, ref.bracket[0]).rho < 1.0 <= jc.spectral_radius(m, ref.bracket[1]).rho
    )
