"""Mean-square thresholds at scale: the compiled Markov operator, the Newton root find, progress,
size refusals before allocation, extreme weights and tiny step sizes."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest
from helpers import zoo
from test_spectral import bf_markov_matrix, bf_rho_markov

import jaxcons as jc
from jaxcons._spectral import compiled, memory
from jaxcons._spectral import geneig_bracket as gb
from jaxcons._spectral import operators as ops
from jaxcons._spectral import progress as prog
from jaxcons._spectral import threshold as thr
from jaxcons._spectral.compiled import CompiledMarkov
from jaxcons._spectral.operators import model_core


def _sym(rng, shape):
    x = rng.standard_normal(shape)
    return x + np.swapaxes(x, -1, -2)


@pytest.mark.parametrize(
    "name,packed,group,chunk",
    [
        ("paper4", True, 3, 8),
        ("cycle3", True, 3, 8),
        ("complete3", True, 2, 1),
        ("paper4", False, 2, 1),
        ("star4", True, 3, 1),
        ("path4", False, 2, 8),
    ],
)
def test_compiled_operator_matches_host_operator_and_enumeration(
    name, packed, group, chunk, monkeypatch
):
    # chunk 1: chunks of two modes, so the mixing runs both on the chunk index and inside
    monkeypatch.setattr(compiled, "CHUNK_BITS", chunk)
    g = zoo()[name]
    rng = np.random.default_rng(7)
    p = rng.uniform(0.2, 0.7, g.num_edges)
    q = rng.uniform(0.3, 0.9, g.num_edges)
    g = g.with_weights(rng.uniform(0.5, 1.5, g.num_edges))
    core = model_core(jc.MarkovModel(g, p, q))
    with jax.enable_x64(True):
        # group 2: mixing groups of 2 edges and 1 or 2 (3 or 4 edges); 3: groups of 3 and 1
        for op in (CompiledMarkov(core, group=group, packed=packed),):
            n1 = g.n - 1
            B = _sym(rng, (op.M, n1, n1))
            Y, R = op.pack(B), op.pack(_sym(rng, (op.M, n1, n1)))
            assert Y.shape == op.state_shape
            # packing is an isometry of the symmetric blocks and unpack inverts it
            np.testing.assert_allclose(op.unpack(Y), B, atol=1e-14)
            assert abs(np.vdot(Y, R) - np.vdot(B, op.unpack(R))) < 1e-11
            tau = 0.8
            # T and T^* against the per-edge NumPy operator on the full (2,)*E + (n, n) state
            np.testing.assert_allclose(
                op.to_full(op.apply(Y, tau)), core.apply(op.to_full(Y), tau), atol=1e-12
            )
            # left vectors map back with `left=True` (U with <U, Q> = <R, coordinates of Q>)
            full_r = op.to_full(R, left=True)
            np.testing.assert_allclose(
                op.to_full(op.adjoint(R, tau), left=True), core.adjoint(full_r, tau), atol=1e-12
            )
            Qf = op.to_full(Y)
            assert abs(np.vdot(full_r, Qf) - np.vdot(R, Y)) < 1e-11
            np.testing.assert_allclose(op.from_full(op.to_full(Y)), Y, atol=1e-12)
            # the left start is the same full matrix in left coordinates
            np.testing.assert_allclose(op.to_full(op.left_start(Y), left=True), Qf, atol=1e-12)
            # the adjoint is the Hilbert-Schmidt adjoint
            assert abs(np.vdot(R, op.apply(Y, tau)) - np.vdot(op.adjoint(R, tau), Y)) < 1e-11
            # dT/dtau against central differences (T is quadratic in tau: exact to rounding)
            h = 1e-4
            fd = (op.apply(Y, tau + h) - op.apply(Y, tau - h)) / (2 * h)
            np.testing.assert_allclose(op.dtau(Y, tau), fd, atol=1e-9)
            # rho on the reduced (packed: symmetric) coordinates equals the enumerated
            # Markov operator's (its Perron vector is symmetric)
            K = thr._dense_from_apply(lambda x, op=op: op.apply(x, tau), op.state_shape)
            rho = np.abs(np.linalg.eigvals(K)).max()
            assert abs(rho - bf_rho_markov(g, p, q, tau)) < 1e-10


_SLOW = pytest.mark.skipif(not os.environ.get("JAXCONS_SLOW"), reason="slow: set JAXCONS_SLOW=1")


@pytest.mark.parametrize(
    "n", [*range(3, 13), pytest.param(13, marks=_SLOW), pytest.param(14, marks=_SLOW)]
)
def test_newton_against_the_host_root_finders_on_markov_cycles(n):
    # the reference is the existing host code path (per-edge NumPy operator, ARPACK): bisection
    # up to cycle:5; above, rho from that path must straddle 1 just around Newton's root (from
    # cycle:12 on, the state has 2^18 numbers or more: the JAX-side Krylov-Schur runs; below
    # cycle:10 the Newton iteration runs on the host operator, from cycle:10 on the compiled one)
    m = jc.MarkovModel(jc.cycle(n), p=0.3, q=0.8)
    nt = jc.tau_dagger(m, tol=1e-10, scan=0)
    assert nt.method == "newton"
    lo, hi = nt.bracket
    assert lo <= nt.tau <= hi and hi - lo <= 1e-10 * hi
    assert nt.rho_at_bracket[0] < 1 <= nt.rho_at_bracket[1]
    if n <= 5:
        bi = jc.tau_dagger(m, method="bisect", tol=1e-10, scan=0)
        assert abs(nt.tau - bi.tau) <= 2e-10 * bi.tau
    else:
        core = model_core(m)
        for t, side in ((nt.tau * (1 - 2e-10), -1), (nt.tau * (1 + 2e-10), 1)):
            r = thr._core_radius(core, t, method="arnoldi", tol=1e-13).rho
            assert (r - 1.0) * side > 0, (n, t, r)
    # fewer eigen-solves than the old Brent path needs evaluations
    assert nt.evaluations <= 8


@pytest.mark.parametrize("name", ["paper4", "complete3", "star4"])
def test_compiled_newton_on_general_graphs_against_enumeration_and_bisection(name, monkeypatch):
    # the compiled operator and the JAX-side Krylov-Schur (forced on these small states) on
    # graphs with edges into and out of the last node, weights and per-edge chains: the root
    # against the enumerated operator and the host bisection
    monkeypatch.setattr(ops.MarkovCore, "compiled_min", 0)
    monkeypatch.setattr(thr, "KRYLOV_JAX_MIN", 0)
    monkeypatch.setattr(compiled, "CHUNK_BITS", 2)
    g = zoo()[name]
    rng = np.random.default_rng(len(name))
    p = rng.uniform(0.2, 0.7, g.num_edges)
    q = rng.uniform(0.3, 0.9, g.num_edges)
    g = g.with_weights(rng.uniform(0.5, 1.5, g.num_edges))
    m = jc.MarkovModel(g, p, q)
    assert isinstance(model_core(m).newton_operator(), CompiledMarkov)
    nt = jc.tau_dagger(m, tol=1e-10, scan=0)
    assert nt.method == "newton" and nt.radius_method == "arnoldi"
    t = nt.tau
    assert bf_rho_markov(g, p, q, t * (1 - 1e-8)) < 1 < bf_rho_markov(g, p, q, t * (1 + 1e-8))
    bi = jc.tau_dagger(m, method="bisect", tol=1e-10, scan=0)
    assert abs(t - bi.tau) <= 2e-10 * bi.tau


def test_markov_guess_slope_is_the_slope_where_the_chain_is_iid():
    # p + q = 1: each edge is on w.p. q at every step whatever it was, so the i.i.d. model of
    # guess_slope is the Markov model itself and its slope is the Markov operator's
    g = zoo()["paper4"]
    g = g.with_weights(np.linspace(0.7, 1.2, g.num_edges))
    q = np.linspace(0.4, 0.8, g.num_edges)
    m = jc.MarkovModel(g, 1.0 - q, q)
    core = model_core(m)
    tau, h = jc.tau_dagger(m, scan=0).tau, 1e-5  # where the slope is positive
    fd = (bf_rho_markov(g, 1 - q, q, tau + h) - bf_rho_markov(g, 1 - q, q, tau - h)) / (2 * h)
    assert abs(core.guess_slope(tau) - fd) < 1e-6 * abs(fd)


def test_rho_slope_against_finite_differences():
    # d rho / d tau = <U, T' V> / <U, V> from the left/right Perron vectors of the compiled
    # operator, against central differences of the host rho (an independent code path)
    g = zoo()["paper4"]
    m = jc.MarkovModel(g, 0.45, 0.7)
    core = model_core(m)
    tau, h = 0.9, 1e-5
    rp = thr._core_radius(core, tau + h, method="dense").rho
    rm = thr._core_radius(core, tau - h, method="dense").rho
    # on the host core (small states) and on the compiled operator (large ones)
    assert core.newton_operator() is core
    with jax.enable_x64(True):
        for op in (core, CompiledMarkov(core)):
            f = thr._NewtonRho(op, 1e-13, prog.Tracker())
            f.rho(tau)
            d = f.slope(tau)
            assert abs(d - (rp - rm) / (2 * h)) < 1e-7, type(op).__name__
    # the i.i.d. operator's dT/dtau too (used by the geneig first-order bracket values)
    ic = model_core(jc.IIDModel(g, 0.6))
    S = _sym(np.random.default_rng(2), (g.n, g.n))
    fd = (ic.apply(S, tau + h) - ic.apply(S, tau - h)) / (2 * h)
    np.testing.assert_allclose(ic.dtau(S, tau), fd, atol=1e-8)


def test_markov_brute_force_small_graphs_newton():
    # the Newton threshold against the enumerated operator: rho < 1 just below, > 1 just above
    for name, p, q in (("paper4", 0.6, 0.9), ("cycle4", 0.3, 0.5)):
        g = zoo()[name]
        t = jc.tau_dagger(jc.MarkovModel(g, p, q), tol=1e-12).tau
        assert bf_rho_markov(g, p, q, t * (1 - 1e-8)) < 1 < bf_rho_markov(g, p, q, t * (1 + 1e-8))
    assert bf_markov_matrix is not None


def test_size_refused_before_allocation_and_choice_independent_of_memory(monkeypatch):
    m = jc.MarkovModel(jc.cycle(16), p=0.3, q=0.8)

    def boom(*a, **k):
        raise AssertionError("allocated before the size check")

    monkeypatch.setattr(memory, "available_bytes", lambda: 1 << 30)
    monkeypatch.setattr(CompiledMarkov, "__init__", boom)
    monkeypatch.setattr(ops.MarkovCore, "__init__", boom)
    with pytest.raises(jc.ProblemTooLargeError) as exc:
        jc.tau_dagger(m)
    msg = str(exc.value)
    assert "2^16 * 16^2" in msg and "GiB" in msg and "doubles" in msg
    assert " s " not in msg and "second" not in msg and "laptop" not in msg
    with pytest.raises(jc.ProblemTooLargeError, match="max_bytes"):
        jc.tau_dagger(m, max_bytes=10**6)
    monkeypatch.undo()
    # the method and the numbers do not depend on the free memory
    small = jc.MarkovModel(jc.cycle(5), p=0.3, q=0.8)
    outs = []
    for free in (1 << 28, 1 << 40):
        monkeypatch.setattr(memory, "available_bytes", lambda free=free: free)
        outs.append(jc.tau_dagger(small, scan=0))
    assert outs[0].method == outs[1].method == "newton"
    assert outs[0].tau == outs[1].tau and outs[0].bracket == outs[1].bracket


@pytest.mark.parametrize("model", ["iid", "markov"])
def test_extreme_weights_scale_exactly(model):
    g0 = zoo()["paper4"]

    def make(a):
        g = g0.with_weights(np.full(g0.num_edges, a))
        return jc.IIDModel(g, 0.5) if model == "iid" else jc.MarkovModel(g, 0.6, 0.9)

    base = jc.tau_dagger(make(1.0), scan=0)
    with np.errstate(over="raise", invalid="raise", divide="raise"):  # no overflow anywhere
        for a in (2.0**600, 1e200, 1e308, 1e150, 1e-150, 2.0**-700):
            r = jc.tau_dagger(make(a), scan=0)
            assert r.bracket[0] > 0 and r.bracket[0] < r.tau <= r.bracket[1]
            assert abs(r.tau * a / base.tau - 1) < 1e-12, (a, r.tau)
            assert r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1]
    # an exact power of two scales bit for bit
    assert jc.tau_dagger(make(2.0**600), scan=0).tau == base.tau * 2.0**-600


def test_geneig_rho_at_bracket_filled_and_first_order_exact(monkeypatch):
    # above GENEIG_VERIFY_N nodes, rho at the bracket ends comes from the Perron pair to first
    # order; on a small graph compare it with the dense rho at both ends
    m = jc.IIDModel(jc.cycle(9), 0.7)
    monkeypatch.setattr(thr, "GENEIG_VERIFY_N", 3)
    # the forward operator's values would resolve this small bracket: refuse them here
    monkeypatch.setattr(gb, "RESOLVE_ABS", 1.0)
    r = jc.tau_dagger(m, method="geneig")
    lo, hi = r.bracket
    assert r.rho_at_bracket[0] < 1 <= r.rho_at_bracket[1] and "first order" in r.note
    core = model_core(m)
    for t, v in zip((lo, hi), r.rho_at_bracket, strict=True):
        assert abs(thr._core_radius(core, t, method="dense").rho - v) < 1e-13
    assert np.isnan(jc.tau_dagger(m, method="geneig", verify=False).rho_at_bracket[0])


def test_progress_reports_remaining_time(monkeypatch):
    monkeypatch.setattr(prog, "PROGRESS_EVERY", 0.0)
    seen = []
    r = jc.tau_dagger(jc.MarkovModel(jc.cycle(6), p=0.3, q=0.8), progress=seen.append)
    assert seen and seen[-1].stage == "done" and seen[-1].solves >= r.evaluations
    assert any(p.remaining is not None and p.remaining >= 0 for p in seen)
    assert "left" in seen[-1].line()
    assert seen[-1].applications >= r.iterations
    with pytest.raises(jc.InputError, match="progress"):
        jc.tau_dagger(jc.IIDModel(jc.cycle(4), 0.5), progress="yes")


def test_cli_progress_notice_and_quiet(monkeypatch, capsys):
    from jaxcons._cli import main
    from jaxcons._cli import threshold as cli

    monkeypatch.setattr(prog, "PROGRESS_EVERY", 0.0)
    monkeypatch.setattr(cli, "LONG_MARKOV_NUMBERS", 10)
    args = ["threshold", "--graph", "cycle:5", "--model", "markov", "--p", "0.3", "--q", "0.8"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "a large solve" in err and "left" in err
    assert main([*args, "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_cli_tiny_tau_decided_by_the_threshold(capsys):
    from jaxcons._cli import main

    for tau in ("1e-17", "1e-300"):
        args = ["threshold", "--graph", "paper4", "--q", "0.5", "--tau", tau, "--json", "-"]
        assert main(args) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["mean_square_consensus"] is True and "rounding" in out["decided_by"]
    assert main(["threshold", "--graph", "paper4", "--q", "0.5", "--tau", "1e-17"]) == 0
    text = capsys.readouterr().out
    assert "mean square converges" in text and "does not converge" not in text


def _matvec(x, A):
    return A @ x


def test_perron_arnoldi_against_dense_eig_and_true_residual():
    # a nonsymmetric positive matrix: the Perron root and vector against numpy's eig; the
    # residual returned with true_residual is |A x - rho x| / rho, recomputed here; a basis
    # smaller than the dimension restarts (Krylov-Schur) and still converges
    from jaxcons._spectral.krylov import perron_arnoldi

    rng = np.random.default_rng(3)
    A = rng.uniform(0.0, 1.0, (40, 40))
    vals, vecs = np.linalg.eig(A)
    i = int(np.argmax(vals.real))
    with jax.enable_x64(True):
        import jax.numpy as jnp

        for m, true in ((6, True), (12, False)):
            rho, x, apps, res = perron_arnoldi(
                _matvec, (jnp.asarray(A),), (40,), np.ones(40), tol=1e-12, m=m, true_residual=true
            )
            assert abs(rho - vals[i].real) < 1e-10 * vals[i].real
            ref = np.real(vecs[:, i]) / np.linalg.norm(vecs[:, i])
            assert min(np.linalg.norm(x - ref), np.linalg.norm(x + ref)) < 1e-8
            if true:
                assert abs(res - np.linalg.norm(A @ x - rho * x) / rho) < 1e-13
            assert res < 1e-9 and apps >= 2


def test_krylov_restart_in_place_matches_the_product(monkeypatch):
    # the restart rewrites the donated basis block by block: the kept Schur vectors Q V[:m]
    # (rows of Q from keep on are zero), V[m] in row keep, zeros after it; against NumPy, for
    # one block, several blocks, blocks of one column and the unblocked program (a prime
    # size: no divisor large enough)
    from jaxcons._spectral import krylov

    rng = np.random.default_rng(5)
    m = 6
    for size, block in ((48, 1 << 15), (48, 8), (47, 8), (32771, 1 << 15)):
        monkeypatch.setattr(krylov, "RESTART_BLOCK", block)
        krylov._restart.cache_clear()
        V = rng.standard_normal((m + 1, size))
        keep = 3
        Q = np.zeros((m, m))
        Q[:keep] = rng.standard_normal((keep, m))
        ref = np.zeros_like(V)
        ref[:m] = Q @ V[:m]
        ref[keep] = V[m]
        with jax.enable_x64(True):
            import jax.numpy as jnp

            out = krylov._restart(m, size)(jnp.asarray(V), jnp.asarray(Q), keep)
        np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=1e-13)
        assert krylov._block_of(size) == {48: min(48, block), 47: 1, 32771: None}[size]
    krylov._restart.cache_clear()


def test_progress_rate_forgets_the_compilation(monkeypatch):
    # the first application takes long (compilation), then each takes 1 s: once RATE_WINDOW
    # applications have passed, the time per application is 1 s, not the all-time mean
    clock = [0.0]
    monkeypatch.setattr(prog.time, "perf_counter", lambda: clock[0])
    t = prog.Tracker(lambda p: None, every=1e9)
    clock[0] = 100.0
    t.tick()
    assert t.per_application() == 100.0
    for _ in range(prog.RATE_WINDOW):
        clock[0] += 1.0
        t.tick()
    assert t.per_application() == 1.0
    t.planned = 0
    snap = t.snapshot()
    assert snap.remaining == pytest.approx(1.0 * (snap.projected - snap.applications))
    # a finished solve without a new plan counts one planned solve off (the scan's solves)
    t.stage("scan", planned=2)
    t.solve_done()
    assert t.planned == 1
    t.solve_done()
    t.solve_done()
    assert t.planned == 0


def test_newton_size_rule_in_the_refusal_and_the_cli(capsys):
    # the Markov Newton solve is refused by its own rule (NEWTON_COPIES full states), the host
    # root finders by SOLVER_COPIES; the command line refuses by the same rule as the library
    from jaxcons._cli import main

    m = jc.MarkovModel(jc.cycle(16), p=0.3, q=0.8)
    state = 8 * (1 << 16) * 16 * 16
    need = thr.NEWTON_COPIES * state
    assert thr.threshold_copies(model_core(jc.MarkovModel(jc.cycle(3), 0.3, 0.8)), "auto") == (
        thr.NEWTON_COPIES
    )
    assert thr.threshold_copies(ops.IIDCore, "geneig") == thr.SOLVER_COPIES
    with pytest.raises(jc.ProblemTooLargeError) as exc:
        jc.tau_dagger(m, max_bytes=need - 1)
    assert f"holds {thr.NEWTON_COPIES} of them" in str(exc.value)
    with pytest.raises(jc.ProblemTooLargeError) as exc:
        jc.tau_dagger(m, method="brent", max_bytes=need)
    assert f"holds {thr.SOLVER_COPIES} of them" in str(exc.value)
    gib = (need - 1) / 2**30
    args = ["threshold", "--graph", "cycle:16", "--model", "markov", "--p", "0.3", "--q", "0.8"]
    assert main([*args, "--max-gib", f"{gib:.12f}"]) != 0
    assert f"holds {thr.NEWTON_COPIES} of them" in capsys.readouterr().err


def test_progress_projects_a_solve_from_its_residual_decay():
    # a solve whose residual falls one decade every 2 applications, from 1e-2 to a 1e-12
    # target: after 4 applications (1e-2 -> 1e-4) the projection is the 16 applications of
    # the 8 decades left, plus what the caller expects after it; a stalled start is capped at
    # DECAY_CAP times the expected size; a finished solve forgets the projection
    t = prog.Tracker(lambda p: None, every=1e9)
    t.expect(after=10, current=30)
    assert t.projected() == 40
    t.residual(1e-2, 1e-12)
    for k in range(1, 5):
        t.tick()
        t.residual(10.0 ** (-2 - k / 2), 1e-12)
    assert t.projected() == 4 + 16 + 10
    t.solve_done()
    assert t.current_left is None and t.first_residual is None
    t.expect(after=0, current=5)
    t.residual(1.0, 1e-12)
    for _ in range(4):
        t.tick()
        t.residual(0.99, 1e-12)  # hardly falls: the raw projection is thousands
    assert t.projected() == 8 + prog.DECAY_CAP * 5
