"""Directed communication graphs: construction, validation, the spanning-tree check.

Families (`cycle`, `er`, ...) live in `_graph_families`, file readers in `_graph_io`; both are
re-exported here.

Convention (docs/theory/model.md): an edge ``e = (j, i)`` means ``j -> i``, node ``i``
listens to node ``j``. Its single-edge Laplacian is ``L_e = a_e e_i (e_i - e_j)'`` with weight
``a_e > 0`` (default 1), and the graph Laplacian is ``L = sum_e L_e``. The adjacency matrix uses the
same convention: ``A[i, j] = a_e`` for ``e = (j, i)`` (row ``i`` lists whom ``i`` listens to), so
``L = diag(A 1) - A``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float
from scipy.sparse import csgraph

from ._errors import GraphError, SpanningTreeError
from ._graph_io import read_edge_file
from ._limits import GRAPH_MAX_NODES as _MAX_NODES
from ._results import AbstractResult
from ._validate import SMALLEST_NORMAL, as_float_array, check_range, concrete

Edge = tuple[int, int]


class SpanningTreeInfo(AbstractResult):
    """Outcome of the check of assumption (A1).

    **Attributes:**

    - `has_spanning_tree`: whether some node reaches every node along directed edges.
    - `roots`: the nodes that reach every node (empty when there is no spanning tree).
    - `best_root`: the node that reaches the most nodes (a root when `has_spanning_tree`).
    - `unreached`: the nodes that `best_root` does not reach (empty when `has_spanning_tree`).
    """

    has_spanning_tree: bool = eqx.field(static=True)
    roots: tuple[int, ...] = eqx.field(static=True)
    best_root: int = eqx.field(static=True)
    unreached: tuple[int, ...] = eqx.field(static=True)

    def message(self) -> str:
        if self.has_spanning_tree:
            return f"the graph has a directed spanning tree (roots: {_short(self.roots)})"
        return (
            "the graph has no directed spanning tree (assumption A1): no node reaches every node; "
            f"node {self.best_root}, which reaches the most, does not reach nodes "
            f"{_short(self.unreached)}"
        )


def _short(nodes: Sequence[int], limit: int = 20) -> str:
    """`[a, b, c]`, or the first `limit` nodes and the count when there are more."""
    if len(nodes) <= limit:
        return str(list(nodes))
    head = ", ".join(str(v) for v in nodes[:limit])
    return f"[{head}, ...] ({len(nodes)} nodes)"


class _Frozen:
    """An immutable NumPy array usable as static pytree metadata: hashable, compared by value.

    A `Graph`'s structure is static (part of a compiled program's cache key); holding it as
    arrays instead of Python tuples keeps graphs of millions of edges cheap to build, hash and
    compare. The hash is computed once, on first use.
    """

    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        array = np.ascontiguousarray(array)
        array.setflags(write=False)
        self.array = array
        self._hash = None

    def __reduce__(self):
        # Rebuilt from the array alone: the cached hash of bytes is salted per process.
        return type(self), (np.array(self.array),)

    def __array__(self, dtype=None, copy=None):
        return self.array if dtype is None else self.array.astype(dtype)

    def __len__(self) -> int:
        return len(self.array)

    def __hash__(self) -> int:
        if self._hash is None:
            self._hash = hash((self.array.dtype.str, self.array.shape, self.array.tobytes()))
        return self._hash

    def __eq__(self, other) -> bool:
        if self is other:  # the common case in a compiled program's cache lookup: no O(E) pass
            return True
        if not isinstance(other, _Frozen):
            return NotImplemented
        a, b = self.array, other.array
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        if hash(self) != hash(other):
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))

    def __repr__(self) -> str:
        return f"<{self.array.dtype} array of shape {self.array.shape}>"


class _EdgeArrays(_Frozen):
    """The `(E, 2)` int32 array of edges `(j, i)`, with the tuple form built once, on demand."""

    __slots__ = ("_tuple",)

    def __init__(self, pairs: np.ndarray):
        super().__init__(np.asarray(pairs, dtype=np.int32).reshape(-1, 2))
        self._tuple = None

    def as_tuple(self) -> tuple[Edge, ...]:
        if self._tuple is None:
            self._tuple = tuple(
                zip(self.array[:, 0].tolist(), self.array[:, 1].tolist(), strict=True)
            )
        return self._tuple


def _pairs_slow(edges: Sequence) -> np.ndarray:
    """`edges` (any sequence of pairs) as an `(E, 2)` array, element by element: used only when
    NumPy cannot read `edges` as a numeric `(E, 2)` array, so that the message names the edge."""
    out = np.empty((len(edges), 2), dtype=np.int64)
    for idx, e in enumerate(edges):
        try:
            j, i = e
        except (TypeError, ValueError):
            raise GraphError(f"edge {idx} must be a pair (j, i), got {e!r}") from None
        for k, v in enumerate((j, i)):
            if isinstance(v, (bool, np.bool_, str, bytes)):
                raise GraphError(f"edge {idx} = {tuple(e)!r}: node ids must be integers")
            try:
                ok = float(v).is_integer()
            except (TypeError, ValueError, OverflowError):
                ok = False
            if not ok:
                raise GraphError(f"edge {idx} = {tuple(e)!r}: node ids must be integers")
            v = int(v)
            out[idx, k] = v if -(2**62) < v < 2**62 else -1  # out of range either way
    return out


def _edge_pairs(edges, n: int) -> np.ndarray:
    """Validate `edges` for `n` nodes with NumPy (no per-edge Python work on valid input).

    **Returns:** shape `(E, 2)` int32, rows `(j, i)` in the given order.

    **Raises:** `GraphError` naming the first offending edge (in edge order): not a pair, a
    non-integer id, an id outside `[0, n-1]`, a self-loop, a duplicate of an earlier edge.
    """
    if isinstance(edges, _EdgeArrays):
        arr = edges.array
    elif isinstance(edges, np.ndarray):
        arr = edges
    else:
        if not isinstance(edges, (list, tuple)):
            try:
                edges = list(edges)
            except TypeError:
                raise GraphError(
                    f"edges must be a sequence of pairs (j, i), got {type(edges).__name__}"
                ) from None
        if len(edges) == 0:
            raise GraphError("edges must contain at least one edge")
        try:
            arr = np.asarray(edges)
        except (TypeError, ValueError):  # ragged
            arr = None
    if arr is not None and arr.size == 0:
        raise GraphError("edges must contain at least one edge")
    numeric = arr is not None and arr.dtype.kind in "iuf" and arr.ndim == 2 and arr.shape[1] == 2
    if not numeric:
        if arr is not None and arr.dtype.kind in "iufb" and arr.ndim != 2:
            edges = arr if arr.ndim > 0 else [arr]
        arr = _pairs_slow(edges if not isinstance(edges, np.ndarray) else list(edges))
    num = len(arr)
    problems = []  # (first edge index, message); ties resolved in this order of checks
    if arr.dtype.kind == "f":
        bad = ~(np.isfinite(arr).all(1) & (arr == np.round(arr)).all(1))
        if bad.any():
            k = int(np.argmax(bad))
            bad_edge = tuple(arr[k].tolist())
            problems.append((k, f"edge {k} = {bad_edge!r}: node ids must be integers"))
    out = (arr < 0).any(1) | (arr >= n).any(1)
    if out.any():
        k = int(np.argmax(out))
        j, i = (int(v) if float(v).is_integer() else v for v in arr[k].tolist())
        problems.append(
            (k, f"edge {k} = ({j}, {i}): node ids must lie in [0, {n - 1}] for n = {n}")
        )
    # Loops and duplicates are looked for on all edges; an edge with an earlier problem (or the
    # same edge's id problem, listed first) is what is reported.
    pairs = np.where(np.isfinite(arr), arr, -1).astype(np.int64) if arr.dtype.kind == "f" else arr
    pairs = pairs.astype(np.int64)
    loop = pairs[:, 0] == pairs[:, 1]
    if loop.any():
        k = int(np.argmax(loop))
        j, i = pairs[k].tolist()
        problems.append((k, f"edge {k} = ({j}, {i}) is a self-loop; self-loops are not allowed"))
    key = pairs[:, 0] * n + pairs[:, 1]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    later = sk[1:] == sk[:-1]  # order[1:][later]: edges equal to an earlier one
    if later.any():
        k = int(order[1:][later].min())
        first = int(np.flatnonzero(key == key[k])[0])
        j, i = pairs[k].tolist()
        problems.append(
            (
                k,
                f"edge {k} = ({j}, {i}) duplicates edge {first}; each directed edge may appear "
                "once",
            )
        )
    if problems:
        raise GraphError(min(problems, key=lambda p: p[0])[1])  # min: the first of a tie
    del num
    return pairs.astype(np.int32)


def _real_number(x) -> bool:
    """A real number that is not a boolean (or a string, or None)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(
        x, (bool, np.bool_)
    )


class Graph(eqx.Module):
    """A directed graph with optional positive edge weights.

    The structure (`n`, the edges) is static; the weights are a pytree leaf, so `jax.grad` and
    `jax.vmap` see through a `Graph` to its weights. The edges are held as one int32 array
    (`src`, `dst`); validation is vectorised, so graphs of millions of edges build in one pass.

    **Arguments:**

    - `n`: number of nodes, at least 2.
    - `edges`: a sequence of pairs `(j, i)`, or an array of shape `(E, 2)`, `j -> i` (node `i`
      listens to `j`), with `0 <= j, i < n`, `j != i` and no duplicates. The order is kept:
      edge `e` is `edges[e]`.
    - `weights`: `None` (all ones) or an array of shape `(E,)` of positive finite weights.
    - `edge_attrs`: optional per-edge numbers other than the weight, `{name: (E,) values}` (for
      example `q` or `p` read from a networkx graph); `edge_attribute(name)` gives them back.
    - `node_labels`: optional original node ids, `node_labels[k]` is the id of node `k` (set when a
      file's or a networkx graph's ids were renumbered `0..n-1`).

    **Raises:** `GraphError` on fewer than 2 nodes, node ids out of range, self-loops, duplicate
    edges, non-positive or non-finite weights.

    >>> g = Graph(3, [(0, 1), (1, 2)])
    >>> g.num_edges, g.in_degree().tolist()
    (2, [0.0, 1.0, 1.0])
    """

    n: int = eqx.field(static=True)
    edge_array: _EdgeArrays = eqx.field(static=True)
    weights: Float[Array, " E"]
    edge_attrs: tuple[tuple[str, _Frozen], ...] = eqx.field(static=True)
    node_labels: tuple | None = eqx.field(static=True)

    def __init__(
        self,
        n: int,
        edges: Iterable[Sequence[int]] | np.ndarray,
        weights: Any = None,
        *,
        edge_attrs: dict[str, Any] | None = None,
        node_labels: Sequence | None = None,
    ):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise GraphError(f"n (number of nodes) must be an integer >= 2, got {n!r}")
        n = int(n)
        if n < 2:
            raise GraphError(f"n (number of nodes) must be >= 2, got {n}")
        if n > _MAX_NODES:
            raise GraphError(
                f"n (number of nodes) must be at most {_MAX_NODES} (node ids are int32), got {n}"
            )
        pairs = edges if isinstance(edges, _EdgeArrays) else _EdgeArrays(_edge_pairs(edges, n))
        num = len(pairs)
        self.n = n
        self.edge_array = pairs
        if weights is None:
            self.weights = np.ones(num, dtype=np.float64)
        else:
            w = as_float_array(weights, "weights")
            if w.shape != (num,):
                raise GraphError(f"weights must have shape ({num},) (one per edge), got {w.shape}")
            check_range("weights", w, lo=0.0, floor=SMALLEST_NORMAL, error=GraphError)
            self.weights = w
        attrs = []
        for name, values in (edge_attrs or {}).items():
            try:
                arr = np.asarray(values)
                if arr.dtype.kind not in "iuf":
                    raise TypeError
                arr = arr.astype(np.float64)
            except (TypeError, ValueError):
                raise GraphError(f"edge attribute {name!r} must hold real numbers") from None
            if arr.shape != (num,):
                raise GraphError(
                    f"edge attribute {name!r} must have shape ({num},) (one per edge), "
                    f"got {arr.shape}"
                )
            attrs.append((str(name), _Frozen(arr)))
        self.edge_attrs = tuple(sorted(attrs, key=lambda a: a[0]))
        if node_labels is not None:
            node_labels = tuple(node_labels)
            if len(node_labels) != n:
                raise GraphError(
                    f"node_labels must have one label per node ({n}), got {len(node_labels)}"
                )
        self.node_labels = node_labels

    # ----------------------------------------------------------------------------- structure
    @property
    def num_edges(self) -> int:
        return len(self.edge_array)

    @property
    def edges(self) -> tuple[Edge, ...]:
        """The edges as a tuple of pairs `(j, i)`, in edge order (built once, on first use)."""
        return self.edge_array.as_tuple()

    @property
    def src(self) -> np.ndarray:
        """Shape `(E,)` int32 (read-only): the speaking node `j` of each edge `(j, i)`."""
        return self.edge_array.array[:, 0]

    @property
    def dst(self) -> np.ndarray:
        """Shape `(E,)` int32 (read-only): the listening node `i` of each edge `(j, i)`."""
        return self.edge_array.array[:, 1]

    def with_weights(self, weights) -> Graph:
        """The same structure (edge attributes, node labels) with new weights (shape `(E,)`)."""
        return Graph(
            self.n,
            self.edge_array,
            weights,
            edge_attrs=dict(self.edge_attrs),
            node_labels=self.node_labels,
        )

    def edge_attribute(self, name: str) -> np.ndarray | None:
        """Shape `(E,)` float64, in edge order: the per-edge attribute `name`, or `None` if absent.

        Attributes come from `Graph(..., edge_attrs=...)` or from a networkx graph's edge data
        (every numeric attribute other than `weight`; `nan` on edges that lack it).

        >>> import networkx as nx
        >>> g = nx.DiGraph(); g.add_edge(0, 1, q=0.3); g.add_edge(1, 0, q=0.8)
        >>> Graph.from_networkx(g).edge_attribute("q").tolist()
        [0.3, 0.8]
        """
        for key, values in self.edge_attrs:
            if key == name:
                return np.array(values.array, dtype=np.float64)
        return None

    @property
    def is_weighted(self) -> bool:
        w = concrete(self.weights)
        return w is None or not np.all(w == 1.0)

    def adjacency(self) -> Float[Array, "n n"]:
        """Dense `(n, n)` weighted adjacency, `A[i, j] = a_e` for `e = (j, i)`."""
        w = jnp.asarray(self.weights)  # float32 unless float64 is enabled (host copy: float64)
        return jnp.zeros((self.n, self.n), w.dtype).at[self.dst, self.src].add(w)

    def laplacian(self) -> Float[Array, "n n"]:
        """Dense `(n, n)` Laplacian `L = sum_e a_e e_i (e_i - e_j)'`."""
        a = self.adjacency()
        return jnp.diag(a.sum(axis=1)) - a

    def edge_laplacians(self) -> Float[Array, "E n n"]:
        """Shape `(E, n, n)`: the single-edge Laplacians `L_e` (dense; for small graphs)."""
        e = jnp.arange(self.num_edges)
        w = jnp.asarray(self.weights)
        out = jnp.zeros((self.num_edges, self.n, self.n), w.dtype)
        out = out.at[e, self.dst, self.dst].set(w)
        return out.at[e, self.dst, self.src].set(-w)

    def in_degree(self, weighted: bool = True) -> np.ndarray:
        """Shape `(n,)`: the (weighted) in-degree of each node (number of nodes it listens to)."""
        w = concrete(self.weights) if weighted else None
        w = np.ones(self.num_edges) if w is None else w.astype(np.float64)
        return np.bincount(self.dst, weights=w, minlength=self.n)

    def in_neighbours(self) -> list[list[int]]:
        nb: list[list[int]] = [[] for _ in range(self.n)]
        for j, i in self.edge_array.array.tolist():
            nb[i].append(j)
        return nb

    # ----------------------------------------------------------------------- assumption (A1)
    def spanning_tree(self) -> SpanningTreeInfo:
        """Check assumption (A1): is there a node from which every node is reachable?

        One condensation of the graph into strongly connected components (SciPy), `O(N + E)`:
        (A1) holds iff exactly one component has no edge coming in from another component; its
        nodes are the roots. Without a spanning tree, `best_root` is searched among the smallest
        node of each source component (at most `_MAX_SOURCE_SEARCHES` of them, the largest first).
        """
        import scipy.sparse as sp

        src, dst = self.src, self.dst
        a = sp.csr_matrix(
            (np.ones(src.size, dtype=np.int8), (src, dst)), shape=(self.n, self.n)
        )  # a[j, i] = 1 for the edge j -> i
        ncomp, labels = csgraph.connected_components(a, directed=True, connection="strong")
        cross = labels[src] != labels[dst]
        indeg = np.bincount(labels[dst][cross], minlength=ncomp)
        sources = np.flatnonzero(indeg == 0)
        if sources.size == 1:
            roots = tuple(int(v) for v in np.flatnonzero(labels == sources[0]))
            return SpanningTreeInfo(True, roots, roots[0], ())
        # No spanning tree: a node reaching the most nodes lies in a source component.
        sizes = np.bincount(labels, minlength=ncomp)
        first = np.full(ncomp, self.n, dtype=np.int64)
        np.minimum.at(first, labels, np.arange(self.n))
        order = sorted(sources.tolist(), key=lambda c: (-sizes[c], first[c]))
        best, best_count, best_reach = self.n, -1, None
        for c in order[:_MAX_SOURCE_SEARCHES]:
            rep = int(first[c])
            reach = csgraph.breadth_first_order(a, rep, directed=True, return_predecessors=False)
            if reach.size > best_count or (reach.size == best_count and rep < best):
                best, best_count, best_reach = rep, reach.size, reach
        seen = np.zeros(self.n, bool)
        seen[best_reach] = True
        unreached = tuple(int(v) for v in np.flatnonzero(~seen))
        return SpanningTreeInfo(False, (), best, unreached)

    def has_spanning_tree(self) -> bool:
        return self.spanning_tree().has_spanning_tree

    def require_spanning_tree(self, what: str = "this analysis") -> None:
        """Raise `SpanningTreeError` (naming the unreached nodes) unless (A1) holds."""
        require_spanning_tree(self, what)

    # ------------------------------------------------------------------------- constructors
    @classmethod
    def from_edges(cls, edges, n: int | None = None, weights=None) -> Graph:
        """From a list of `(j, i)` pairs (or an `(E, 2)` array); `n` defaults to the largest
        node id + 1."""
        if not isinstance(edges, (np.ndarray, list, tuple)):
            try:
                edges = list(edges)
            except TypeError:
                raise GraphError(
                    "edges must be a list of pairs (j, i) of integer node ids"
                ) from None
        if n is None:
            if len(edges) == 0:
                raise GraphError("edges must contain at least one edge")
            try:
                arr = np.asarray(edges)
            except (TypeError, ValueError):
                arr = None
            if arr is not None and arr.dtype.kind in "iuf" and arr.ndim == 2 and arr.shape[1] == 2:
                top = float(np.max(arr))
                n = int(top) + 1 if math.isfinite(top) and top < 2**62 else 0
            else:
                try:
                    n = int(max(max(int(a), int(b)) for a, b in edges)) + 1
                except (TypeError, ValueError):
                    raise GraphError("edges must be pairs (j, i) of integer node ids") from None
        return cls(n, edges, weights)

    @classmethod
    def from_networkx(cls, g) -> Graph:
        """From a networkx graph (`DiGraph`, or `Graph`: both directions of each link).

        **Conventions** (those of networkx):

        - nodes are numbered `0..n-1` in the order of `g.nodes` (the original ids are kept in
          `node_labels` when they are not already `0..n-1` in that order);
        - edges keep the order of `g.edges()` (adjacency order: by source node in `g.nodes`
          order, then in insertion order of its successors); a per-edge parameter given as an
          array follows this order;
        - a networkx edge `(u, v)` is `u -> v`: `v` listens to `u`;
        - the edge attribute `weight` is the weight (default 1); every other numeric attribute
          (for example `q`, `p`) is kept and read with `edge_attribute(name)` (`nan` on edges
          that lack it).
        """
        import networkx as nx

        if not isinstance(g, nx.Graph):
            raise GraphError(f"expected a networkx graph, got {type(g).__name__}")
        if g.is_multigraph():
            raise GraphError("multigraphs are not supported: each directed edge may appear once")
        if not g.is_directed():
            g = g.to_directed()
        nodes = list(g.nodes)
        index = {v: k for k, v in enumerate(nodes)}
        edges, weights, datas = [], [], []
        for u, v, data in g.edges(data=True):
            edges.append((index[u], index[v]))
            w = data.get("weight", 1.0)
            if not _real_number(w):
                raise GraphError(
                    f"networkx edge ({u!r}, {v!r}): the attribute 'weight' must be a real number, "
                    f"got {w!r} ({type(w).__name__})"
                )
            weights.append(w)
            datas.append(data)
        names = sorted(
            {
                k
                for d in datas
                for k, x in d.items()
                if k != "weight"
                and isinstance(x, (int, float, np.integer, np.floating))
                and not isinstance(x, (bool, np.bool_))
            },
            key=str,
        )
        attrs = {}
        for name in names:
            vals = []
            for d in datas:
                x = d.get(name)
                ok = isinstance(x, (int, float, np.integer, np.floating))
                vals.append(float(x) if ok and not isinstance(x, bool) else np.nan)
            attrs[str(name)] = vals
        labels = None if nodes == list(range(len(nodes))) else nodes
        return cls(len(index), edges, weights, edge_attrs=attrs, node_labels=labels)

    @classmethod
    def from_adjacency(cls, a) -> Graph:
        """From a dense `(n, n)` matrix with `A[i, j] > 0` for each edge `j -> i` (its weight)."""
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] != a.shape[1]:
            raise GraphError(f"adjacency matrix must be square (n, n), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise GraphError("adjacency matrix entries must be finite")
        if np.any(a < 0):
            raise GraphError("adjacency matrix entries must be >= 0 (0 means no edge)")
        if np.any(np.diag(a) != 0):
            k = int(np.flatnonzero(np.diag(a))[0])
            raise GraphError(f"adjacency matrix has a self-loop at node {k} (nonzero diagonal)")
        src, dst = np.nonzero(a.T)  # row-major over a.T: sorted by source, then destination
        return cls(a.shape[0], np.stack([src, dst], axis=1), a[dst, src])

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Graph:
        """From an edge-list file: CSV `src,dst[,weight]` (optional header) or JSON.

        **CSV:** one edge per line; blank and `#` lines skipped; a UTF-8 byte-order mark is
        dropped. The first line may be a header naming the columns in any order: `src` (or
        `source`), `dst` (or `target`), optionally `weight`; columns are read by name. A first
        line that is neither an edge nor such a header is refused.

        **JSON:** a list of `[src, dst]` / `[src, dst, weight]` / `{"src", "dst", "weight"}`
        edges, or an object with the key `edges` and optionally `n` and `weights`. Conflicts
        are refused: a weight given both by `weights` and on an edge, a key twice in one object,
        unknown keys, values that are not numbers.

        Numbers are plain decimal or scientific notation (`1_0` is refused). Files of millions
        of edges are parsed by NumPy; every error names the file and the line or edge.

        **Node ids.** When the ids in the edges are `0..n-1` they are the nodes. Otherwise (for
        example `5, 7, 9`, or `0, 1, 3`) and unless a JSON `n` is given, the ids are **renumbered
        `0..n-1` in sorted order**: node `k` is the `k`-th smallest id, `node_labels` keeps the
        original ids, and `describe()` / `renumbered_note()` say so (the command line prints the
        note on stderr). With a JSON `n`, ids are kept as given and must lie in `[0, n-1]`.
        Negative ids are refused; devices, pipes and non-UTF-8 files are refused.
        """
        data = read_edge_file(path)
        try:
            return cls(data.n, data.pairs, data.weights, node_labels=data.labels)
        except GraphError as exc:
            raise GraphError(f"{data.path}: {exc}") from None

    @classmethod
    def from_spec(cls, spec: str) -> Graph:
        """Deprecated: use `jaxcons.from_spec(spec)` (the same function)."""
        import warnings

        from ._graph_families import from_spec  # a deprecated shim: the families sit above

        warnings.warn(
            "Graph.from_spec is deprecated; use jaxcons.from_spec", DeprecationWarning, stacklevel=2
        )
        return from_spec(spec)

    def to_networkx(self):
        import networkx as nx

        g = nx.DiGraph()
        g.add_nodes_from(range(self.n))
        w = np.asarray(self.weights, dtype=np.float64).tolist()
        g.add_weighted_edges_from(
            (j, i, a) for (j, i), a in zip(self.edge_array.array.tolist(), w, strict=True)
        )
        return g

    def describe(self) -> str:
        kind = "weighted " if self.is_weighted else ""
        text = f"{kind}digraph with {self.n} nodes and {self.num_edges} edges"
        note = self.renumbered_note()
        return text if note is None else f"{text} ({note})"

    def renumbered_note(self) -> str | None:
        """`None`, or a sentence saying how the original node ids were renumbered `0..n-1`."""
        if self.node_labels is None:
            return None
        return f"node ids {_short(list(self.node_labels))} renumbered 0..{self.n - 1} in this order"


_MAX_SOURCE_SEARCHES = 64


def spanning_tree_message(graph: Graph, what: str) -> str | None:
    """The shared (A1) message for `what`, or `None` when the graph has a directed spanning tree.

    For callers that only flag (warn) instead of refusing; `require_spanning_tree` raises it.
    """
    info = graph.spanning_tree()
    if info.has_spanning_tree:
        return None
    return f"{what} requires a directed spanning tree: {info.message()}"


def require_spanning_tree(graph: Graph, what: str) -> None:
    """Raise `SpanningTreeError` unless `graph` satisfies assumption (A1).

    **Arguments:**

    - `graph`: the communication graph.
    - `what`: the analysis that needs (A1), named in the message (e.g. `"tau_dagger"`).

    **Raises:** `SpanningTreeError` naming `what`, the node that reaches the most nodes and the
    nodes it does not reach. The check is `O(N + E)`.
    """
    msg = spanning_tree_message(graph, what)
    if msg is not None:
        raise SpanningTreeError(msg)


__all__ = [
    "Graph",
    "SpanningTreeInfo",
    "require_spanning_tree",
    "spanning_tree_message",
]
