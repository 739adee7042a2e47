"""The host Krylov-Schur of the i.i.d. Newton root find (`_spectral/host_krylov.py`) and its
first point (`IIDForward.power_start`) against dense references: eigenvalues of explicit
matrices, the restart path, and the forward operator's parts."""

from __future__ import annotations

import numpy as np
import pytest

import jaxcons as jc
from jaxcons._errors import SolverError
from jaxcons._spectral.host_krylov import perron_krylov
from jaxcons._spectral.iid_forward import IIDForward
from jaxcons._spectral.operators import model_core


def _clustered(rng, n, top=(1.0, 0.999, 0.998)):
    """A nonnegative-spectrum nonsymmetric matrix with eigenvalues `top` clustered at the top
    (the shape of `T_tau` on a large graph) and the rest in [0, 0.8]."""
    lam = np.concatenate([top, rng.uniform(0.0, 0.8, n - len(top))])
    X = rng.standard_normal((n, n)) + 3.0 * np.eye(n)
    return X @ np.diag(lam) @ np.linalg.inv(X), lam


def _dense_top(M):
    w, v = np.linalg.eig(M)
    i = int(np.argmax(w.real))
    return float(w[i].real), np.real(v[:, i])


@pytest.mark.parametrize("m", [8, 20])
def test_perron_pair_of_an_explicit_matrix(m):
    # m = 8 with three clustered top eigenvalues restarts many times (the restart path)
    rng = np.random.default_rng(1)
    M, lam = _clustered(rng, 80)
    rho, x, apps, est = perron_krylov(lambda v: M @ v, (80,), np.ones(80), tol=1e-12, m=m)
    ref, vref = _dense_top(M)
    assert abs(rho - ref) <= 1e-11 and est <= 1e-12
    assert np.linalg.norm(M @ x - rho * x) <= 1e-10
    assert abs(abs(np.vdot(x, vref)) / np.linalg.norm(vref) - 1.0) <= 1e-9
    assert m == 20 or apps > m  # the small basis restarted
    # a start at the eigenvector to rounding stops at the first check (two applications)
    x0 = x + 1e-15 * rng.standard_normal(80)
    _, _, few, _ = perron_krylov(lambda v: M @ v, (80,), x0, tol=1e-12, m=m)
    assert few == 2


def test_non_convergence_is_an_error():
    rng = np.random.default_rng(3)
    M, _ = _clustered(rng, 60)
    with pytest.raises(SolverError, match="did not converge"):
        perron_krylov(lambda v: M @ v, (60,), np.ones(60), tol=1e-14, m=3, max_restarts=2)


def test_parts_and_power_start_of_the_forward_operator():
    m = jc.IIDModel(jc.erdos_renyi(40, 0.15, 3), 0.6)
    core = model_core(m)
    op = IIDForward(core)
    rng = np.random.default_rng(4)
    S = rng.standard_normal((40, 40))
    S = S + S.T
    J = np.eye(40) - 1.0 / 40
    S = J @ S @ J
    A, B = op.parts(S)
    for t in (0.1, 0.4):  # T_t = I - t A + t^2 B on J S J = S, against the host operator
        np.testing.assert_allclose(S - t * A + t * t * B, core.apply(S, t), atol=1e-12)
    # the nonlinear power iteration: its point is the threshold where its vector is the
    # Perron vector; from J it approaches the threshold
    tau = jc.tau_dagger(m, method="geneig", tol=1e-12).tau
    t0, _, k0 = op.power_start(1, 0.0)
    t, Sk, k = op.power_start(40, 1e-9)
    assert k0 == 1 and 1 < k <= 40
    assert abs(t - tau) < abs(t0 - tau) and abs(t - tau) <= 1e-3 * tau
    assert np.linalg.eigvalsh(Sk).min() >= -1e-12  # T_t preserves the PSD cone
    V = jc.tau_dagger(m, method="newton", tol=1e-12)
    assert abs(V.tau - tau) <= 1e-10 * tau
