"""The i.i.d. threshold of a network that is not strongly connected, block by block.

Order the nodes by the strongly connected components of the graph, sources first (information
flows from the one source component `R` that a spanning tree needs to the rest). In the
coordinates `z = x - (mean of x over R) 1` the update `W = I - tau L` is block lower
triangular: `z_R` evolves by itself (the consensus problem of `R` alone, modulo `1`), and a
component `C` downstream by `W_CC = I - tau (L_C + D_C)` (`L_C` its internal Laplacian, `D_C`
the weighted in-degree from outside `C`) plus terms from upstream. The second-moment operator
is then block triangular too, over pairs of components, and its spectral radius is the largest
of the diagonal blocks'. A pair of distinct components has independent edges, so its block is
`E[W_aa] (x) E[W_bb]`, whose radius `rho(E W_aa) rho(E W_bb)` is at most the larger of
`rho(E[W_aa (x) W_aa])` and `rho(E[W_bb (x) W_bb])` (the second-moment map preserves the
positive semidefinite cone and dominates `Q -> E[W] Q E[W]'` on it). So

    rho(T_tau) = max(rho_R(tau), max over downstream components C of rho(E[W_CC (x) W_CC])).

A downstream component of one node `i` has the scalar block `E[(1 - tau S_i)^2] = 1 - 2 tau m_i
+ tau^2 s_i`, `S_i` the weighted sum of its on in-edges (`m_i = E S_i`, `s_i = E S_i^2`): below 1
exactly on `(0, 2 m_i / s_i)`. Where every downstream component is one node (a directed tree,
a hierarchy hanging off a strongly connected group), the threshold is the smallest of those
closed forms and of `R`'s own threshold, found on `R` alone. That is also where the whole
operator's eigenvalues are least trustworthy: several nodes of equal in-weight cross 1 at the
same `tau`, a multiple eigenvalue that float64 eigen-solves place only to about a root of the
rounding.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components


def downstream_nodes(n: int, edges, w) -> tuple[np.ndarray, np.ndarray] | None:
    """`(root, others)`: the nodes of the source component and the rest, where the graph is not
    strongly connected and every component but the source is one node; else `None`."""
    src = np.array([e[0] for e in edges], np.int64)
    dst = np.array([e[1] for e in edges], np.int64)
    keep = np.asarray(w, np.float64) != 0.0
    adj = csr_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n))
    k, label = connected_components(adj, directed=True, connection="strong")
    if k == 1:
        return None
    sizes = np.bincount(label, minlength=k)
    # source components: no edge into them from another component
    fed = np.zeros(k, bool)
    cross = label[src[keep]] != label[dst[keep]]
    fed[label[dst[keep]][cross]] = True
    sources = np.flatnonzero(~fed)
    if sources.size != 1:
        return None  # no spanning tree (refused before this is asked)
    root = int(sources[0])
    if np.any(np.delete(sizes, root) > 1):
        return None
    nodes = np.arange(n)
    return nodes[label == root], nodes[label != root]


def node_thresholds(n: int, edges, w, q, nodes) -> np.ndarray:
    """`2 m_i / s_i` for each of `nodes`: where `E[(1 - tau S_i)^2]`, `S_i` the weighted sum of
    node `i`'s on in-edges, reaches 1 (`m_i = sum q_e a_e`, `s_i = sum q_e (1 - q_e) a_e^2 +
    m_i^2`, over the edges `e` into `i`)."""
    dst = np.array([e[1] for e in edges], np.int64)
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    m = np.bincount(dst, weights=q * w, minlength=n)
    var = np.bincount(dst, weights=q * (1.0 - q) * w * w, minlength=n)
    nodes = np.asarray(nodes, np.int64)
    return 2.0 * m[nodes] / (var[nodes] + m[nodes] ** 2)


def node_rho(n: int, edges, w, q, nodes, tau: float) -> float:
    """The largest of the one-node blocks `E[(1 - tau S_i)^2]` over `nodes` at `tau`."""
    dst = np.array([e[1] for e in edges], np.int64)
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    m = np.bincount(dst, weights=q * w, minlength=n)[nodes]
    s = np.bincount(dst, weights=q * (1.0 - q) * w * w, minlength=n)[nodes] + m**2
    return float(np.max(1.0 - 2.0 * tau * m + tau * tau * s))
