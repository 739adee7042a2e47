"""Graph families (`cycle:N`, `er:N:P:SEED`, `rgg:N:R:SEED`, ...) and the spec parser.

Every family is built with NumPy arrays (no Python loop per edge) and checks its size first:
a family is refused, before anything is allocated, when its edge count (for the random families,
its expected edge count) is above `MAX_FAMILY_EDGES`.

The limits and the memory rule are in `_limits`. `as_graph` (coercion of any graph description,
spec strings included) lives here because it needs the spec parser.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ._errors import GraphError
from ._graph import Graph
from ._limits import (  # noqa: F401  (re-exported: the families' limits)
    GRAPH_BYTES_PER_EDGE,
    MAX_FAMILY_EDGES,
    MAX_GRAPH_BYTES,
    check_edge_count,
)
from ._validate import check_range, parse_number

#: `er:N:P:SEED` draws a dense `N x N` matrix of uniforms (the historical draw, so existing seeds
#: keep their graphs) for `N <= ER_DENSE_MAX_N`, and samples the edges sparsely above.
ER_DENSE_MAX_N = 4096
#: Redraws allowed to find a spanning tree (`er`, `rgg`): up to `ER_DENSE_MAX_N` nodes, and above.
MAX_TRIES_SMALL, MAX_TRIES_LARGE = 10_000, 100


def _largest_n(edges_of_n) -> int:
    """The largest `N` with `edges_of_n(N) <= MAX_FAMILY_EDGES` (`edges_of_n` increasing)."""
    lo, hi = 2, 2
    while edges_of_n(hi) <= MAX_FAMILY_EDGES:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if edges_of_n(mid) <= MAX_FAMILY_EDGES else (lo, mid)
    return lo


def _check_family_size(family: str, n: int, edges_of_n) -> None:
    if edges_of_n(n) > MAX_FAMILY_EDGES:
        check_edge_count(
            f"{family}:{n}",
            edges_of_n(n),
            f"N = {n}",
            f"; use N <= {_largest_n(edges_of_n)}",
        )


def _both_ways(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Edges `a -> b` and `b -> a` for each link, as an `(2L, 2)` array, each link's pair
    adjacent (`(a0, b0), (b0, a0), (a1, b1), ...`)."""
    out = np.empty((2 * a.size, 2), dtype=np.int64)
    out[0::2, 0], out[0::2, 1] = a, b
    out[1::2, 0], out[1::2, 1] = b, a
    return out


# ------------------------------------------------------------------------------------ families
def paper4() -> Graph:
    """The paper's Section 6.1 example: 4 nodes, edges `(0,1), (1,2), (2,1), (2,3)`."""
    return Graph(4, [(0, 1), (1, 2), (2, 1), (2, 3)])


def cycle(n: int) -> Graph:
    """Directed cycle `i -> i+1 mod n`."""
    _check_n("cycle", n)
    _check_family_size("cycle", n, lambda m: m)
    j = np.arange(n, dtype=np.int64)
    return Graph(n, np.stack([j, (j + 1) % n], axis=1))


def complete(n: int) -> Graph:
    """Complete digraph: every ordered pair `(j, i)`, `j != i`, sorted by `j` then `i`."""
    _check_n("complete", n)
    _check_family_size("complete", n, lambda m: m * (m - 1))
    return Graph(n, _pairs_from_index(np.arange(n * (n - 1), dtype=np.int64), n))


def path(n: int) -> Graph:
    """Undirected path `0 - 1 - ... - n-1` (both directions of each link)."""
    _check_n("path", n)
    _check_family_size("path", n, lambda m: 2 * (m - 1))
    a = np.arange(n - 1, dtype=np.int64)
    return Graph(n, _both_ways(a, a + 1))


def star(n: int) -> Graph:
    """Undirected star: hub 0 linked both ways to each of the nodes `1..n-1`."""
    _check_n("star", n)
    _check_family_size("star", n, lambda m: 2 * (m - 1))
    leaves = np.arange(1, n, dtype=np.int64)
    return Graph(n, _both_ways(np.zeros_like(leaves), leaves))


def _pairs_from_index(k: np.ndarray, n: int) -> np.ndarray:
    """Ordered pair number `k` in `[0, n (n-1))` as the edge `(j, i)`, `j != i`, numbered in the
    order sorted by `j`, then `i`."""
    j, r = np.divmod(k, n - 1)
    return np.stack([j, r + (r >= j)], axis=1)


def _check_seed(family: str, seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise GraphError(f"{family}: seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _max_tries(n: int, max_tries: int | None) -> int:
    if max_tries is not None:
        return max_tries
    return MAX_TRIES_SMALL if n <= ER_DENSE_MAX_N else MAX_TRIES_LARGE


def erdos_renyi(n: int, p: float, seed: int, max_tries: int | None = None) -> Graph:
    """Erdős–Rényi digraph: each ordered pair `(j, i)`, `j != i`, is an edge with probability
    `p`, independently (the law G(n, p) on ordered pairs); edges sorted by `j`, then `i`.

    Redrawn (from the same generator) until it has a directed spanning tree; deterministic in
    `seed`. **How it is drawn** depends on `n` only: for `n <= ER_DENSE_MAX_N` one uniform per
    ordered pair from a dense `n x n` draw (the historical draw: every seed keeps its graph);
    above, the pairs are sampled sparsely, in `O(n + E)` memory: the gaps between successive
    edges, in the order of the pairs, are geometric with parameter `p`, which is the same law.
    Up to `MAX_TRIES_SMALL` draws for `n <= ER_DENSE_MAX_N`, `MAX_TRIES_LARGE` above (unless
    `max_tries` is given).

    **Raises:** `GraphError` when the expected edge count `p n (n-1)` is above
    `MAX_FAMILY_EDGES` (before anything is drawn), or when no draw has a spanning tree.
    """
    _check_n("er", n)
    check_range("er: p (edge probability)", p, lo=0.0, hi=1.0, error=GraphError)
    seed = _check_seed("er", seed)
    pairs = n * (n - 1)
    spec = f"er:{n}:{p:g}:{seed}"
    check_edge_count(spec, p * pairs, "the expected edge count N (N-1) P")
    rng = np.random.default_rng(seed)
    tries = _max_tries(n, max_tries)
    for _ in range(tries):
        if n <= ER_DENSE_MAX_N:
            mask = rng.random((n, n)) < p  # mask[i, j]: edge j -> i
            np.fill_diagonal(mask, False)
            if not mask.any():
                continue
            src, dst = np.nonzero(mask.T)  # sorted by source, then destination
            edges = np.stack([src, dst], axis=1)
        else:
            k = _bernoulli_positions(rng, pairs, float(p))
            if k.size == 0:
                continue
            check_edge_count(spec, k.size, "the edge count of this draw")
            edges = _pairs_from_index(k, n)
            indeg = np.bincount(edges[:, 1], minlength=n)
            if np.count_nonzero(indeg == 0) > 1:  # two nodes nobody reaches: no spanning tree
                continue
        g = Graph(n, edges)
        if g.has_spanning_tree():
            return g
    lonely = n * (1.0 - p) ** (n - 1)  # expected number of nodes that listen to nobody
    why = (
        f" (a draw has on average N (1-P)^(N-1) = {lonely:.3g} nodes without in-edges; a "
        "spanning tree allows at most one)"
        if lonely > 1
        else ""
    )
    raise GraphError(
        f"{spec}: no draw with a directed spanning tree in {tries} tries{why}; increase p"
    )


def _bernoulli_positions(rng: np.random.Generator, size: int, p: float) -> np.ndarray:
    """Sorted positions in `[0, size)` of independent Bernoulli(`p`) successes, in `O(E)` memory:
    the gaps between successes are i.i.d. geometric(`p`) (numbers of trials, >= 1)."""
    mean = size * p
    batch = int(min(size, mean + 6.0 * math.sqrt(mean) + 64))
    parts, last = [], -1
    while True:
        gaps = rng.geometric(p, size=batch).astype(np.int64)
        np.minimum(gaps, size + 1, out=gaps)  # a gap past the end ends the draw (no overflow)
        pos = last + np.cumsum(gaps)
        inside = pos[pos < size]
        parts.append(inside)
        if inside.size < pos.size:
            break
        last = int(pos[-1])
    return np.concatenate(parts)


def random_geometric(n: int, radius: float, seed: int, max_tries: int | None = None) -> Graph:
    """Random geometric graph (networkx's `random_geometric_graph` in 2 dimensions): `n` points
    uniform in the unit square, a link between two points at Euclidean distance `<= radius`,
    both directions of each link; edges sorted by source, then destination.

    The positions are drawn with `numpy.random.default_rng(seed)`, redrawn until the graph is
    connected (it then has a directed spanning tree); pairs are found with a k-d tree (SciPy), in
    `O(n + E)` memory.

    **Raises:** `GraphError` when `n (n-1) min(1, pi radius^2)` (an upper bound of the expected
    edge count) is above `MAX_FAMILY_EDGES`, before anything is drawn, or when no draw is
    connected.
    """
    _check_n("rgg", n)
    check_range("rgg: R (radius)", radius, lo=0.0, error=GraphError)
    seed = _check_seed("rgg", seed)
    spec = f"rgg:{n}:{radius:g}:{seed}"
    bound = n * (n - 1) * min(1.0, math.pi * float(radius) ** 2)
    check_edge_count(spec, bound, "the expected edge count N (N-1) min(1, pi R^2)")
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    tries = _max_tries(n, max_tries)
    for _ in range(tries):
        pos = rng.random((n, 2))
        links = cKDTree(pos).query_pairs(float(radius), p=2.0, output_type="ndarray")
        if links.shape[0] < n - 1:
            continue
        edges = np.concatenate([links, links[:, ::-1]]).astype(np.int64)
        edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
        g = Graph(n, edges)
        if g.has_spanning_tree():
            return g
    raise GraphError(f"{spec}: no connected draw in {tries} tries; increase R")


def _check_n(family: str, n) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise GraphError(f"{family}: N (number of nodes) must be an integer >= 2, got {n!r}")


FAMILIES = {
    "paper4": "paper4 (the paper's Section 6.1 graph)",
    "cycle": "cycle:N (directed cycle)",
    "complete": "complete:N (complete digraph)",
    "path": "path:N (undirected path)",
    "star": "star:N (undirected star, hub 0)",
    "er": "er:N:P:SEED (Erdős–Rényi digraph with a spanning tree)",
    "rgg": "rgg:N:R:SEED (random geometric graph, unit square, connected)",
}


def from_spec(spec: str) -> Graph:
    """Parse a graph spec: `paper4`, `cycle:N`, `complete:N`, `path:N`, `star:N`, `er:N:P:SEED`,
    `rgg:N:R:SEED`, or the path of an edge-list file (CSV or JSON)."""
    if not isinstance(spec, str) or not spec:
        raise GraphError(f"graph spec must be a non-empty string, got {spec!r}")
    name, *args = spec.split(":")
    if name in FAMILIES:

        def _int(s: str, what: str) -> int:
            try:
                x = parse_number(s)
            except ValueError:
                x = math.nan
            if isinstance(x, int):
                return x
            if math.isfinite(x) and x.is_integer() and abs(x) <= 2**53:  # cycle:1e3
                return int(x)
            raise GraphError(f"graph spec {spec!r}: {what} must be an integer, got {s!r}")

        def _float(s: str, what: str) -> float:
            try:
                return float(parse_number(s))
            except ValueError:
                raise GraphError(
                    f"graph spec {spec!r}: {what} must be a number, got {s!r}"
                ) from None

        if name == "paper4":
            if args:
                raise GraphError(f"graph spec {spec!r}: paper4 takes no arguments")
            return paper4()
        if name in ("er", "rgg"):
            if len(args) != 3:
                raise GraphError(f"graph spec {spec!r}: expected {FAMILIES[name]}")
            build = erdos_renyi if name == "er" else random_geometric
            x = _float(args[1], "P" if name == "er" else "R")
            return build(_int(args[0], "N"), x, _int(args[2], "SEED"))
        if len(args) != 1:
            raise GraphError(f"graph spec {spec!r}: expected {FAMILIES[name]}")
        return {"cycle": cycle, "complete": complete, "path": path, "star": star}[name](
            _int(args[0], "N")
        )
    if os.path.exists(spec):
        return Graph.from_file(spec)
    raise GraphError(
        f"unknown graph spec {spec!r}: expected one of "
        + ", ".join(FAMILIES.values())
        + ", or the path of an existing CSV/JSON edge-list file"
    )


def as_graph(obj) -> Graph:
    """Coerce a `Graph`, a spec string, a networkx graph, an edge list or an adjacency matrix.

    **Arguments:**

    - `obj`: a `Graph` (returned as is); a spec string or path (see `from_spec`); a networkx
      graph (`Graph.from_networkx`: nodes in `g.nodes` order, **edges in `g.edges()` order**,
      i.e. networkx's adjacency order, which per-edge parameters follow; edge attributes other
      than `weight` are kept, see `Graph.edge_attribute`); a square `(n, n)` matrix with `n > 2`
      (`Graph.from_adjacency`, edges sorted by source then destination); or a list of `(j, i)`
      pairs (`Graph.from_edges`, order kept).

    **Returns:** a `Graph`.

    **Raises:** `GraphError` on anything else (for example `None`), naming what was given.
    """
    if isinstance(obj, Graph):
        return obj
    if obj is None or isinstance(obj, (bool, int, float, complex, bytes, dict, set)):
        raise GraphError(
            f"graph must be a jaxcons.Graph, a graph spec (e.g. 'paper4', 'cycle:5'), a networkx "
            f"graph, an edge list or an adjacency matrix, got {type(obj).__name__}"
        )
    if isinstance(obj, (str, os.PathLike)):
        return from_spec(os.fspath(obj))
    try:
        import networkx as nx

        if isinstance(obj, nx.Graph):
            return Graph.from_networkx(obj)
    except ImportError:  # pragma: no cover
        pass
    try:
        arr = np.asarray(obj, dtype=object) if not isinstance(obj, np.ndarray) else obj
    except (TypeError, ValueError):
        arr = None
    if arr is not None and arr.ndim == 2 and arr.shape[0] == arr.shape[1] and arr.shape[0] > 2:
        try:
            a = np.asarray(obj, dtype=np.float64)
        except (TypeError, ValueError):
            raise GraphError("an adjacency matrix must hold numbers") from None
        return Graph.from_adjacency(a)
    try:
        return Graph.from_edges(obj)
    except TypeError:
        raise GraphError(
            f"graph must be a jaxcons.Graph, a graph spec, a networkx graph, an edge list or an "
            f"adjacency matrix, got {type(obj).__name__}"
        ) from None
