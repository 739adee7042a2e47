"""Graphs at scale: the vectorised constructor against the edge-by-edge definition, the families
against their loop definitions, the sparse Erdős–Rényi draw's law, size checks before any
allocation, the random geometric family against networkx, large files read by NumPy."""

from __future__ import annotations

import json
import math
import tracemalloc

import jax
import networkx as nx
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _graph_families as fam
from jaxcons import _graph_io as gio


# ---------------------------------------------------------------------- the edge-by-edge truth
def _reference_problem(n, edges):
    """The constructor's definition, edge by edge in order: the first problem, or None."""
    seen = {}
    for idx, (j, i) in enumerate(edges):
        if not (0 <= j < n and 0 <= i < n):
            return f"edge {idx} = ({j}, {i}): node ids must lie in [0, {n - 1}] for n = {n}"
        if j == i:
            return f"edge {idx} = ({j}, {i}) is a self-loop; self-loops are not allowed"
        if (j, i) in seen:
            return (
                f"edge {idx} = ({j}, {i}) duplicates edge {seen[(j, i)]}; each directed edge "
                "may appear once"
            )
        seen[(j, i)] = idx
    return None


@pytest.mark.parametrize("as_array", [False, True])
def test_vectorised_validation_matches_the_edge_by_edge_definition(as_array):
    rng = np.random.default_rng(0)
    accepted = refused = 0
    for _ in range(3000):
        n = int(rng.integers(2, 6))
        m = int(rng.integers(1, 7))
        ids = rng.integers(0, n, size=(m, 2))
        ids[rng.random((m, 2)) < 0.04] = rng.choice([-1, n])  # now and then out of range
        edges = [(int(j), int(i)) for j, i in ids]
        want = _reference_problem(n, edges)
        given = np.asarray(edges) if as_array else edges
        if want is None:
            g = jc.Graph(n, given)
            assert g.edges == tuple(edges)
            accepted += 1
        else:
            with pytest.raises(jc.GraphError) as info:
                jc.Graph(n, given)
            assert str(info.value) == want
            refused += 1
    assert accepted > 300 and refused > 300  # both branches exercised


def test_non_integer_and_malformed_edges_are_named():
    with pytest.raises(jc.GraphError, match=r"edge 1 = \(1.0, 2.5\): node ids must be integers"):
        jc.Graph(3, np.array([[0, 1], [1, 2.5]]))
    with pytest.raises(jc.GraphError, match=r"edge 1 must be a pair"):
        jc.Graph(3, [(0, 1), (1, 2, 3)])
    with pytest.raises(jc.GraphError, match=r"edge 0 = \(0, '1'\): node ids must be integers"):
        jc.Graph(3, [(0, "1")])
    with pytest.raises(jc.GraphError, match="node ids must be integers"):
        jc.Graph(3, np.array([[True, False]]))
    g = jc.Graph(3, (e for e in [(0, 1), (1, 2)]))  # any iterable of pairs
    assert g.edges == ((0, 1), (1, 2))


def test_edges_tuple_src_dst_and_static_identity():
    g = jc.Graph(5, [(0, 1), (3, 2), (1, 4)])
    assert g.edges == tuple(zip(g.src.tolist(), g.dst.tolist(), strict=True))
    assert g.src.dtype == np.int32 and g.dst.dtype == np.int32
    with pytest.raises(ValueError):
        g.src[0] = 3  # the cached arrays are read-only: no caller can change the structure
    a, b = jc.cycle(50), jc.Graph(50, [(i, (i + 1) % 50) for i in range(50)])
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    assert hash(a.edge_array) == hash(b.edge_array)
    assert jax.tree_util.tree_structure(a) != jax.tree_util.tree_structure(jc.path(25))
    w = a.with_weights(np.linspace(1, 2, 50))
    assert w.edge_array is a.edge_array and w.edges == a.edges


# --------------------------------------------------------------------------------- families
def _loop_families(n):
    return {
        "cycle": [(i, (i + 1) % n) for i in range(n)],
        "complete": [(j, i) for j in range(n) for i in range(n) if i != j],
        "path": [e for i in range(n - 1) for e in ((i, i + 1), (i + 1, i))],
        "star": [e for i in range(1, n) for e in ((0, i), (i, 0))],
    }


@pytest.mark.parametrize("n", [2, 3, 7, 31])
def test_families_equal_their_loop_definitions(n):
    for name, edges in _loop_families(n).items():
        assert getattr(jc, name)(n).edges == tuple(edges), name


def test_a_million_edge_cycle_is_built():
    g = jc.from_spec("cycle:1000000")
    assert g.num_edges == 10**6
    assert g.src[-1] == 999_999 and g.dst[-1] == 0
    assert np.array_equal(g.dst[:-1], g.src[:-1] + 1)


def _old_erdos_renyi(n, p, seed, max_tries=10_000):
    """The historical dense draw (kept for n <= ER_DENSE_MAX_N), written out."""
    rng = np.random.default_rng(seed)
    off = ~np.eye(n, dtype=bool)
    for _ in range(max_tries):
        mask = (rng.random((n, n)) < p) & off
        if not mask.any():
            continue
        dst, src = np.nonzero(mask)
        order = np.lexsort((dst, src))
        g = jc.Graph(n, [(int(src[k]), int(dst[k])) for k in order])
        if g.has_spanning_tree():
            return g.edges
    raise AssertionError


@pytest.mark.parametrize("n,p", [(6, 0.3), (12, 0.15), (40, 0.08), (300, 0.03)])
def test_small_er_graphs_keep_their_edges(n, p):
    for seed in range(4):
        assert jc.erdos_renyi(n, p, seed).edges == _old_erdos_renyi(n, p, seed)


def test_bernoulli_positions_are_independent_bernoulli():
    """The gap sampler: each position included with probability p, pairs independently, the
    count binomial. 20000 draws; 5 standard errors."""
    rng = np.random.default_rng(1)
    size, p, reps = 30, 0.3, 20_000
    inc = np.zeros((reps, size), bool)
    for r in range(reps):
        pos = fam._bernoulli_positions(rng, size, p)
        assert np.all(np.diff(pos) > 0) and (pos.size == 0 or (pos[0] >= 0 and pos[-1] < size))
        inc[r, pos] = True
    se = math.sqrt(p * (1 - p) / reps)
    assert np.all(np.abs(inc.mean(0) - p) < 5 * se)
    both = (inc[:, :-1] & inc[:, 1:]).mean(0)  # neighbours: independent, p^2
    assert np.all(np.abs(both - p * p) < 5 * math.sqrt(p * p * (1 - p * p) / reps))
    far = (inc[:, 0] & inc[:, -1]).mean()
    assert abs(far - p * p) < 5 * math.sqrt(p * p * (1 - p * p) / reps)
    counts = inc.sum(1)
    var = size * p * (1 - p)
    assert abs(counts.var() - var) < 5 * var * math.sqrt(2 / reps)
    assert fam._bernoulli_positions(rng, 17, 1.0).tolist() == list(range(17))


def test_sparse_er_draw_has_the_law_of_g_n_p():
    n, p = fam.ER_DENSE_MAX_N + 904, 0.002  # above the dense limit: the sparse draw
    pairs = n * (n - 1)
    mean, sd = pairs * p, math.sqrt(pairs * p * (1 - p))
    indeg = np.zeros(n)
    for seed in range(4):
        g = jc.erdos_renyi(n, p, seed)
        assert abs(g.num_edges - mean) < 5 * sd  # (A1) conditioning is negligible here
        key = g.src.astype(np.int64) * n + g.dst
        assert np.all(np.diff(key) > 0)  # sorted by source then destination, no duplicates
        indeg += np.bincount(g.dst, minlength=n)
        assert jc.erdos_renyi(n, p, seed).edges == g.edges  # deterministic in the seed
    # In-degrees pooled over 4 draws are Binomial(4 (n-1), p) per node: mean and variance.
    m = 4 * (n - 1) * p
    assert abs(indeg.mean() - m) < 5 * math.sqrt(m * (1 - p) / n)
    assert abs(indeg.var() / (m * (1 - p)) - 1) < 5 * math.sqrt(2 / n)
    assert jc.erdos_renyi(n, p, 0).edges != jc.erdos_renyi(n, p, 1).edges


def test_sparse_er_draw_allocates_no_dense_matrix():
    n, p = 20_000, 0.0005  # a dense draw would be n^2 float64 = 3.2 GB
    tracemalloc.start()
    try:
        g = jc.erdos_renyi(n, p, 1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert g.num_edges > 0.9 * n * (n - 1) * p
    assert peak < 64 * 2**20, peak  # O(n + E): about 2e5 edges


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("complete:5000", "complete:5000: N = 5000 is 24,995,000 edges, above the limit of"),
        ("er:100000:0.5:1", "the expected edge count N (N-1) P is 4,999,950,000 edges"),
        ("rgg:100000:0.5:1", "the expected edge count N (N-1) min(1, pi R^2)"),
        ("cycle:1e8", "cycle:100000000: N = 100000000 is 100,000,000 edges"),
    ],
)
def test_too_large_families_are_refused_before_any_allocation(spec, needle, monkeypatch):
    def no_draw(*a, **k):
        raise AssertionError("drew before the size check")

    monkeypatch.setattr(fam.np.random, "default_rng", no_draw)
    tracemalloc.start()
    try:
        with pytest.raises(jc.GraphError) as info:
            jc.from_spec(spec)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(info.value)
    assert needle in msg and f"{fam.MAX_FAMILY_EDGES:,} edges" in msg
    assert "\n" not in msg
    assert peak < 2**20, peak


def test_the_edge_limit_is_the_documented_memory_rule():
    assert fam.MAX_FAMILY_EDGES == fam.MAX_GRAPH_BYTES // fam.GRAPH_BYTES_PER_EDGE
    with pytest.raises(jc.GraphError, match="use N <= 2810"):
        jc.complete(5000)
    assert 2810 * 2809 <= fam.MAX_FAMILY_EDGES < 2811 * 2810
    with pytest.raises(jc.GraphError, match="nodes without in-edges"):
        jc.erdos_renyi(40_000, 0.0001, 1, max_tries=3)  # mean in-degree 4: many unreached


# ------------------------------------------------------------------------ random geometric
def test_rgg_is_networkx_random_geometric_graph_on_the_same_points():
    n, r, seed = 300, 0.12, 3
    g = jc.random_geometric(n, r, seed)
    rng = np.random.default_rng(seed)
    while True:  # the first connected draw, as the family redraws
        pos = rng.random((n, 2))
        ref = nx.random_geometric_graph(n, r, pos={k: tuple(pos[k]) for k in range(n)})
        if nx.is_connected(ref):
            break
    want = sorted(ref.to_directed().edges())
    assert list(g.edges) == want
    assert jc.from_spec(f"rgg:{n}:{r}:{seed}").edges == g.edges
    with pytest.raises(jc.GraphError, match=r"rgg: R \(radius\) must lie in"):
        jc.from_spec("rgg:10:0:1")
    with pytest.raises(jc.GraphError, match="expected rgg:N:R:SEED"):
        jc.from_spec("rgg:10:0.5")


# ------------------------------------------------------------------------------ large files
def _files(tmp_path, g, w):
    src, dst, w = g.src.tolist(), g.dst.tolist(), w.tolist()
    rows = "\n".join(f"{d},{s},{x!r}" for s, d, x in zip(src, dst, w, strict=True))
    csv = tmp_path / "big.csv"
    csv.write_text("dst,src,weight\n" + rows + "\n")
    js = tmp_path / "big.json"
    js.write_text(json.dumps([[s, d, x] for s, d, x in zip(src, dst, w, strict=True)]))
    return csv, js


def test_large_files_read_by_numpy_equal_the_line_by_line_reader(tmp_path, monkeypatch):
    g = jc.erdos_renyi(2000, 0.01, 5)  # about 4e4 edges
    w = np.random.default_rng(0).uniform(0.5, 2.0, g.num_edges)
    csv, js = _files(tmp_path, g, w)
    used = []
    for name in ("_csv_fast", "_json_fast"):
        real = getattr(gio, name)
        monkeypatch.setattr(gio, name, lambda *a, _f=real: used.append(_f(*a)) or used[-1])
    fast = [jc.Graph.from_file(csv), jc.Graph.from_file(js)]
    assert len(used) == 2 and all(u is not None for u in used)  # NumPy read both files
    monkeypatch.setattr(gio, "_csv_fast", lambda *a: None)
    monkeypatch.setattr(gio, "_json_fast", lambda *a: None)
    slow = [jc.Graph.from_file(csv), jc.Graph.from_file(js)]
    for a, b in zip(fast, slow, strict=True):
        assert a.edges == b.edges == g.edges  # the header dst,src is read by name
        np.testing.assert_array_equal(np.asarray(a.weights), w)
        np.testing.assert_array_equal(np.asarray(b.weights), w)


@pytest.mark.parametrize("base", [5, 10**12, 2**70])
def test_sparse_node_ids_are_renumbered_in_sorted_order_by_every_path(tmp_path, base):
    ids = [base + 7, base, base + 3]
    (tmp_path / "g.csv").write_text(f"{ids[0]},{ids[1]}\n{ids[1]},{ids[2]}\n{ids[2]},{ids[0]}\n")
    g = jc.Graph.from_file(tmp_path / "g.csv")
    assert g.node_labels == (base, base + 3, base + 7)
    assert g.edges == ((2, 0), (0, 1), (1, 2))


def test_pickled_graphs_rehash_in_the_new_process():
    """The cached hash of the edge bytes is salted per process: a pickle must not carry it."""
    import pickle
    import subprocess
    import sys

    g = jc.erdos_renyi(30, 0.2, 4)
    hash(g.edge_array)
    code = (
        "import pickle, sys, jaxcons as jc; g = pickle.loads(sys.stdin.buffer.read()); "
        "h = jc.erdos_renyi(30, 0.2, 4); "
        "print(hash(g.edge_array) == hash(h.edge_array) and g.edge_array == h.edge_array)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], input=pickle.dumps(g), capture_output=True, check=True
    )
    assert out.stdout.decode().strip() == "True"
