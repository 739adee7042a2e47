"""The fast i.i.d. geneig pieces against independent references: the triangular Sylvester and
Lyapunov solvers against `scipy.linalg.solve_sylvester`, the block-diagonal (normal) and
diagonal (symmetric) paths against the same equations solved densely, and `rho_at_bracket`
against dense eigenvalues of `T_t` at both bracket ends."""

import numpy as np
import pytest
import scipy.linalg as sla

import jaxcons as jc
from jaxcons._spectral import geneig_bracket as gb
from jaxcons._spectral import iid_forward
from jaxcons._spectral import progress as prog
from jaxcons._spectral import threshold as thr
from jaxcons._spectral.basis import orthonormal_complement_of_ones
from jaxcons._spectral.geneig import GenEigIID
from jaxcons._spectral.operators import host_params, make_core, model_core
from jaxcons._spectral.sylvester import (
    _block_diagonal_form,
    solve_lyapunov_triangular,
    solve_sylvester_triangular,
)


def _quasi_triangular(rng, n, pairs=True):
    """A real Schur form with 2x2 blocks (complex pairs) when `pairs`."""
    M = rng.standard_normal((n, n)) + 0.3 * n * np.eye(n)
    if not pairs:
        M = M + M.T
    T, _ = sla.schur(M, output="real")
    return T


@pytest.mark.parametrize("m,n,block", [(1, 1, 64), (7, 5, 2), (70, 33, 8), (150, 150, 16)])
def test_sylvester_solver_matches_scipy(m, n, block):
    rng = np.random.default_rng(m + n)
    A, B = _quasi_triangular(rng, m), _quasi_triangular(rng, n)
    assert m < 3 or np.any(np.diag(A, -1) != 0)  # 2x2 blocks present
    C = rng.standard_normal((m, n))
    X = solve_sylvester_triangular(A, B, C, block=block)
    ref = sla.solve_sylvester(A, B.T, C)  # A X + X B' = C
    np.testing.assert_allclose(X, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    # a zero off-diagonal block skips its product: the same solution
    A[: m // 2, m // 2 + 1 :] = 0.0
    X = solve_sylvester_triangular(A, B, C, block=block)
    np.testing.assert_allclose(X, sla.solve_sylvester(A, B.T, C), atol=1e-10)


@pytest.mark.parametrize("n,block", [(5, 64), (40, 4), (129, 16)])
def test_lyapunov_solver_matches_scipy_and_is_symmetric(n, block):
    rng = np.random.default_rng(n)
    T = _quasi_triangular(rng, n)
    C = rng.standard_normal((n, n))
    C = C + C.T
    X = solve_lyapunov_triangular(T, C, block=block)
    ref = sla.solve_sylvester(T, T.T, C)
    np.testing.assert_allclose(X, ref, atol=1e-11 * np.abs(ref).max())
    assert np.array_equal(X, X.T)


def test_block_diagonal_form_and_solver():
    # a normal matrix (orthogonal times block-diagonal rotation-scalings, plus real values):
    # its real Schur form is block diagonal to rounding, and the blockwise solver is exact
    rng = np.random.default_rng(5)
    blocks = [np.array([[2.0]]), np.array([[1.0, 0.7], [-0.7, 1.0]]), np.array([[3.0]])]
    blocks += [np.array([[0.5, 2.0], [-2.0, 0.5]]), np.array([[0.2, 0.1], [-0.1, 0.2]])]
    D = sla.block_diag(*blocks)
    Q, _ = np.linalg.qr(rng.standard_normal((D.shape[0],) * 2))
    M = Q @ D @ Q.T
    T, Z = sla.schur(M, output="real")
    Tb, Zb, bd = _block_diagonal_form(T, Z)
    np.testing.assert_allclose(Zb @ Tb @ Zb.T, M, atol=1e-12)
    assert bd.n1 == 2 and bd.nb == 3
    C = rng.standard_normal(M.shape)
    np.testing.assert_allclose(bd.solve(C), sla.solve_sylvester(Tb, Tb.T, C), atol=1e-12)
    bt = bd.transposed()
    np.testing.assert_allclose(bt.solve(C), sla.solve_sylvester(Tb.T, Tb, C), atol=1e-12)
    Y = rng.standard_normal(M.shape)
    np.testing.assert_allclose(bd.sandwich(Y), Tb @ Y @ Tb.T, atol=1e-12)
    # a non-normal matrix is not taken for block diagonal
    T2, Z2 = sla.schur(rng.standard_normal((9, 9)), output="real")
    assert _block_diagonal_form(T2, Z2) is None


def _graphs():
    return {
        "cycle (normal)": jc.cycle(11),
        "path (symmetric)": jc.path(9),
        "er (general)": jc.erdos_renyi(13, 0.3, 1),
    }


@pytest.mark.parametrize("name", list(_graphs()))
def test_geneig_operator_matches_a_dense_reference(name):
    # A^{-1} B on S = U Y U' against: C = J (Lq S Lq' + D(S)) J from the host operator at
    # tau = 1, and the Lyapunov solve of V' Lq V in the plain basis by scipy
    g = _graphs()[name]
    core = make_core(host_params(jc.IIDModel(g, 0.7)))
    ge = GenEigIID(core)
    assert ge.block_diagonal == (name != "er (general)")
    n = g.n
    V = orthonormal_complement_of_ones(n)
    np.testing.assert_allclose(ge.U.T @ ge.U, np.eye(n - 1), atol=1e-13)
    np.testing.assert_allclose(V @ V.T @ ge.U, ge.U, atol=1e-13)  # inside 1-perp
    Lq = core.dense_lq()
    J = np.eye(n) - 1.0 / n
    M = V.T @ Lq @ V
    rng = np.random.default_rng(2)
    Y = rng.standard_normal(ge.state_shape)
    Y = Y + Y.T
    S = ge.to_full(Y)
    A = J @ (Lq @ S + S @ Lq.T) @ J
    B = core.apply(S, 1.0) - S + A  # T_1(S) = S - A(S) + B(S)
    X = V @ sla.solve_sylvester(M, M.T, V.T @ B @ V) @ V.T
    np.testing.assert_allclose(ge.to_full(ge.apply(Y)), X, atol=1e-11 * np.abs(X).max())
    # the adjoint A^{-*} B^*: <A^{-*} B^* Z, A Y> = <Z, B Y>
    Z = rng.standard_normal(ge.state_shape)
    Z = Z + Z.T
    lhs = np.vdot(ge.adjoint(Z), ge.T @ Y + Y @ ge.T.T)  # <A^{-*} B^* Z, A Y> = <Z, B Y>
    rhs = np.vdot(Z, ge.b(Y))
    assert abs(lhs - rhs) <= 1e-11 * max(1.0, abs(rhs))


@pytest.mark.parametrize("name", list(_graphs()))
def test_geneig_threshold_straddled_by_dense_rho(name):
    # rho(T_t) of the dense N^2 x N^2 matrix is below 1 just under tau_dagger and above just
    # over it (a relative 1e-8 either side: far above the eigenvalue rounding); the cycle
    # also against its closed form N / (N - 1 + q)
    g = _graphs()[name]
    m = jc.IIDModel(g, 0.7)
    tau = jc.tau_dagger(m, method="geneig", verify=False).tau
    core = model_core(m)
    rho = [np.max(np.abs(np.linalg.eigvals(core.dense(tau * f)))) for f in (1 - 1e-8, 1 + 1e-8)]
    assert rho[0] < 1 < rho[1]
    if name.startswith("cycle"):
        assert abs(tau - g.n / (g.n - 1 + 0.7)) < 1e-12


def test_rho_at_bracket_evaluated_on_the_forward_operator(monkeypatch):
    # above GENEIG_VERIFY_N nodes rho at the bracket ends is evaluated on the forward operator
    # where it converges within its cap (a well-connected graph); against dense eigenvalues
    monkeypatch.setattr(thr, "GENEIG_VERIFY_N", 3)
    m = jc.IIDModel(jc.erdos_renyi(18, 0.3, 2), 0.8)
    r = jc.tau_dagger(m)
    lo, hi = r.bracket
    assert r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    assert "first order" not in r.note
    core = model_core(m)
    for t, v in zip((lo, hi), r.rho_at_bracket, strict=True):
        dense = np.max(np.abs(np.linalg.eigvals(core.dense(t))))
        assert abs(dense - v) < 1e-12
        assert (dense < 1) == (t == lo)


def test_rho_at_bracket_falls_back_to_first_order(monkeypatch):
    # where the forward values do not resolve the bracket (here: a margin no value can pass)
    # the first-order values from the Perron pair are used; both agree with the dense rho
    monkeypatch.setattr(thr, "GENEIG_VERIFY_N", 3)
    monkeypatch.setattr(gb, "RESOLVE_ABS", 1.0)
    m = jc.IIDModel(jc.cycle(14), 0.6)
    r = jc.tau_dagger(m, method="geneig")
    assert "first order" in r.note and r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    core = model_core(m)
    for t, v in zip(r.bracket, r.rho_at_bracket, strict=True):
        assert abs(np.max(np.abs(np.linalg.eigvals(core.dense(t)))) - v) < 1e-12


def test_uniform_left_vector_of_a_directed_cycle():
    # on a directed cycle T_tau^* J = J at the threshold N / (N - 1 + q): the one-application
    # left pair of geneig's adjoint is J, checked against the transposed dense N^2 x N^2
    # matrix; on an er graph J is not the left vector and the check declines (None)
    n, q = 12, 0.6
    core = model_core(jc.IIDModel(jc.cycle(n), q))
    ge = GenEigIID(core)
    tau = n / (n - 1 + q)
    left = thr._uniform_left(ge.adjoint, ge.start(), 1.0 / tau, 1e-10)
    assert left is not None and abs(left.rho - 1.0 / tau) <= 1e-12 / tau
    U = ge.to_full(left.vector)
    J = np.eye(n) - 1.0 / n
    np.testing.assert_allclose(U / U[0, 0], J / J[0, 0], atol=1e-12)
    K = core.dense(tau)
    np.testing.assert_allclose(K.T @ U.ravel(), U.ravel(), atol=1e-12 * np.abs(U).max())
    er = model_core(jc.IIDModel(jc.erdos_renyi(12, 0.3, 2), q))
    ge = GenEigIID(er)
    mu = thr.solve_radius(ge.apply, ge.state_shape, ge.start(), method="arnoldi", tol=1e-12).rho
    assert thr._uniform_left(ge.adjoint, ge.start(), mu, 1e-8) is None


def test_forward_bracket_solve_is_capped(monkeypatch):
    # a cycle's forward operator has little spectral gap: from a cold start one restart of the
    # small basis cannot reach the tolerance; the attempt stops there (nan) and counts its work
    monkeypatch.setattr(gb, "FORWARD_MAX_RESTARTS", 1)
    core = model_core(jc.IIDModel(jc.cycle(30), 0.6))
    tau = jc.tau_dagger(jc.IIDModel(jc.cycle(30), 0.6)).tau
    rlo, rhi, apps = gb.forward_bracket_rho(core, 0.999 * tau, 1.001 * tau, core.start(), 1e-12)
    assert np.isnan(rlo) and np.isnan(rhi)
    assert 0 < apps <= 4 * gb.FORWARD_NCV


# ------------------------------------------------------- the Newton root find on T_tau itself


def _undirected(g):
    e = np.asarray(g.edges)
    both = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    return jc.Graph.from_edges(both, n=g.n)


def _forward_models():
    rng = np.random.default_rng(7)
    er = jc.erdos_renyi(40, 0.15, 3)
    weighted = er.with_weights(rng.uniform(0.5, 2.0, er.num_edges))
    return {
        "cycle": jc.IIDModel(jc.cycle(12), 0.6),
        "path (undirected)": jc.IIDModel(jc.path(10), 0.7),
        "er directed": jc.IIDModel(jc.erdos_renyi(60, 0.1, 1), 0.8),
        "er undirected": jc.IIDModel(_undirected(jc.erdos_renyi(50, 0.06, 2)), 0.5),
        "er weighted, per-edge q": jc.IIDModel(weighted, rng.uniform(0.2, 0.95, er.num_edges)),
    }


def _sym_in_complement(rng, n):
    S = rng.standard_normal((n, n))
    S = S + S.T
    J = np.eye(n) - 1.0 / n
    return J @ S @ J


def _small_models():
    rng = np.random.default_rng(8)
    er = jc.erdos_renyi(14, 0.3, 4)
    weighted = er.with_weights(rng.uniform(0.5, 2.0, er.num_edges))
    return {
        "cycle": jc.IIDModel(jc.cycle(9), 0.6),
        "er undirected": jc.IIDModel(_undirected(jc.erdos_renyi(12, 0.2, 2)), 0.5),
        "er weighted, per-edge q": jc.IIDModel(weighted, rng.uniform(0.2, 0.95, er.num_edges)),
    }


@pytest.mark.parametrize("name", list(_small_models()))
def test_forward_operator_matches_the_dense_matrix(name):
    # IIDForward (two sparse products, symmetrised output) against the N^2 x N^2 matrix
    # (J⊗J) E[W⊗W] (J⊗J) in closed form, and its adjoint against the transpose; dT/dtau and the
    # split T_t = I - t A + t^2 B against the same matrix at three values of t
    m = _small_models()[name]
    core = model_core(m)
    op = iid_forward.IIDForward(core)
    n = core.n
    rng = np.random.default_rng(3)
    S, R = _sym_in_complement(rng, n), _sym_in_complement(rng, n)
    tau, h = 0.37, 1e-4
    K = core.dense(tau)
    np.testing.assert_allclose(op.apply(S, tau).ravel(), K @ S.ravel(), atol=1e-12)
    np.testing.assert_allclose(op.adjoint(R, tau).ravel(), K.T @ R.ravel(), atol=1e-12)
    dK = (core.dense(tau + h) - core.dense(tau - h)) / (2 * h)  # exact: quadratic in tau
    np.testing.assert_allclose(op.dtau(S, tau).ravel(), dK @ S.ravel(), atol=1e-9)
    A, B = op.parts(S)
    for t in (0.1, 0.5, 1.3):
        np.testing.assert_allclose(S - t * A + t * t * B, op.apply(S, t), atol=1e-12)


@pytest.mark.float64
@pytest.mark.parametrize("name", list(_forward_models()))
def test_newton_threshold_matches_geneig(name):
    # the root find on the forward operator and geneig (1 / rho(A^-1 B)) agree to the
    # solvers' tolerance; the newton bracket is straddled by the dense rho where N^2 is small
    m = _forward_models()[name]
    ge = jc.tau_dagger(m, method="geneig", verify=False)
    nt = jc.tau_dagger(m, method="newton")
    assert nt.method == "newton" and ge.method == "geneig"
    assert abs(nt.tau - ge.tau) <= 2e-10 * ge.tau
    lo, hi = nt.bracket
    assert lo < nt.tau < hi and hi - lo <= 1e-10 * hi
    assert nt.rho_at_bracket[0] < 1.0 <= nt.rho_at_bracket[1]
    assert nt.monotone is None and nt.scan == ()  # i.i.d.: the stable set is an interval
    if m.graph.n <= 12:
        core = model_core(m)
        rho = [np.max(np.abs(np.linalg.eigvals(core.dense(t)))) for t in (lo, hi)]
        assert rho[0] < 1.0 <= rho[1] + 1e-14


@pytest.mark.float64
@pytest.mark.parametrize("name", ["er directed", "er weighted, per-edge q"])
def test_slope_and_quadratic_model_against_finite_differences(name):
    # d rho / d tau = <U, T'V> / <U, V> from the forward operator's Perron pair against
    # central differences of rho (dense eigenvalues, a separate code path); the quadratic model
    # <U, T_t V> / <U, V> has rho's value and slope at its point and follows it to second order
    m = _forward_models()[name]
    core = model_core(m)
    op = core.newton_operator()
    tau = 0.8 * jc.tau_dagger(m, method="geneig", verify=False).tau
    f = thr._NewtonRho(op, 1e-13, prog.Tracker())
    rho = f.rho(tau)
    d = f.slope(tau)

    def rho_at(t):
        return thr._core_radius(core, t, method="arnoldi", tol=1e-14).rho

    h = 1e-5 * tau
    fd = (rho_at(tau + h) - rho_at(tau - h)) / (2 * h)
    assert abs(d - fd) <= 1e-6 * abs(fd)
    model = op.quadratic_model(f.u, f.v)
    assert model.valid
    assert abs(model.value(tau) - rho) <= 1e-11
    assert abs(model.slope(tau) - d) <= 1e-9 * abs(d)
    for dt in (0.02, 0.04):  # the model's error is of second order in t - tau
        err = abs(model.value(tau * (1 + dt)) - rho_at(tau * (1 + dt)))
        assert err <= 50.0 * (dt * tau) ** 2 * abs(d) / tau
    # the model's first root a / b is a root of m(t) = 1 other than 0, and root() finds it
    r = model.first_root()
    assert abs(model.value(r) - 1.0) <= 1e-12 and r > 0
    assert abs(model.root(r * 1.01, 0.0, 0.0) - r) <= 1e-12 * r


def test_hop_radius_and_auto_rule_depend_on_the_graph_only():
    cyc = jc.cycle(2000)
    src, dst = np.asarray(cyc.src), np.asarray(cyc.dst)
    assert iid_forward.hop_radius(cyc.n, src, dst) == 1000
    p = jc.path(9)
    assert iid_forward.hop_radius(9, np.asarray(p.src), np.asarray(p.dst)) == 8
    # a node no edge reaches: radius n
    assert iid_forward.hop_radius(4, np.array([0, 1]), np.array([1, 2])) == 4
    assert iid_forward.auto_method(cyc.n, src, dst) == "geneig"  # long cycle: no gap
    er = jc.erdos_renyi(3000, 0.003, 1)
    assert iid_forward.auto_method(er.n, np.asarray(er.src), np.asarray(er.dst)) == "newton"
    small = jc.erdos_renyi(100, 0.1, 1)
    assert iid_forward.auto_method(100, np.asarray(small.src), np.asarray(small.dst)) == "geneig"
    # the rule reads the graph, not q, the weights or the machine: the same for other q
    for q in (0.1, 0.9):
        assert model_core(jc.IIDModel(er, q)).threshold_method == "newton"
        assert model_core(jc.IIDModel(small, q)).threshold_method == "geneig"


@pytest.mark.float64
def test_auto_runs_newton_above_the_size_rule_and_records_it(monkeypatch):
    monkeypatch.setattr(iid_forward, "FORWARD_MIN_N", 30)
    m = _forward_models()["er directed"]
    auto = jc.tau_dagger(m)
    assert auto.method == "newton"
    ge = jc.tau_dagger(m, method="geneig", verify=False)
    assert abs(auto.tau - ge.tau) <= 2e-10 * ge.tau
    assert jc.tau_dagger(_forward_models()["path (undirected)"]).method == "geneig"
    assert jc.tau_dagger(_forward_models()["cycle"]).method == "circulant"


@pytest.mark.float64
def test_newton_gradient_matches_geneig_gradient():
    # the implicit derivative with the forward operator's Perron pair (method="newton") equals
    # the one from geneig's, per edge, for q and the weights
    m = _forward_models()["er weighted, per-edge q"]
    gn = jc.threshold_gradient(m, method="newton")
    gg = jc.threshold_gradient(m, method="geneig")
    assert abs(gn.tau - gg.tau) <= 2e-10 * gg.tau
    np.testing.assert_allclose(gn.d_q, gg.d_q, rtol=1e-6, atol=1e-9 * np.abs(gg.d_q).max())
    np.testing.assert_allclose(
        gn.d_weights, gg.d_weights, rtol=1e-6, atol=1e-9 * np.abs(gg.d_weights).max()
    )


@pytest.mark.float64
@pytest.mark.parametrize("name", ["er undirected", "er weighted, per-edge q"])
def test_forward_operator_and_krylov_same_bits_whatever_the_threads(name, monkeypatch):
    # the tiled assembly, the row-block sparse products and the chunked reductions, cut far
    # finer than in use (partial tiles and chunks), against the dense N^2 x N^2 matrix, and
    # bitwise the same for one and three pool threads: the operator, the Krylov-Schur pair
    # and the inner products (BLAS's dot splits its sums by thread count, these do not)
    from jaxcons._spectral import fixed_sums
    from jaxcons._spectral.host_krylov import perron_krylov

    m = _small_models()[name]
    core = model_core(m)
    n = core.n
    monkeypatch.setattr(iid_forward, "_TILE", 5)
    monkeypatch.setattr(iid_forward, "_SPLIT_MIN_ROWS", 2)
    monkeypatch.setattr(fixed_sums, "_PARALLEL_MIN", 0)
    monkeypatch.setattr(fixed_sums, "CHUNK", 7)
    rng = np.random.default_rng(5)
    S, R = _sym_in_complement(rng, n), _sym_in_complement(rng, n)
    tau = 0.31
    K = core.dense(tau)
    runs = []
    for threads in (1, 3):
        monkeypatch.setattr(fixed_sums, "POOL_THREADS", threads)
        monkeypatch.setattr(iid_forward, "POOL_THREADS", threads)
        op = iid_forward.IIDForward(core)
        assert len(op._rows[0]) == threads
        out = [op.apply(S, tau), op.adjoint(R, tau), op.dtau(S, tau), *op.parts(S)]
        np.testing.assert_allclose(out[0].ravel(), K @ S.ravel(), atol=1e-12)
        np.testing.assert_allclose(out[1].ravel(), K.T @ R.ravel(), atol=1e-12)
        assert all(np.array_equal(x, x.T) for x in out)  # exactly symmetric
        rho, x, apps, _ = perron_krylov(
            lambda v: op.apply(v, tau), (n, n), op.start(), tol=1e-10, m=6
        )
        out += [np.array([rho]), x, np.array([fixed_sums.fdot(S, R)])]
        runs.append(out)
    assert all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))
    dense = np.linalg.eigvals(K)
    assert abs(rho - dense.real.max()) <= 1e-9
