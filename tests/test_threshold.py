"""Thresholds tau_dagger / tilde_tau_dagger: closed forms, brute force, methods, derivatives."""

from __future__ import annotations

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import zoo
from test_spectral import bf_rho_iid, bf_rho_markov

import jaxcons as jc


def test_paper_example_and_closed_forms():
    # MATH.md: paper4 q = 0.5 -> 1.06886 (the paper rounds to 1.07); cycle:3 q = 0.6 -> 15/13
    assert abs(jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5)).tau - 1.06886) < 1e-5
    assert abs(jc.tau_dagger(jc.IIDModel(jc.cycle(3), 0.6)).tau - 15 / 13) < 1e-12
    # Markov cycle:3 p = 0.6, q = 0.9 -> 1.0531 (MATH.md, Figure 6's caption values)
    r = jc.tilde_tau_dagger(jc.MarkovModel(jc.cycle(3), p=0.6, q=0.9))
    assert abs(r.tau - 1.0531) < 5e-5 and r.method == "brent" and r.monotone
    # rho(1.07) > 1 on paper4: tau = 1.07 diverges (MATH.md)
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
    ge = jc.tau_dagger(m)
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
        jc.tau_dagger(m, method="newton")
    with pytest.raises(jc.InputError, match="tol"):
        jc.tau_dagger(m, tol=0.5)
    with pytest.raises(jc.InputError, match="does not straddle"):
        jc.tau_dagger(m, method="bisect", bracket=(0.1, 0.2))
    with pytest.raises(jc.InputError, match="i.i.d. model only"):
        jc.tau_dagger(jc.MarkovModel(jc.paper4(), 0.5, 0.5), method="geneig")
    with pytest.raises(jc.ModelError, match="MarkovModel"):
        jc.tilde_tau_dagger(m)


def test_float64_policy():
    with jax.enable_x64(False):
        m = jc.IIDModel(jc.paper4(), 0.5)
        # host-side results are float64 whatever the flag says (q = 0.5 is exact in float32)
        assert abs(jc.tau_dagger(m).tau - 1.0688575362464) < 1e-12
        with pytest.raises(jc.Float64RequiredError, match="enable_x64"):
            jc.tau_dagger_value(m)


# ------------------------------------------------------------------------------- derivatives
def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def _host_tau(model):
    return jc.tau_dagger(model, tol=1e-13, scan=0).tau


def _close(a, b, rel=1e-4):
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.abs(a - b) <= rel * np.maximum(np.abs(b), 1e-3)), (a, b)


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
    # scalar p through a lambda building the model
    dp = jax.grad(lambda p: jc.tau_dagger_value(jc.MarkovModel(jc.cycle(3), p, 0.9)))(0.6)
    _close(dp, _fd(lambda p: _host_tau(jc.MarkovModel(jc.cycle(3), p, 0.9)), 0.6, 1e-5))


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
    assert abs(out["tau_dagger"] - 15 / 13) < 1e-12 and out["method"] == "geneig"
    # d/dq of the scalar q is the sum of the per-edge derivatives
    with jax.enable_x64(True):
        ref = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(jc.cycle(3), q)))(0.6)
    assert abs(out["grad"]["q"] - float(ref)) < 1e-10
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
