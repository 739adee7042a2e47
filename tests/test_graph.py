"""Graphs: construction from every input form, validation errors, (A1), families."""

import json

import networkx as nx
import numpy as np
import pytest
from helpers import edge_laplacians_np, zoo

import jaxcons as jc


def test_paper4_structure():
    g = jc.paper4()
    assert g.n == 4
    assert g.edges == ((0, 1), (1, 2), (2, 1), (2, 3))
    # L = diag(A 1) - A with A[i, j] = 1 for j -> i; row sums zero.
    expected = np.array([[0, 0, 0, 0], [-1, 2, -1, 0], [0, -1, 1, 0], [0, 0, -1, 1]], float)
    np.testing.assert_array_equal(np.asarray(g.laplacian()), expected)
    np.testing.assert_array_equal(g.in_degree(), [0, 2, 1, 1])


@pytest.mark.float64
@pytest.mark.parametrize("name", sorted(zoo()))
def test_laplacian_is_sum_of_edge_laplacians(name):
    g = zoo()[name].with_weights(np.linspace(0.5, 2.0, zoo()[name].num_edges))
    le = edge_laplacians_np(g)
    np.testing.assert_allclose(np.asarray(g.laplacian()), le.sum(0), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.edge_laplacians()), le, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.laplacian()).sum(1), 0.0, atol=1e-12)


def test_families():
    assert jc.cycle(5).edges == ((0, 1), (1, 2), (2, 3), (3, 4), (4, 0))
    assert jc.complete(4).num_edges == 12
    assert set(jc.path(3).edges) == {(0, 1), (1, 0), (1, 2), (2, 1)}
    assert set(jc.star(3).edges) == {(0, 1), (1, 0), (0, 2), (2, 0)}
    for spec, n, m in [("cycle:7", 7, 7), ("complete:3", 3, 6), ("path:5", 5, 8), ("star:5", 5, 8)]:
        g = jc.from_spec(spec)
        assert (g.n, g.num_edges) == (n, m)
        assert g.has_spanning_tree()


def test_erdos_renyi_deterministic_and_spanning():
    a = jc.from_spec("er:12:0.15:3")
    b = jc.erdos_renyi(12, 0.15, 3)
    assert a.edges == b.edges
    assert a.has_spanning_tree()
    assert jc.erdos_renyi(12, 0.15, 4).edges != a.edges
    # Every pair drawn independently: the edge count of many draws matches p n (n-1) on average.
    counts = [jc.erdos_renyi(10, 0.5, s).num_edges for s in range(40)]
    mean, se = np.mean(counts), np.std(counts, ddof=1) / np.sqrt(len(counts))
    assert abs(mean - 45) < 4 * se + 1  # conditioning on (A1) only removes sparse draws


def test_from_networkx_and_back():
    g = nx.DiGraph()
    g.add_edge("a", "b", weight=2.0)
    g.add_edge("b", "c")
    G = jc.Graph.from_networkx(g)
    assert G.edges == ((0, 1), (1, 2))
    np.testing.assert_allclose(np.asarray(G.weights), [2.0, 1.0])
    back = G.to_networkx()
    assert back[0][1]["weight"] == 2.0
    # Undirected graphs mean both directions.
    assert jc.Graph.from_networkx(nx.path_graph(3)).num_edges == 4


def test_from_adjacency_roundtrip():
    g = jc.paper4().with_weights([1.0, 2.0, 3.0, 4.0])
    h = jc.Graph.from_adjacency(np.asarray(g.adjacency()))
    np.testing.assert_allclose(np.asarray(h.laplacian()), np.asarray(g.laplacian()))


def test_from_files(tmp_path):
    csv = tmp_path / "g.csv"
    csv.write_text("src,dst,weight\n0,1,1.5\n1,2,1\n2,1,1\n2,3,2\n")
    g = jc.Graph.from_file(csv)
    assert g.edges == jc.paper4().edges
    np.testing.assert_allclose(np.asarray(g.weights), [1.5, 1, 1, 2])
    js = tmp_path / "g.json"
    js.write_text(json.dumps({"n": 5, "edges": [[0, 1], [1, 2]], "weights": [1, 3]}))
    h = jc.from_spec(str(js))
    assert h.n == 5 and h.edges == ((0, 1), (1, 2))
    js2 = tmp_path / "list.json"
    js2.write_text("[[0, 1, 2.0], [1, 0]]")
    assert jc.Graph.from_file(js2).edges == ((0, 1), (1, 0))


def test_as_graph_dispatch():
    assert jc.as_graph("paper4").edges == jc.paper4().edges
    assert jc.as_graph([(0, 1), (1, 2)]).n == 3
    assert jc.as_graph(nx.DiGraph([(0, 1), (1, 2)])).num_edges == 2
    assert jc.as_graph(np.asarray(jc.cycle(3).adjacency())).edges == jc.cycle(3).edges


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n=1, edges=[(0, 0)]), r"n \(number of nodes\) must be >= 2"),
        (dict(n=3, edges=[(0, 3)]), r"node ids must lie in \[0, 2\]"),
        (dict(n=3, edges=[(-1, 2)]), r"node ids must lie in \[0, 2\]"),
        (dict(n=3, edges=[(1, 1)]), "self-loop"),
        (dict(n=3, edges=[(0, 1), (0, 1)]), "duplicates edge 0"),
        (dict(n=3, edges=[(0, 1)], weights=[0.0]), r"weights must lie in \(0, inf\)"),
        (dict(n=3, edges=[(0, 1)], weights=[np.inf]), r"weights must lie in \(0, inf\)"),
        (dict(n=3, edges=[(0, 1)], weights=[np.nan]), r"weights must lie in \(0, inf\)"),
        (dict(n=3, edges=[(0, 1)], weights=[1.0, 2.0]), r"weights must have shape \(1,\)"),
        (dict(n=3, edges=[]), "at least one edge"),
        (dict(n=3, edges=[(0, 1.5)]), "node ids must be integers"),
    ],
)
def test_graph_errors(kwargs, match):
    with pytest.raises(jc.GraphError, match=match):
        jc.Graph(**kwargs)


def test_file_errors(tmp_path):
    with pytest.raises(jc.GraphError, match="cannot read graph file"):
        jc.Graph.from_file(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1\n1,x\n")
    with pytest.raises(jc.GraphError, match=r"bad.csv, line 2"):
        jc.Graph.from_file(bad)
    bad.write_text("0,1\n1,2,3,4\n")
    with pytest.raises(jc.GraphError, match=r"line 2: expected 'src,dst'"):
        jc.Graph.from_file(bad)
    bad.write_text("0,1\n1,2,-1\n")
    with pytest.raises(jc.GraphError, match=r"line 2: weight must be finite and > 0"):
        jc.Graph.from_file(bad)
    badj = tmp_path / "bad.json"
    badj.write_text('{"edges": [[0, 1],\n [1, ]]}')
    with pytest.raises(jc.GraphError, match=r"bad.json, line 2: invalid JSON"):
        jc.Graph.from_file(badj)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("nosuch", "unknown graph spec"),
        ("cycle:x", "N must be an integer"),
        ("cycle:1", "N \\(number of nodes\\) must be an integer >= 2"),
        ("er:5:1.5:0", r"p \(edge probability\) must lie in \(0, 1\]"),
        ("er:5:0.5", "expected er:N:P:SEED"),
        ("paper4:3", "takes no arguments"),
    ],
)
def test_spec_errors(spec, match):
    with pytest.raises(jc.GraphError, match=match):
        jc.from_spec(spec)


# --------------------------------------------------------------------------- assumption (A1)
def _brute_force_roots(g):
    """Roots by matrix powers of (I + A): r is a root iff (I+A)^n has a full column r."""
    a = (np.asarray(g.adjacency()) > 0).astype(int)
    reach = np.linalg.matrix_power(np.eye(g.n, dtype=int) + a, g.n) > 0  # reach[i, j]: j reaches i
    return [r for r in range(g.n) if reach[:, r].all()]


def test_spanning_tree_check_matches_matrix_powers():
    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(2, 7))
        mask = (rng.random((n, n)) < 0.3) & ~np.eye(n, dtype=bool)
        if not mask.any():
            continue
        g = jc.Graph.from_adjacency(mask.astype(float))
        info = g.spanning_tree()
        roots = _brute_force_roots(g)
        assert list(info.roots) == roots
        assert info.has_spanning_tree == bool(roots)
        if not roots:
            a = (np.asarray(g.adjacency()) > 0).astype(int)
            reach = np.linalg.matrix_power(np.eye(n, dtype=int) + a, n) > 0
            assert list(info.unreached) == [
                int(v) for v in np.flatnonzero(~reach[:, info.best_root])
            ]


def test_require_spanning_tree_names_nodes():
    g = jc.Graph(4, [(0, 1), (2, 3)])
    with pytest.raises(jc.SpanningTreeError, match=r"does not reach nodes \[2, 3\]"):
        g.require_spanning_tree("tau_dagger")
    jc.paper4().require_spanning_tree()


def test_spanning_tree_check_is_linear_time():
    """One strong-component condensation: 10^5 nodes in well under a second (was O(N^2))."""
    import time

    g = jc.cycle(100_000)
    t0 = time.perf_counter()
    info = g.spanning_tree()
    assert info.has_spanning_tree and len(info.roots) == 100_000
    # two pieces: 0 -> 1 -> ... -> 49999, and 50000 -> ... -> 99999
    edges = [(k, k + 1) for k in range(49_999)] + [(k, k + 1) for k in range(50_000, 99_999)]
    info = jc.Graph(100_000, edges).spanning_tree()
    assert not info.has_spanning_tree and info.best_root == 0
    assert info.unreached == tuple(range(50_000, 100_000))
    assert time.perf_counter() - t0 < 5.0
    assert "(50000 nodes)" in info.message()  # long node lists are shortened


def test_require_spanning_tree_is_one_shared_message():
    from jaxcons._graph import require_spanning_tree, spanning_tree_message

    g = jc.Graph(4, [(0, 1), (2, 3)])
    msg = spanning_tree_message(g, "tau_as")
    assert msg.startswith("tau_as requires a directed spanning tree: ")
    with pytest.raises(jc.SpanningTreeError) as info:
        require_spanning_tree(g, "tau_as")
    assert str(info.value) == msg
    assert spanning_tree_message(jc.paper4(), "tau_as") is None
    require_spanning_tree(jc.paper4(), "tau_as")


def test_best_root_reaches_the_most_nodes_brute_force():
    rng = np.random.default_rng(1)
    for _ in range(40):
        n = int(rng.integers(3, 8))
        mask = (rng.random((n, n)) < 0.2) & ~np.eye(n, dtype=bool)
        if not mask.any():
            continue
        g = jc.Graph.from_adjacency(mask.astype(float))
        a = (np.asarray(g.adjacency()) > 0).astype(int)
        reach = np.linalg.matrix_power(np.eye(n, dtype=int) + a, n) > 0
        counts = reach.sum(axis=0)  # counts[j]: nodes reached from j
        info = g.spanning_tree()
        assert counts[info.best_root] == counts.max()
        assert info.best_root == int(np.flatnonzero(counts == counts.max())[0])


def test_networkx_edge_order_attributes_and_labels():
    import networkx as nx

    G = nx.DiGraph()
    G.add_edge("b", "a", q=0.25, weight=2.0)
    G.add_edge("a", "b", q=0.75, p=0.1)
    G.add_edge("a", "c", q=0.5)
    g = jc.as_graph(G)
    # nodes in G.nodes order (b, a, c), edges in G.edges() order (adjacency order)
    assert g.node_labels == ("b", "a", "c")
    assert g.edges == tuple((list(G.nodes).index(u), list(G.nodes).index(v)) for u, v in G.edges())
    assert g.edges == ((0, 1), (1, 0), (1, 2))
    assert g.edge_attribute("q").tolist() == [0.25, 0.75, 0.5]
    p = g.edge_attribute("p")
    assert p.dtype == np.float64 and np.isnan(p[0]) and p[1] == 0.1 and np.isnan(p[2])
    assert g.edge_attribute("weight") is None and g.edge_attribute("colour") is None
    assert np.asarray(g.weights).tolist() == [2.0, 1.0, 1.0]
    kept = g.with_weights([1.0, 1.0, 1.0])
    assert (
        kept.edge_attribute("q").tolist() == [0.25, 0.75, 0.5] and kept.node_labels == g.node_labels
    )
    # integer node ids 0..n-1 in order: no labels recorded
    assert jc.as_graph(nx.DiGraph([(0, 1), (1, 0)])).node_labels is None


def test_file_node_ids_are_renumbered_in_sorted_order(tmp_path):
    f = tmp_path / "ids.csv"
    f.write_text("src,dst\n5,9\n9,7\n7,5\n")
    g = jc.from_spec(str(f))
    assert g.n == 3 and g.node_labels == (5, 7, 9)
    assert g.edges == ((0, 2), (2, 1), (1, 0))
    assert "node ids [5, 7, 9] renumbered 0..2" in g.describe()
    j = tmp_path / "ids.json"
    j.write_text('{"edges": [[5, 9], [9, 5]]}')
    assert jc.from_spec(str(j)).edges == ((0, 1), (1, 0))
    # an explicit n keeps the ids (isolated nodes are then the user's choice)
    j.write_text('{"n": 10, "edges": [[5, 9], [9, 5]]}')
    g = jc.from_spec(str(j))
    assert g.n == 10 and g.node_labels is None and g.edges == ((5, 9), (9, 5))
    # ids already 0..n-1: unchanged, no note
    f.write_text("0,1\n1,2\n2,0\n")
    assert jc.from_spec(str(f)).renumbered_note() is None


@pytest.mark.parametrize("obj", [None, 3, 2.5, {"edges": [(0, 1)]}, {1, 2}, b"paper4", [[0]]])
def test_as_graph_refuses_non_graphs_with_a_graph_error(obj):
    with pytest.raises(jc.GraphError, match="graph|edges"):
        jc.as_graph(obj)


def test_parameters_are_float64_on_the_host():
    """Graph weights are host float64 whatever the x64 flag (no rounding to float32)."""
    import jax

    with jax.enable_x64(False):
        g = jc.Graph(2, [(0, 1), (1, 0)], [0.1, 0.3])
        assert isinstance(g.weights, np.ndarray) and g.weights.dtype == np.float64
        assert g.weights.tolist() == [0.1, 0.3]
        assert jc.Graph(2, [(0, 1)]).weights.dtype == np.float64


def test_spec_counts_accept_integral_scientific_notation():
    assert jc.from_spec("cycle:1e3").n == 1000
    assert jc.from_spec("er:1e1:0.5:0").n == 10
    for bad in ("cycle:1.5", "cycle:1e400", "cycle:nan", "cycle:ten"):
        with pytest.raises(jc.GraphError, match="must be an integer"):
            jc.from_spec(bad)


def test_from_adjacency_is_the_sorted_loop_definition():
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = int(rng.integers(3, 9))
        a = rng.uniform(0.5, 2.0, (n, n)) * (rng.random((n, n)) < 0.4)
        np.fill_diagonal(a, 0.0)
        if not a.any():
            continue
        edges = [(j, i) for j in range(n) for i in range(n) if a[i, j] > 0]  # by source
        g = jc.Graph.from_adjacency(a)
        assert g.edges == tuple(edges)
        np.testing.assert_array_equal(np.asarray(g.weights), [a[i, j] for j, i in edges])


def test_networkx_round_trip_keeps_edges_and_weights():
    g = jc.erdos_renyi(30, 0.2, 1)
    g = g.with_weights(np.linspace(0.5, 3.0, g.num_edges))
    back = jc.Graph.from_networkx(g.to_networkx())
    assert back.edges == g.edges
    np.testing.assert_array_equal(np.asarray(back.weights), np.asarray(g.weights))


def test_from_edges_takes_arrays_and_infers_n():
    g = jc.Graph.from_edges(np.array([[0, 3], [3, 1]]))
    assert g.n == 4 and g.edges == ((0, 3), (3, 1))
    with pytest.raises(jc.GraphError, match="at least one edge"):
        jc.Graph.from_edges(np.zeros((0, 2), int))
