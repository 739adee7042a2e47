"""Second-moment operators and spectral radius against brute-force enumeration of subgraphs."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs, zoo
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxcons as jc
from jaxcons._spectral.geneig import GenEigIID
from jaxcons._spectral.jax_apply import iid_apply_jax, markov_apply_jax
from jaxcons._spectral.operators import host_params, make_core
from jaxcons._spectral.sylvester import solve_sylvester_triangular


# ------------------------------------------------------------------ brute force (enumeration)
def bf_expected_kron(graph, q, tau):
    """E[W⊗W] = sum over the 2^E subgraphs of P(s) W_s⊗W_s (i.i.d. edges)."""
    Le = edge_laplacians_np(graph)
    q = np.broadcast_to(np.asarray(q, float), (graph.num_edges,))
    n = graph.n
    out = np.zeros((n * n, n * n))
    for s in subgraphs(graph.num_edges):
        prob = np.prod(np.where(s, q, 1 - q))
        W = np.eye(n) - tau * np.tensordot(s.astype(float), Le, 1)
        out += prob * np.kron(W, W)
    return out


def bf_rho_iid(graph, q, tau):
    n = graph.n
    J = np.eye(n) - 1.0 / n
    return np.abs(np.linalg.eigvals(bf_expected_kron(graph, q, tau) @ np.kron(J, J))).max()


def bf_markov_matrix(graph, p, q, tau):
    """Gamma Theta with Gamma = diag(W_s⊗W_s), Theta = Pi'⊗(J⊗J), Pi the full M x M chain."""
    E, n = graph.num_edges, graph.n
    p = np.broadcast_to(np.asarray(p, float), (E,))
    q = np.broadcast_to(np.asarray(q, float), (E,))
    modes = subgraphs(E)
    M = len(modes)
    Pi = np.ones((M, M))
    for a, b in itertools.product(range(M), range(M)):
        for e in range(E):
            sa, sb = modes[a][e], modes[b][e]
            Pe = [[1 - q[e], q[e]], [p[e], 1 - p[e]]]
            Pi[a, b] *= Pe[int(sa)][int(sb)]
    Le = edge_laplacians_np(graph)
    J = np.eye(n) - 1.0 / n
    n2 = n * n
    Gamma = np.zeros((M * n2, M * n2))
    for k, s in enumerate(modes):
        W = np.eye(n) - tau * np.tensordot(s.astype(float), Le, 1)
        Gamma[k * n2 : (k + 1) * n2, k * n2 : (k + 1) * n2] = np.kron(W, W)
    Theta = np.kron(Pi.T, np.kron(J, J))
    return Gamma @ Theta


def bf_rho_markov(graph, p, q, tau):
    return np.abs(np.linalg.eigvals(bf_markov_matrix(graph, p, q, tau))).max()


IID_CASES = ["paper4", "cycle3", "cycle4", "cycle5", "complete3", "complete4", "path4"]


@pytest.mark.parametrize("name", IID_CASES)
def test_expected_kron_closed_form_matches_enumeration(name):
    g = zoo()[name]
    rng = np.random.default_rng(len(name))
    q = rng.uniform(0.2, 0.9, g.num_edges)  # heterogeneous per-edge q
    w = rng.uniform(0.5, 1.5, g.num_edges)
    g = g.with_weights(w)
    tau = 0.7
    op = jc.second_moment_operator(jc.IIDModel(g, q), tau)
    np.testing.assert_allclose(op.expected_kron(), bf_expected_kron(g, q, tau), atol=1e-13)
    S = rng.standard_normal((g.n, g.n))
    np.testing.assert_allclose(op.apply(S).ravel(), op.dense() @ S.ravel(), atol=1e-12)
    # rho of the closed-form operator: dense, power and Arnoldi all equal the brute force
    ref = bf_rho_iid(g, q, tau)
    for method in ("dense", "power", "arnoldi"):
        r = jc.spectral_radius(jc.IIDModel(g, q), tau, method=method)
        assert r.method == method and r.converged
        assert abs(r.rho - ref) < 1e-9, (method, r.rho, ref)


def test_adjoint_is_the_adjoint_on_centred_matrices():
    for model in (
        jc.IIDModel(jc.paper4(), [0.3, 0.5, 0.7, 0.9]),
        jc.MarkovModel(jc.cycle(4), p=[0.2, 0.4, 0.5, 0.7], q=[0.6, 0.5, 0.3, 0.8]),
    ):
        op = jc.second_moment_operator(model, 0.8)
        rng = np.random.default_rng(0)
        X, Y = rng.standard_normal((2,) + op.state_shape)

        def cen(A):
            return (
                A
                - A.mean(-1, keepdims=True)
                - A.mean(-2, keepdims=True)
                + A.mean((-1, -2), keepdims=True)
            )  # noqa: E731

        X, Y = cen(X), cen(Y)
        assert abs(np.vdot(Y, op.apply(X)) - np.vdot(op.adjoint(Y), X)) < 1e-12


MARKOV_CASES = [
    ("paper4", 0.6, 0.9, True),
    ("cycle3", 0.6, 0.9, True),
    ("cycle4", 0.3, 0.5, True),
    ("cycle5", 0.6, 0.9, False),
    ("complete3", 0.5, 0.8, True),
    ("path4", 0.4, 0.7, False),
]


@pytest.mark.parametrize("name,p,q,eig", MARKOV_CASES)
def test_markov_operator_matches_full_gamma_theta(name, p, q, eig):
    g = zoo()[name]
    rng = np.random.default_rng(7)
    pe = np.clip(p + 0.1 * rng.standard_normal(g.num_edges), 0.05, 0.95)
    qe = np.clip(q + 0.1 * rng.standard_normal(g.num_edges), 0.05, 0.95)
    tau = 0.9
    model = jc.MarkovModel(g, pe, qe)
    # the operator is Theta Gamma (apply W_s, then mix with Pi'), built here from the full Pi
    op = jc.second_moment_operator(model, tau)
    X = rng.standard_normal(op.state_shape)
    J = np.eye(g.n) - 1 / g.n
    Theta = np.kron(bf_markov_pi_t(g, pe, qe), np.kron(J, J))
    TG = Theta @ bf_gamma(g, tau)
    np.testing.assert_allclose(op.apply(X).ravel(), TG @ X.ravel(), atol=1e-12)
    if eig:  # Theta Gamma is similar to Gamma Theta: the same spectral radius
        ref = np.abs(np.linalg.eigvals(bf_markov_matrix(g, pe, qe, tau))).max()
        methods = ("dense", "arnoldi") if op.size <= 256 else ("arnoldi",)
        for method in methods:
            r = jc.spectral_radius(model, tau, method=method)
            assert abs(r.rho - ref) < 1e-9, (method, r.rho, ref)


def bf_markov_pi_t(g, p, q):
    modes = subgraphs(g.num_edges)
    M = len(modes)
    Pi = np.ones((M, M))
    for a, b in itertools.product(range(M), range(M)):
        for e in range(g.num_edges):
            Pe = [[1 - q[e], q[e]], [p[e], 1 - p[e]]]
            Pi[a, b] *= Pe[int(modes[a][e])][int(modes[b][e])]
    return Pi.T


def bf_gamma(g, tau):
    Le = edge_laplacians_np(g)
    n2 = g.n * g.n
    modes = subgraphs(g.num_edges)
    out = np.zeros((len(modes) * n2,) * 2)
    for k, s in enumerate(modes):
        W = np.eye(g.n) - tau * np.tensordot(s.astype(float), Le, 1)
        out[k * n2 : (k + 1) * n2, k * n2 : (k + 1) * n2] = np.kron(W, W)
    return out


def test_markov_with_p_plus_q_one_has_the_iid_radius():
    g = jc.paper4()
    q = np.array([0.3, 0.5, 0.6, 0.8])
    for tau in (0.6, 1.1):
        a = jc.spectral_radius(jc.MarkovModel(g, 1 - q, q), tau).rho
        b = jc.spectral_radius(jc.IIDModel(g, q), tau).rho
        assert abs(a - b) < 1e-12


def test_dense_and_matrix_free_agree_on_a_larger_graph():
    g = jc.erdos_renyi(17, 0.25, 3)  # state 289 > 256 numbers: auto is matrix-free
    m = jc.IIDModel(g, 0.6)
    dense = jc.spectral_radius(m, 0.3, method="dense")
    for method in ("power", "arnoldi", "auto"):
        r = jc.spectral_radius(m, 0.3, method=method)
        assert abs(r.rho - dense.rho) < 1e-9 and r.residual < 1e-9
    assert jc.spectral_radius(m, 0.3).method in ("power", "power+arnoldi")


def test_blocked_sylvester_solver():
    rng = np.random.default_rng(1)
    import scipy.linalg as sla

    for n in (5, 70, 150):
        T, _ = sla.schur(rng.standard_normal((n, n)) + 0.3 * n * np.eye(n), output="real")
        C = rng.standard_normal((n, n))
        X = solve_sylvester_triangular(T, T, C, block=16)
        np.testing.assert_allclose(T @ X + X @ T.T, C, atol=1e-10)


def test_geneig_pieces_satisfy_the_fixed_point_identity():
    """On S = J S J: T_tau(S) = S - tau A(S) + tau^2 B(S), and A^{-1}B via Schur coordinates."""
    g = jc.paper4().with_weights([1.0, 0.5, 2.0, 1.5])
    core = make_core(host_params(jc.IIDModel(g, [0.4, 0.6, 0.7, 0.5])))
    ge = GenEigIID(core)
    rng = np.random.default_rng(3)
    Y = rng.standard_normal(ge.state_shape)
    Y = Y + Y.T
    S = ge.to_full(Y)
    Lq = core.dense_lq()
    J = np.eye(g.n) - 1 / g.n
    A = J @ (Lq @ S + S @ Lq.T) @ J
    B = core.apply(S, 1.0) - S + A  # tau = 1: T(S) = S - A(S) + B(S)
    np.testing.assert_allclose(ge.to_full(ge.apply(Y)), _solve_A(ge, B), atol=1e-12)
    # adjoint of A^{-1}B w.r.t. the Frobenius product is B^* A^{-*}; ge.adjoint is A^{-*} B^*
    Z = rng.standard_normal(ge.state_shape)
    lhs = np.vdot(Z, ge.apply(Y))
    Aadj_inv_Z = _solve_A_adj(ge, Z)
    rhs = np.vdot(Aadj_inv_Z, ge.from_full(core.apply(S, 1.0) - S + A))
    assert abs(lhs - rhs) < 1e-10


def _solve_A(ge, C_full):
    return ge.to_full(solve_sylvester_triangular(ge.T, ge.T, ge.from_full(C_full)))


def _solve_A_adj(ge, Z):
    X = solve_sylvester_triangular(ge.Tt_rev, ge.Tt_rev, Z[::-1, ::-1])
    return X[::-1, ::-1]


@pytest.mark.float64
def test_jax_operators_match_host():
    g = jc.paper4().with_weights([1.0, 0.5, 2.0, 1.5])
    q = np.array([0.4, 0.6, 0.7, 0.5])
    p = np.array([0.3, 0.2, 0.5, 0.6])
    rng = np.random.default_rng(0)
    core = make_core(host_params(jc.IIDModel(g, q)))
    S = rng.standard_normal((4, 4))
    # compiled, as the solvers run them (op by op, every operation would compile on its own)
    iid = jax.jit(lambda w, q, s, S: iid_apply_jax(w, q, s, S, n=4, src=core.src, dst=core.dst))
    out = iid(jnp.asarray(g.weights), jnp.asarray(q), 0.8, jnp.asarray(S))
    np.testing.assert_allclose(np.asarray(out), core.apply(S, 0.8), atol=1e-13)
    mc = make_core(host_params(jc.MarkovModel(g, p, q)))
    X = rng.standard_normal(mc.state_shape)
    markov = jax.jit(
        lambda w, p, q, s, X: markov_apply_jax(w, p, q, s, X, n=4, src=mc.src, dst=mc.dst)
    )
    out = markov(jnp.asarray(g.weights), jnp.asarray(p), jnp.asarray(q), 0.8, jnp.asarray(X))
    np.testing.assert_allclose(np.asarray(out), mc.apply(X, 0.8), atol=1e-13)


@pytest.mark.float64
def test_spectral_radius_value_gradient_matches_finite_differences():
    g = jc.paper4()
    f = lambda q, t: jc.spectral_radius_value(jc.IIDModel(g, q), t)  # noqa: E731
    dq, dt = jax.grad(f, argnums=(0, 1))(0.5, 1.0)
    h = 1e-5
    fd_q = (f(0.5 + h, 1.0) - f(0.5 - h, 1.0)) / (2 * h)
    fd_t = (f(0.5, 1.0 + h) - f(0.5, 1.0 - h)) / (2 * h)
    assert abs(dq - fd_q) < 1e-4 * abs(fd_q) and abs(dt - fd_t) < 1e-4 * abs(fd_t)


def test_markov_memory_refused_before_work():
    g = jc.complete(6)  # |E| = 30: 2^30 * 36 numbers
    with pytest.raises(jc.ProblemTooLargeError, match=r"2\^30 \* 6\^2"):
        jc.spectral_radius(jc.MarkovModel(g, 0.5, 0.5), 1.0)
    with pytest.raises(jc.ProblemTooLargeError, match="GiB"):
        jc.tau_dagger(jc.MarkovModel(jc.paper4(), 0.5, 0.5), max_bytes=1000)


def test_bad_arguments():
    m = jc.IIDModel(jc.paper4(), 0.5)
    with pytest.raises(jc.InputError, match="tau"):
        jc.spectral_radius(m, -1.0)
    with pytest.raises(jc.InputError, match="method must be one of"):
        jc.spectral_radius(m, 1.0, method="qr")


# ------------------------------------------------------------------ random digraphs (hypothesis)
@st.composite
def small_digraphs(draw, max_n=4, max_edges=6):
    """A random digraph with a spanning tree (a random directed path added when needed)."""
    n = draw(st.integers(3, max_n))
    pairs = [(j, i) for j in range(n) for i in range(n) if i != j]
    chosen = draw(st.lists(st.sampled_from(pairs), min_size=n - 1, max_size=max_edges, unique=True))
    g = jc.Graph(n, chosen)
    if not g.has_spanning_tree():
        perm = draw(st.permutations(range(n)))
        g = jc.Graph(n, [(perm[k], perm[k + 1]) for k in range(n - 1)])
    E = g.num_edges
    q = draw(st.lists(st.floats(0.15, 0.95), min_size=E, max_size=E))
    w = draw(st.lists(st.floats(0.5, 2.0), min_size=E, max_size=E))
    return g.with_weights(w), np.array(q)


@settings(max_examples=8, deadline=None)
@given(small_digraphs(), st.floats(0.1, 1.5))
def test_random_digraphs_rho_and_threshold_iid(gq, tau):
    g, q = gq
    m = jc.IIDModel(g, q)
    assert abs(jc.spectral_radius(m, tau).rho - bf_rho_iid(g, q, tau)) < 1e-9
    t = jc.tau_dagger(m).tau
    assert bf_rho_iid(g, q, t * (1 - 1e-7)) < 1 < bf_rho_iid(g, q, t * (1 + 1e-7))


@settings(max_examples=5, deadline=None)
@given(small_digraphs(max_n=3, max_edges=4), st.floats(0.1, 0.9))
def test_random_digraphs_rho_and_threshold_markov(gq, p):
    g, q = gq
    m = jc.MarkovModel(g, p, q)
    assert abs(jc.spectral_radius(m, 0.7).rho - bf_rho_markov(g, p, q, 0.7)) < 1e-9
    t = jc.tau_dagger(m).tau
    assert bf_rho_markov(g, p, q, t * (1 - 1e-7)) < 1 < bf_rho_markov(g, p, q, t * (1 + 1e-7))


def _rho_multiprecision(graph, q, tau, dps=60):
    """rho(E[W⊗W](J⊗J)) with every term formed and the eigenvalues found at `dps` digits:
    the 2^|E| subgraphs enumerated, `W = I - tau L(subgraph)`."""
    import mpmath as mp

    n = graph.n
    with mp.workdps(dps):
        Ls = [mp.matrix(L.tolist()) for L in edge_laplacians_np(graph)]
        qs = [mp.mpf(v) for v in q]
        J = mp.eye(n) - mp.ones(n, n) / n
        EWW = mp.zeros(n * n, n * n)
        for on in subgraphs(graph.num_edges):
            prob = mp.mpf(1)
            L = mp.zeros(n, n)
            for e, b in enumerate(on):
                prob *= qs[e] if b else 1 - qs[e]
                if b:
                    L += Ls[e]
            W = mp.eye(n) - mp.mpf(tau) * L
            for a in range(n):
                for b in range(n):
                    for c in range(n):
                        for d in range(n):
                            EWW[a * n + c, b * n + d] += prob * W[a, b] * W[c, d]
        JJ = mp.zeros(n * n, n * n)
        for a in range(n):
            for b in range(n):
                for c in range(n):
                    for d in range(n):
                        JJ[a * n + c, b * n + d] = J[a, b] * J[c, d]
        ev = mp.eig(EWW * JJ, left=False, right=False)
        return max(abs(v) for v in ev)


@pytest.mark.parametrize(
    "graph, q, taus",
    [
        # one edge close to 0 on a cycle: near tau_dagger the Perron eigenvalue is badly
        # conditioned and rho - 1 is wrong in its leading digits while the residual is tiny
        (jc.cycle(3), [1e-12, 0.5, 0.5], [1.9, 1.99999, 1.99999717167, 2.0, 2.1]),
        (jc.paper4(), [0.5, 0.5, 0.5, 0.5], [0.5, 1.0688, 1.5]),
        (jc.path(3), [0.9, 1e-9, 0.5, 0.5], [0.3, 1.0, 2.2]),
    ],
)
def test_spectral_radius_rounding_bounds_its_error(graph, q, taus):
    """`SpectralRadius.rounding` bounds the error of the dense rho against a 60-digit
    reference, and `|rho - 1| > rounding` tells the side of 1 correctly."""
    model = jc.IIDModel(graph, np.asarray(q))
    for tau in taus:
        r = jc.spectral_radius(model, tau)
        ref = float(_rho_multiprecision(graph, q, tau))
        assert r.method == "dense" and np.isfinite(r.rounding)
        assert abs(r.rho - ref) <= r.rounding, (tau, r.rho, ref, r.rounding)
        if abs(r.rho - 1.0) > r.rounding:
            assert (r.rho > 1.0) == (ref > 1.0)
    well = jc.spectral_radius(jc.IIDModel(jc.paper4(), 0.5), 1.0)
    assert well.rounding < 1e-12  # a well-conditioned eigenvalue: a few units of rounding


def test_iterative_rounding_covers_the_dense_value():
    """Power / Arnoldi: `rounding` (the residual times rho) covers the dense eigenvalue of a
    well-conditioned problem."""
    model = jc.IIDModel(jc.cycle(12), 0.6)
    dense = jc.spectral_radius(model, 1.3, method="dense")
    for method in ("power", "arnoldi"):
        r = jc.spectral_radius(model, 1.3, method=method)
        assert abs(r.rho - dense.rho) <= r.rounding + dense.rounding, (method, r, dense)


def test_spectral_radius_at_a_huge_tau_is_right_or_refused():
    """rho(T_tau) ~ c (tau a)^2: right (tau^2 times the limit) up to tau a = 1e50, refused
    beyond, where the eigen-solvers' norms leave float64 (a power iteration read 0 and gave
    'mean square converges'); the product with the weights is what counts."""
    m = jc.IIDModel(jc.paper4(), 0.5)
    c = jc.spectral_radius(m, 1e6).rho / 1e12
    for tau in (1e20, 1e50):
        assert abs(jc.spectral_radius(m, tau).rho / tau**2 - c) < 1e-5 * c
    markov = jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9)
    cm = jc.spectral_radius(markov, 1e6).rho / 1e12
    assert abs(jc.spectral_radius(markov, 1e50).rho / 1e100 - cm) < 1e-5 * cm
    for model in (m, markov):
        with pytest.raises(jc.InputError, match="above 1e"):
            jc.spectral_radius(model, 1e77)
    light = jc.IIDModel(jc.paper4().with_weights([1e-30] * 4), 0.5)
    assert abs(jc.spectral_radius(light, 1e70).rho / 1e80 - c) < 1e-5 * c
    with jax.enable_x64(True), pytest.raises(jc.InputError, match="above 1e"):
        jc.spectral_radius_value(m, 1e77)  # a concrete tau: the same check
