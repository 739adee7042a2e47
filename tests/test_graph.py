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
