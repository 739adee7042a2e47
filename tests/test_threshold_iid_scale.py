"""The fast i.i.d. geneig pieces against independent references: the triangular Sylvester and
Lyapunov solvers against `scipy.linalg.solve_sylvester`, the block-diagonal (normal) and
diagonal (symmetric) paths against the same equations solved densely, and `rho_at_bracket`
against dense eigenvalues of `T_t` at both bracket ends."""

import numpy as np
import pytest
import scipy.linalg as sla

import jaxcons as jc
from jaxcons._spectral import geneig_bracket as gb
from jaxcons._spectral import threshold as thr
from jaxcons._spectral.operators import (
    GenEigIID,
    _block_diagonal_form,
    host_params,
    make_core,
    model_core,
    orthonormal_complement_of_ones,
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
    r = jc.tau_dagger(m)
    assert "first order" in r.note and r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    core = model_core(m)
    for t, v in zip(r.bracket, r.rho_at_bracket, strict=True):
        assert abs(np.max(np.abs(np.linalg.eigvals(core.dense(t)))) - v) < 1e-12


def test_forward_bracket_solve_is_capped(monkeypatch):
    # a cycle's forward operator has little spectral gap: from a cold start one restart of the
    # small basis cannot reach the tolerance; the attempt stops there (nan) and counts its work
    monkeypatch.setattr(gb, "FORWARD_MAX_RESTARTS", 1)
    core = model_core(jc.IIDModel(jc.cycle(30), 0.6))
    tau = jc.tau_dagger(jc.IIDModel(jc.cycle(30), 0.6)).tau
    rlo, rhi, apps = gb.forward_bracket_rho(core, 0.999 * tau, 1.001 * tau, core.start(), 1e-12)
    assert np.isnan(rlo) and np.isnan(rhi)
    assert 0 < apps <= 4 * gb.FORWARD_NCV
