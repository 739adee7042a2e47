"""Thresholds and radii of networks with components of several nodes downstream of the source.

The mean-square operator of a network that is not strongly connected is block triangular; the
library takes a downstream component of several nodes by its grounded block (its own
quadratic eigenproblem) instead of the whole operator. The truth here is the whole operator by
brute-force enumeration of the edge modes (`test_spectral`), its threshold by bisection.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq
from test_spectral import bf_markov_matrix, bf_rho_iid, bf_rho_markov

import jaxcons as jc
from jaxcons._spectral import components

pytestmark = pytest.mark.float64


@pytest.fixture(autouse=True)
def blocks_on_small_networks(monkeypatch):
    # the library solves networks whose whole operator is small as one (dense, exact); these
    # small networks, whose whole operator is enumerated here, are taken by blocks instead
    monkeypatch.setattr(components, "WHOLE_SMALL_STATE", 0)


def bf_threshold(rho, lo=1e-3, hi=4.0):
    """The first tau with rho(tau) >= 1 on a grid (rho is below 1 just above 0), then Brent's
    method on rho - 1 between it and the grid point before."""
    grid = np.linspace(lo, hi, 80)
    k = next(k for k, t in enumerate(grid) if rho(t) >= 1.0)
    assert k > 0
    return brentq(lambda t: rho(t) - 1.0, grid[k - 1], grid[k], xtol=1e-14, rtol=1e-15)


def quadratic(matrix):
    """`tau -> rho(matrix(tau))` for a matrix quadratic in tau, built from three evaluations."""
    a, b, c = matrix(0.0), matrix(1.0), matrix(-1.0)
    lin, quad = 0.5 * (b - c), 0.5 * (b + c) - a
    return lambda t: float(np.abs(np.linalg.eigvals(a + t * lin + t * t * quad)).max())


# a source 2-cycle {0, 1}, a 3-cycle {2, 3, 4} fed by two edges, a single node 5 after it
IID_EDGES = [(0, 1), (1, 0), (0, 2), (2, 3), (3, 4), (4, 2), (1, 3), (4, 5)]
# a source node 0 feeding a 2-cycle {1, 2}, then a 2-cycle {3, 4}
IID_CHAIN = [(0, 1), (1, 2), (2, 1), (2, 3), (3, 4), (4, 3)]


@pytest.mark.parametrize("edges", [IID_EDGES, IID_CHAIN], ids=["cluster-and-node", "chain"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_iid_threshold_and_radius_against_the_whole_operator(edges, seed):
    rng = np.random.default_rng(seed)
    n = 1 + max(max(e) for e in edges)
    g = jc.Graph(n, edges, weights=rng.uniform(0.5, 1.5, len(edges)))
    q = rng.uniform(0.2, 0.9, len(edges))
    m = jc.IIDModel(g, q)
    split = components.downstream_components(n, edges, np.ones(len(edges)))
    assert split is not None and any(c.size > 1 for c in split[1])

    def rho(t):
        return bf_rho_iid(g, q, t)

    ref = bf_threshold(rho)
    r = jc.tau_dagger(m)
    lo, hi = r.bracket
    assert rho(lo) < 1.0 <= rho(hi), (r.method, r.bracket)
    assert abs(r.tau - ref) <= 1e-9 * ref, (r.tau, ref, r.method)
    assert "not strongly connected" in r.note
    for t in (0.4 * ref, ref, 1.3 * ref):
        s = jc.spectral_radius(m, t)
        assert s.method == "components"
        assert abs(s.rho - rho(t)) <= 1e-11 * max(1.0, rho(t)), t


# Markov: a source node 0 feeding a 2-cycle {1, 2}; a source 2-cycle feeding a 2-cycle
MARKOV_CASES = {
    "node-feeds-pair": (3, [(0, 1), (1, 2), (2, 1)]),
    "pair-feeds-pair": (4, [(0, 1), (1, 0), (1, 2), (2, 3), (3, 2)]),
}


@pytest.mark.parametrize(
    "name,seed", [("node-feeds-pair", 0), ("node-feeds-pair", 1), ("pair-feeds-pair", 0)]
)
def test_markov_threshold_and_radius_against_the_whole_operator(name, seed):
    n, edges = MARKOV_CASES[name]
    rng = np.random.default_rng(10 + seed)
    g = jc.Graph(n, edges, weights=rng.uniform(0.5, 1.5, len(edges)))
    p, q = rng.uniform(0.2, 0.7, len(edges)), rng.uniform(0.3, 0.9, len(edges))
    m = jc.MarkovModel(g, p=p, q=q)
    rho = quadratic(lambda t: bf_markov_matrix(g, p, q, t))

    ref = bf_threshold(rho)
    r = jc.tau_dagger(m)
    lo, hi = r.bracket
    assert rho(lo) < 1.0 <= rho(hi), (r.method, r.bracket)
    assert abs(r.tau - ref) <= 1e-9 * ref, (r.tau, ref, r.method)
    for t in (0.5 * ref, 1.2 * ref):
        s = jc.spectral_radius(m, t)
        assert s.method == "components"
        assert abs(s.rho - rho(t)) <= 1e-11 * max(1.0, rho(t)), t


def test_the_component_that_binds_is_named_and_the_source_can_bind():
    # a cluster of heavy edges binds (thresholds scale as 1 / weight); with light ones the
    # source does
    edges = [(0, 1), (1, 0), (0, 2), (2, 3), (3, 2)]
    q = [0.8, 0.8, 0.6, 0.6, 0.6]
    for w, binds in (([1, 1, 3, 3, 3], "cluster"), ([1, 1, 0.2, 0.2, 0.2], "source")):
        g = jc.Graph(4, edges, weights=w)
        r = jc.tau_dagger(jc.IIDModel(g, q))
        assert abs(r.tau - bf_threshold(lambda t, g=g: bf_rho_iid(g, q, t))) <= 1e-9 * r.tau
        if binds == "cluster":
            assert r.method == "components" and r.radius_method == "block eigenproblem"
            assert "nodes 2, 3 (2 nodes) sets the threshold" in r.note
        else:
            assert "the source component sets it" in r.note


def test_a_block_past_its_size_is_left_to_the_whole_operator(monkeypatch):
    edges = [(0, 1), (1, 0), (1, 2), (2, 3), (3, 2)]
    m = jc.IIDModel(jc.Graph(4, edges, weights=[1.0, 0.8, 1.2, 0.9, 1.1]), 0.6)
    blocks = jc.tau_dagger(m)
    assert blocks.method == "components"
    monkeypatch.setattr(components, "BLOCK_STATE_MAX", 0)
    whole = jc.tau_dagger(m)
    assert whole.method != "components"
    assert abs(whole.tau - blocks.tau) <= 1e-9 * blocks.tau


def test_markov_clusters_past_the_whole_operator():
    """A leader 2-cycle feeding five 3-cycles (22 Markov edges: the whole operator's modes do
    not fit): each cluster's threshold is that of the small network of one source node
    feeding it (brute force), and the network's is the smallest of those and the leader's."""
    rng = np.random.default_rng(5)
    edges, ws, ps, qs = [(0, 1), (1, 0)], [1.0, 1.0], [0.3, 0.3], [0.7, 0.7]
    small = []
    for c in range(5):
        a, b, d = 2 + 3 * c, 3 + 3 * c, 4 + 3 * c
        own = [(0, 1), (1, 2), (2, 3), (3, 1)]  # in the small network: 0 feeds 1 -> 2 -> 3
        edges += [(c % 2, a), (a, b), (b, d), (d, a)]
        w, p, q = rng.uniform(0.5, 1.5, 4), rng.uniform(0.2, 0.6, 4), rng.uniform(0.3, 0.9, 4)
        ws += list(w)
        ps += list(p)
        qs += list(q)
        small.append((jc.Graph(4, own, weights=w), p, q))
    m = jc.MarkovModel(jc.Graph(17, edges, weights=ws), p=ps, q=qs)
    r = jc.tau_dagger(m)
    lead = jc.Graph(2, [(0, 1), (1, 0)])
    refs = [bf_threshold(lambda t: bf_rho_markov(lead, [0.3, 0.3], [0.7, 0.7], t))]
    for g, p, q in small:
        refs.append(bf_threshold(quadratic(lambda t, g=g, p=p, q=q: bf_markov_matrix(g, p, q, t))))
    assert abs(r.tau - min(refs)) <= 1e-9 * r.tau, (r.tau, refs)
    t = 0.9 * min(refs)
    s = jc.spectral_radius(m, t)
    assert s.method == "components" and s.rho < 1.0


def test_small_networks_keep_the_whole_operator(monkeypatch):
    monkeypatch.setattr(components, "WHOLE_SMALL_STATE", 1024)  # the library's default
    m = jc.IIDModel(jc.paper4(), 0.5)  # a source node, the cluster {1, 2}, node 3
    assert jc.tau_dagger(m).method != "components"
    assert jc.spectral_radius(m, 1.0).method != "components"


def test_a_block_root_that_float64_resolves_only_roughly_gets_a_wide_bracket():
    """paper4 with q = 1e-12 on the one edge into the cluster {1, 2}: the cluster's block is
    1 - O(q) near its root, which float64 then places only to about rounding / slope. The
    block's root is not confirmed there (or gets a bracket that wide); either way the bracket
    returned is as wide as float64 makes it, and brackets the whole operator's root."""
    g = jc.paper4()
    q = [1e-12, 0.5, 0.5, 0.5]
    r = jc.tau_dagger(jc.IIDModel(g, q))
    lo, hi = r.bracket
    assert hi - lo > 1e-6 * r.tau  # far wider than the tolerance

    def rho(t):
        return bf_rho_iid(g, q, t)

    assert rho(lo) < 1.0 - 1e-14 and rho(hi) > 1.0 + 1e-14


def _clusters(k, seed, markov):
    """A leader 2-cycle feeding `k` directed 3-cycles, heterogeneous weights and laws."""
    rng = np.random.default_rng(seed)
    edges = [(0, 1), (1, 0)]
    for c in range(k):
        a, b, d = 2 + 3 * c, 3 + 3 * c, 4 + 3 * c
        edges += [(c % 2, a), (a, b), (b, d), (d, a)]
    g = jc.Graph(2 + 3 * k, edges, weights=rng.uniform(0.5, 1.5, len(edges)))
    q = rng.uniform(0.3, 0.9, len(edges))
    if markov:
        return jc.MarkovModel(g, p=rng.uniform(0.2, 0.6, len(edges)), q=q)
    return jc.IIDModel(g, q)


@pytest.mark.parametrize("markov,k", [(False, 11), (True, 5)], ids=["iid", "markov"])
def test_threshold_gradient_where_a_cluster_binds_against_finite_differences(
    markov, k, monkeypatch
):
    """Clusters under a leader, large enough that the whole operator is not the library's
    choice (i.i.d. 35 nodes; Markov 22 edges, past the whole operator's size): the derivative
    is the binding cluster's block's, nonzero only on its edges, and equals central
    differences of tau_dagger in every weight, q and p."""
    monkeypatch.setattr(components, "WHOLE_SMALL_STATE", 1024)  # the library's default
    m = _clusters(k, 3, markov)
    r = jc.tau_dagger(m)
    assert r.radius_method == "block eigenproblem"
    g = jc.threshold_gradient(m)
    assert abs(g.tau - r.tau) <= 1e-10 * r.tau
    w, q = np.asarray(m.graph.weights), np.asarray(m.q)
    p = np.asarray(m.p) if markov else None

    def tau_at(w=w, q=q, p=p):
        gr = jc.Graph(m.graph.n, m.graph.edges, weights=w)
        mm = jc.MarkovModel(gr, p=p, q=q) if markov else jc.IIDModel(gr, q)
        return jc.tau_dagger(mm, tol=1e-13).tau

    grads = {"w": np.asarray(g.d_weights), "q": np.asarray(g.d_q)}
    if markov:
        grads["p"] = np.asarray(g.d_p)
    binding = np.flatnonzero(np.abs(grads["w"]) > 0)
    assert 0 < binding.size <= 4  # one cluster's edges: the one into it and its cycle's
    h = 1e-6
    for name, base in (("w", w), ("q", q)) + ((("p", p),) if markov else ()):
        # the binding cluster's edge into it and (weights) one of its cycle and a leader edge
        for e in list(binding[:2]) + [0] if name == "w" else binding[:1]:
            up, down = base.copy(), base.copy()
            up[e] += h
            down[e] -= h
            fd = (tau_at(**{name: up}) - tau_at(**{name: down})) / (2 * h)
            assert abs(grads[name][e] - fd) <= 1e-5 * abs(fd) + 1e-7, (name, e, grads[name][e], fd)


def test_command_line_threshold_of_markov_clusters_past_the_whole_operator(tmp_path, capsys):
    """`threshold` on a 22-edge Markov clusters network from an edge-list file: its size check
    looks at the part solved as one (the leader), so the command runs the blocks (the whole
    operator would be refused) and prints the API's threshold."""
    import json

    from jaxcons._cli import main

    m = _clusters(5, 3, True)
    path = tmp_path / "clusters.csv"
    path.write_text("src,dst\n" + "".join(f"{a},{b}\n" for a, b in m.graph.edges))
    argv = ["threshold", "--graph", str(path), "--model", "markov", "--weights",
            ",".join(repr(float(v)) for v in np.asarray(m.graph.weights)),
            "--p", ",".join(repr(float(v)) for v in np.asarray(m.p)),
            "--q", ",".join(repr(float(v)) for v in np.asarray(m.q)), "--json", "-"]  # fmt: skip
    assert main(argv) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["method"] == "components" and d["radius_method"] == "block eigenproblem"
    assert d["tau_dagger"] == jc.tau_dagger(m).tau


# ---------------------------------------------------------------- rho as a JAX value, by blocks
def _model(kind, n, edges, w, q, p):
    g = jc.Graph(n, edges, weights=w)
    return jc.MarkovModel(g, p=p, q=q) if kind == "markov" else jc.IIDModel(g, q)


def _bf_rho(kind, n, edges, w, q, p, t):
    g = jc.Graph(n, edges, weights=w)
    return bf_rho_markov(g, p, q, t) if kind == "markov" else bf_rho_iid(g, q, t)


# (model, edges, edges whose weights are doubled: the blocks they enter reach 1 first)
RADIUS_CASES = {
    "iid cluster-and-node": ("iid", IID_EDGES, ()),
    "iid chain": ("iid", IID_CHAIN, ()),
    "iid pair-feeds-node": ("iid", [(0, 1), (1, 0), (0, 2), (1, 2)], (2, 3)),
    "markov node-feeds-pair": ("markov", MARKOV_CASES["node-feeds-pair"][1], ()),
    "markov pair-feeds-node": ("markov", [(0, 1), (1, 0), (1, 2)], (2,)),
}


def test_radius_value_and_gradient_by_blocks_against_brute_force():
    """`spectral_radius_value` takes a network that is not strongly connected by its blocks,
    as `spectral_radius` does (the same number), and its derivative in every weight, q, p and
    tau is that of the enumerated whole operator (central differences), at step sizes where
    each kind of block (the source component, a single node, a component of several nodes)
    has the largest radius."""
    jax = pytest.importorskip("jax")
    from jaxcons._spectral import radius

    winners = set()
    h = 1e-6
    for c, (kind, edges, heavy) in enumerate(RADIUS_CASES.values()):
        rng = np.random.default_rng(40 + c)
        n, E = 1 + max(max(e) for e in edges), len(edges)
        w, q, p = rng.uniform(0.5, 1.5, E), rng.uniform(0.3, 0.9, E), rng.uniform(0.2, 0.7, E)
        w[list(heavy)] *= 2.0
        args = (kind, n, edges)
        ref = bf_threshold(lambda t, a=args, w=w, q=q, p=p: _bf_rho(*a, w, q, p, t))

        def value(w, q, p, t, a=args):
            return jc.spectral_radius_value(_model(*a, w, q, p), t)

        grad = jax.jit(jax.grad(value, argnums=(0, 1, 2, 3)))
        for i, t in enumerate((0.3 * ref, ref, 1.5 * ref)):
            m = _model(*args, w, q, p)
            s = jc.spectral_radius(m, t)
            assert s.method == "components"
            assert float(value(w, q, p, t)) == s.rho
            assert abs(s.rho - _bf_rho(*args, w, q, p, t)) <= 1e-11 * max(1.0, s.rho)
            split = radius._radius_split(radius.host_params(m, "test"))
            parts, _ = radius._block_parts(
                radius.host_params(m, "test"), split, t, tol=1e-12, maxiter=None,
                max_bytes=None, throw=True, shown_tau=t,
            )  # fmt: skip
            winners.add(radius._top_part(parts)[2][2])
            gw, gq, gp, gt = (np.asarray(x) for x in grad(w, q, p, t))
            base = {"w": w, "q": q, "p": p}
            # every parameter at the threshold; elsewhere an edge of the largest block's
            checked = range(E) if i == 1 else np.flatnonzero(gw)[:1]
            for name, g in (("w", gw), ("q", gq)) + ((("p", gp),) if kind == "markov" else ()):
                for e in checked:
                    up, down = dict(base), dict(base)
                    up[name], down[name] = base[name].copy(), base[name].copy()
                    up[name][e] += h
                    down[name][e] -= h
                    fd = (_bf_rho(*args, **up, t=t) - _bf_rho(*args, **down, t=t)) / (2 * h)
                    assert abs(g[e] - fd) <= 1e-6 * max(1.0, abs(fd)), (args[0], t, name, e)
            fd = (_bf_rho(*args, w, q, p, t + h) - _bf_rho(*args, w, q, p, t - h)) / (2 * h)
            assert abs(gt - fd) <= 1e-6 * max(1.0, abs(fd)), (args[0], t, "tau")
            if kind == "iid":
                assert not np.any(gp)
    assert winners == {"source", "node", "block"}, winners


def test_radius_value_of_markov_clusters_past_the_whole_operator(monkeypatch):
    """22 Markov edges under a leader (the whole operator's modes do not fit): the value is
    `spectral_radius`'s, under jit and vmap, and its derivatives equal central differences of
    `spectral_radius`."""
    jax = pytest.importorskip("jax")
    monkeypatch.setattr(components, "WHOLE_SMALL_STATE", 1024)  # the library's default
    m = _clusters(5, 3, True)
    t0 = 0.8 * jc.tau_dagger(m).tau
    w, q, p = (np.asarray(x, np.float64) for x in (m.graph.weights, m.q, m.p))
    n, edges = m.graph.n, m.graph.edges

    def value(w, q, p, t):
        return jc.spectral_radius_value(_model("markov", n, edges, w, q, p), t)

    def host(w=w, q=q, p=p, t=t0):
        return jc.spectral_radius(_model("markov", n, edges, w, q, p), t).rho

    assert float(value(w, q, p, t0)) == host()
    taus = np.array([0.5, 1.0, 1.2]) * t0
    batch = jax.vmap(lambda t: value(w, q, p, t))(taus)
    np.testing.assert_array_equal(np.asarray(batch), [host(t=t) for t in taus])
    gw, gq, gp, gt = (np.asarray(x) for x in jax.grad(value, argnums=(0, 1, 2, 3))(w, q, p, t0))
    h = 1e-6
    assert abs(gt - (host(t=t0 + h) - host(t=t0 - h)) / (2 * h)) <= 1e-6
    top = np.flatnonzero(gw)  # the edges of the block with the largest radius
    assert 0 < top.size <= 4
    for name, base, g in (("w", w, gw), ("q", q, gq), ("p", p, gp)):
        for e in (top[0], 0):
            up, down = base.copy(), base.copy()
            up[e] += h
            down[e] -= h
            fd = (host(**{name: up}) - host(**{name: down})) / (2 * h)
            assert abs(g[e] - fd) <= 1e-6 * max(1.0, abs(fd)), (name, e, g[e], fd)


def test_radius_value_gradient_is_nan_where_two_blocks_tie():
    """Two identical nodes fed by one source have the same block: their radius is a double
    eigenvalue, with no derivative (NaN); the value is still the radius."""
    jax = pytest.importorskip("jax")
    edges = [(0, 1), (0, 2)]

    def value(q, t):
        return jc.spectral_radius_value(jc.IIDModel(jc.Graph(3, edges), q), t)

    q = np.array([0.6, 0.6])
    assert float(value(q, 0.7)) == jc.spectral_radius(jc.IIDModel(jc.Graph(3, edges), q), 0.7).rho
    assert np.all(np.isnan(np.asarray(jax.grad(value)(q, 0.7))))
    q2 = np.array([0.6, 0.5])  # distinct: node 2's block, slower to converge at tau = 0.7
    assert np.isfinite(np.asarray(jax.grad(value)(q2, 0.7))).all()
