"""Network models and schedules: parametrisations, pytree behaviour, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc


def test_iid_parametrisations():
    g = jc.paper4()
    np.testing.assert_allclose(jc.IIDModel(g, 0.3).q, [0.3] * 4)
    np.testing.assert_allclose(jc.IIDModel(g, [0.1, 0.2, 0.3, 0.4]).q, [0.1, 0.2, 0.3, 0.4])
    # per node: q(i) for the edges into node i; paper4's edges go into nodes 1, 2, 1, 3.
    m = jc.IIDModel(g, q_node=[0.9, 0.5, 0.6, 0.7])
    np.testing.assert_allclose(m.q, [0.5, 0.6, 0.5, 0.7])
    assert m.kind == "iid"
    b = jnp.array([[True, False], [False, False], [True, True], [False, True]])
    np.testing.assert_allclose(m.next_on_prob(b), np.repeat(np.asarray(m.q)[:, None], 2, 1))


def test_markov_transitions_and_stationary():
    g = jc.cycle(3)
    m = jc.MarkovModel(g, p=[0.6, 0.2, 0.5], q=[0.9, 0.3, 0.5])
    P = np.asarray(m.transition_matrices())
    np.testing.assert_allclose(P.sum(-1), 1.0)
    pi = np.asarray(m.stationary_on_prob())
    for e in range(3):  # (1 - pi, pi) is the left Perron vector of P_e
        v = np.array([1 - pi[e], pi[e]])
        np.testing.assert_allclose(v @ P[e], v, atol=1e-12)
    b = jnp.array([True, False, True])
    np.testing.assert_allclose(m.next_on_prob(b), [0.4, 0.3, 0.5])
    np.testing.assert_allclose(jc.MarkovModel(g, 0.6, 0.9, init="on").initial_on_prob(), 1.0)
    np.testing.assert_allclose(jc.MarkovModel(g, 0.6, 0.9, init="off").initial_on_prob(), 0.0)
    np.testing.assert_allclose(
        jc.MarkovModel(g, 0.6, 0.9, init=[0.1, 0.2, 0.3]).initial_on_prob(), [0.1, 0.2, 0.3]
    )


def test_markov_memoryless_equals_iid_probabilities():
    g = jc.paper4()
    mk, iid = jc.MarkovModel(g, p=0.3, q=0.7), jc.IIDModel(g, 0.7)
    b = jnp.array([True, False, True, False])
    np.testing.assert_allclose(mk.next_on_prob(b), iid.next_on_prob(b), atol=1e-15)
    np.testing.assert_allclose(mk.initial_on_prob(), iid.initial_on_prob(), atol=1e-15)


@pytest.mark.float64
def test_models_are_pytrees_for_grad_and_vmap():
    g = jc.paper4()
    f = lambda q: jnp.sum(jc.IIDModel(g, q).q ** 2)  # noqa: E731
    assert jax.grad(f)(0.5) == pytest.approx(4.0)
    np.testing.assert_allclose(jax.vmap(f)(jnp.array([0.5, 1.0])), [1.0, 4.0])
    m = jc.MarkovModel(g, 0.6, 0.9)
    leaves = jax.tree_util.tree_leaves(m)
    assert len(leaves) == 3  # weights, p, q (init is static; init_prob None)
    grads = jax.grad(lambda mm: jnp.sum(mm.stationary_on_prob()))(m)
    # d/dp q/(p+q) = -q/(p+q)^2
    np.testing.assert_allclose(grads.p, -0.9 / 1.5**2, rtol=1e-12)
    jitted = jax.jit(lambda mm: mm.stationary_on_prob())(m)
    np.testing.assert_allclose(jitted, 0.6)


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda g: jc.IIDModel(g, 0.0), r"q must lie in \(0, 1\]"),
        (lambda g: jc.IIDModel(g, 1.2), r"q must lie in \(0, 1\]"),
        (
            lambda g: jc.IIDModel(g, [0.5, 0.5, np.nan, 0.5]),
            r"q must lie in \(0, 1\], got nan \(index 2\)",
        ),
        (lambda g: jc.IIDModel(g, [0.5, 0.5]), r"q must be a scalar or have shape \(4,\)"),
        (lambda g: jc.IIDModel(g, q_node=[0.5] * 3), r"q_node must have shape \(4,\)"),
        (lambda g: jc.IIDModel(g), "exactly one of q"),
        (lambda g: jc.MarkovModel(g, 1.0, 0.5), r"p \(failure probability\) must lie in \(0, 1\)"),
        (lambda g: jc.MarkovModel(g, 0.5, 0.0), r"q \(recovery probability\) must lie in \(0, 1\)"),
        (lambda g: jc.MarkovModel(g, 0.5, 0.5, init="maybe"), "init must be one of"),
        (lambda g: jc.MarkovModel(g, 0.5, 0.5, init=[2, 0, 0, 0]), r"init .* must lie in \[0, 1\]"),
        (lambda g: jc.Schedule(0.0), r"tau \(sampling interval\) must lie in \(0, inf\)"),
        (lambda g: jc.Schedule([1.0, -2.0]), r"got -2 \(index 1\)"),
        (lambda g: jc.Schedule(np.inf), r"tau \(sampling interval\) must lie in \(0, inf\)"),
        (lambda g: jc.Schedule([]), "non-empty"),
        (lambda g: jc.Schedule(1.0, variant="log"), "variant must be one of plain, exp"),
    ],
)
def test_model_errors(build, match):
    with pytest.raises(jc.ModelError, match=match):
        build(jc.paper4())


@pytest.mark.float64
def test_schedule():
    s = jc.Schedule([0.5, 1.2])
    np.testing.assert_allclose(s.step_sizes(5), [0.5, 1.2, 0.5, 1.2, 0.5])
    e = jc.Schedule(0.7, variant="exp")
    np.testing.assert_allclose(e.effective(), [1 - np.exp(-0.7)], rtol=1e-14)
    np.testing.assert_allclose(e.as_plain().taus, [1 - np.exp(-0.7)], rtol=1e-14)
    assert jc.Schedule(1.0).is_uniform and not s.is_uniform


# ------------------------------------------------------------------- engine-facing interface
def test_parameters_are_float64_on_the_host():
    g = jc.paper4()
    m = jc.MarkovModel(g, p=0.6, q=np.float32(0.9))
    assert isinstance(m.q, np.ndarray) and m.q.dtype == np.float64 and m.p.dtype == np.float64
    assert jc.IIDModel(g, 0.3).q.dtype == np.float64


def test_networkx_graph_and_edge_attributes():
    import networkx as nx

    h = nx.DiGraph()
    h.add_edge("a", "b", q=0.2, p=0.5)
    h.add_edge("b", "c", q=0.7, p=0.25)
    h.add_edge("c", "a", q=0.9, p=0.125)
    m = jc.IIDModel(h)
    assert m.graph.num_edges == 3 and m.q.tolist() == [0.2, 0.7, 0.9]
    mk = jc.MarkovModel(h)
    assert mk.p.tolist() == [0.5, 0.25, 0.125] and mk.q.tolist() == [0.2, 0.7, 0.9]
    assert jc.IIDModel(h, 0.5).q.tolist() == [0.5] * 3  # an explicit q wins
    h.add_edge("a", "c")
    with pytest.raises(jc.ModelError, match="edge attribute 'q' is set on some edges"):
        jc.IIDModel(h)
    with pytest.raises(jc.ModelError, match="give exactly one of q"):
        jc.IIDModel(nx.DiGraph([(0, 1), (1, 0)]))


@pytest.mark.float64
def test_mode_laws_against_enumeration():
    g = jc.Graph(3, [(0, 1), (1, 2), (2, 0)])
    m = jc.MarkovModel(g, p=[0.6, 0.2, 0.5], q=[0.9, 0.3, 0.5], init=[0.1, 0.8, 0.5])
    modes = m.modes()
    assert modes.shape == (8, 3) and modes[5].tolist() == [True, False, True]
    P = m.mode_transition()
    Pe = np.asarray(m.transition_matrices())
    for a in range(8):
        for b in range(8):
            want = np.prod([Pe[e, int(modes[a, e]), int(modes[b, e])] for e in range(3)])
            assert P[a, b] == pytest.approx(want, rel=1e-14)
    init = m.initial_mode_probs()
    assert init[7] == pytest.approx(0.1 * 0.8 * 0.5) and init.sum() == pytest.approx(1.0)
    iid = jc.IIDModel(g, [0.2, 0.5, 0.9])
    rows = iid.mode_transition()
    assert iid.memoryless and not m.memoryless
    np.testing.assert_allclose(rows, np.tile(iid.initial_mode_probs(), (8, 1)), rtol=1e-15)


def test_probabilities_below_two_to_minus_32_are_refused():
    m = jc.IIDModel(jc.paper4(), [0.5, 1e-12, 0.5, 0.5])
    with pytest.raises(jc.ModelError, match="below 2\\^-32"):
        jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], paths=10, steps=1, progress=False)
    with pytest.raises(jc.ModelError, match="below 2\\^-32") as exc:
        jc.lyapunov_exponent(jc.MarkovModel(jc.paper4(), p=1 - 1e-11, q=0.5), 1.0)
    # the remedy is one the models accept (a probability of 0 is refused by both)
    assert "use 0" not in str(exc.value) and "at least 2^-32" in str(exc.value)
    with pytest.raises(jc.ModelError):
        jc.IIDModel(jc.paper4(), 0.0)
