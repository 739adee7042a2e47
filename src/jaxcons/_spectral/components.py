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

A downstream component `C` of several nodes (clusters fed by a leader group) has the grounded
block `X -> E[W_CC X W_CC']` on `|C| x |C|` matrices (`GroundedBlock`), quadratic in `tau` like
the whole operator and, `L_C + D_C` being a nonsingular M-matrix, below 1 for small `tau`; it
is solved densely where its state is small (`BLOCK_STATE_MAX`). With Markov links the block
runs on the modes of the chains of the edges into and inside `C` (`Q_m -> sum Pi[m, m'] W_m Q_m
W_m'`, the edges of distinct blocks being independent chains). Each block's operator maps the
positive semidefinite cone into itself, so its spectral radius is an eigenvalue (Krein-Rutman)
and `rho = 1` only where 1 is an eigenvalue: a real root of the block's quadratic eigenproblem.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sla
from scipy.optimize import brentq
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .eigensolve import DENSE_ULPS, _perron_index, eigenvalue_rounding
from .geneig_markov import quadratic_eigvals


def downstream_nodes(n: int, edges, w) -> tuple[np.ndarray, np.ndarray] | None:
    """`(root, others)`: the nodes of the source component and the rest, where the graph is not
    strongly connected and every component but the source is one node; else `None`."""
    split = downstream_components(n, edges, w)
    if split is None or any(c.size > 1 for c in split[1]):
        return None
    root, comps = split
    return root, np.sort(np.concatenate(comps))


def downstream_components(n: int, edges, w) -> tuple[np.ndarray, tuple[np.ndarray, ...]] | None:
    """`(root, components)`: the nodes of the source component and those of each component
    downstream of it (ascending, components ordered by their smallest node), where the graph
    (its edges of nonzero weight) is not strongly connected and has one source component; else
    `None`."""
    src = np.array([e[0] for e in edges], np.int64)
    dst = np.array([e[1] for e in edges], np.int64)
    keep = np.asarray(w, np.float64) != 0.0
    adj = csr_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n))
    k, label = connected_components(adj, directed=True, connection="strong")
    if k == 1:
        return None
    # source components: no edge into them from another component
    fed = np.zeros(k, bool)
    cross = label[src[keep]] != label[dst[keep]]
    fed[label[dst[keep]][cross]] = True
    sources = np.flatnonzero(~fed)
    if sources.size != 1:
        return None  # no spanning tree (refused before this is asked)
    root = int(sources[0])
    nodes = np.arange(n)
    comps = [nodes[label == c] for c in range(k) if c != root]
    comps.sort(key=lambda c: int(c[0]))
    return nodes[label == root], tuple(comps)


def structural_split(n: int, edges, markov: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """`downstream_nodes` of the edges alone (every weight taken as nonzero: an edge of
    weight 0 leaves the decomposition valid), and, for a Markov model, only where every
    downstream node has at most `MARKOV_NODE_MAX_IN` in-edges (its block's modes); else
    `None`. A function of the structure, as the programs and choices built on it must be."""
    split = downstream_nodes(n, edges, np.ones(len(edges)))
    if split is None or not markov:
        return split
    return split if markov_nodes_fit(n, edges, split[1]) else None


def markov_nodes_fit(n: int, edges, nodes) -> bool:
    """Whether each of `nodes` has at most `MARKOV_NODE_MAX_IN` in-edges: its Markov block (on
    the modes of its in-edges) is then solved on its own."""
    indeg = np.bincount([b for _, b in edges], minlength=n)
    return int(indeg[np.asarray(nodes, np.int64)].max()) <= MARKOV_NODE_MAX_IN


def source_edges(edges, root) -> tuple[np.ndarray, tuple]:
    """`(keep, sub_edges)`: the indices of the edges inside the source component `root` (in
    edge order) and those edges with their nodes renumbered by position in `root`: the source
    component as a network of its own."""
    index = {int(v): k for k, v in enumerate(root)}
    keep = np.array([k for k, (a, b) in enumerate(edges) if a in index and b in index], np.int64)
    return keep, tuple((index[int(edges[k][0])], index[int(edges[k][1])]) for k in keep)


def _node_moments(n: int, edges, w, q, nodes) -> tuple[np.ndarray, np.ndarray]:
    """`(m_i, s_i) = (E S_i, E S_i^2)` for each of `nodes`, `S_i` the weighted sum of node
    `i`'s on in-edges (i.i.d. Bernoulli `q_e`, weights `a_e`): `m_i = sum q_e a_e`,
    `s_i = sum q_e (1 - q_e) a_e^2 + m_i^2` over the edges `e` into `i`."""
    dst = np.array([e[1] for e in edges], np.int64)
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    nodes = np.asarray(nodes, np.int64)
    m = np.bincount(dst, weights=q * w, minlength=n)[nodes]
    var = np.bincount(dst, weights=q * (1.0 - q) * w * w, minlength=n)[nodes]
    return m, var + m * m


def node_thresholds(n: int, edges, w, q, nodes) -> np.ndarray:
    """`2 m_i / s_i` for each of `nodes` (`_node_moments`): where `E[(1 - tau S_i)^2] =
    1 - 2 tau m_i + tau^2 s_i` reaches 1."""
    m, s = _node_moments(n, edges, w, q, nodes)
    return 2.0 * m / s


def node_block_values(n: int, edges, w, q, nodes, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """`(E[(1 - tau S_i)^2], 1 + 2 tau m_i + tau^2 s_i)` for each of `nodes`: the one-node
    blocks and the size of the terms summed into each (their rounding's scale)."""
    m, s = _node_moments(n, edges, w, q, nodes)
    return 1.0 - 2.0 * tau * m + tau * tau * s, 1.0 + 2.0 * tau * m + tau * tau * s


def node_rho(n: int, edges, w, q, nodes, tau: float) -> float:
    """The largest of the one-node blocks `E[(1 - tau S_i)^2]` over `nodes` at `tau`."""
    m, s = _node_moments(n, edges, w, q, nodes)
    return float(np.max(1.0 - 2.0 * tau * m + tau * tau * s))


# ------------------------------------------------------------------------------ Markov nodes
#: the in-degree up to which a downstream node's Markov block (`2^d` modes of its in-edges'
#: chains) is solved on its own; a node with more in-edges leaves the whole operator to solve.
MARKOV_NODE_MAX_IN = 10


def markov_node_block(w, p, q) -> tuple[np.ndarray, np.ndarray]:
    """`(S, Pi)` of one downstream node whose in-edges have weights `w`, failure probabilities
    `p` and recovery probabilities `q` (one two-state chain each, independent): `S[a]` the
    node's weighted in-degree in mode `a` of those edges (bit `d - 1 - k` of `a`: edge `k` on),
    `Pi` the `2^d x 2^d` transition matrix of the modes. The node's block of the second-moment
    operator (Gamma Theta) is `diag((1 - tau S)^2) Pi'`: the other edges' chains leave it with
    a factor of radius 1."""
    S = np.zeros(1)
    Pi = np.ones((1, 1))
    for a, pe, qe in zip(w, p, q, strict=True):
        S = (S[:, None] + np.array([0.0, a])[None, :]).ravel()  # the new edge's bit: lowest
        Pi = np.kron(Pi, np.array([[1.0 - qe, qe], [pe, 1.0 - pe]]))
    return S, Pi


def markov_node_rho(S, Pi, tau: float) -> float:
    """`rho(diag((1 - tau S)^2) Pi')` (dense; a few modes)."""
    M = ((1.0 - tau * S) ** 2)[:, None] * Pi.T
    return float(np.abs(np.linalg.eigvals(M)).max())


def markov_node_threshold(S, Pi) -> float | None:
    """The first `tau > 0` at which `rho(diag((1 - tau S)^2) Pi') = 1`, from the quadratic
    eigenproblem `det((Pi' - I) - 2 tau diag(S) Pi' + tau^2 diag(S)^2 Pi') = 0` (one dense QZ of
    twice the modes; `rho = 1` only where 1 is an eigenvalue, the Perron root of a nonnegative
    matrix): the smallest positive real root at which 1 is the spectral radius. `None` where
    the root at `tau = 0` (`Pi` is stochastic) is not told apart from the rest, or no root is
    confirmed (the caller then solves the whole operator)."""
    roots = quadratic_eigvals(Pi.T, -2.0 * S[:, None] * Pi.T, (S * S)[:, None] * Pi.T)
    scale = 2.0 / float(S.max())  # every mode's (1 - tau S)^2 <= 1 up to here
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    if np.any((np.abs(real) > 1e-14 * scale) & (np.abs(real) < 1e-6 * scale)):
        return None  # roots near 0 spread: a chain close to reducible
    for r in np.sort(real[real >= 1e-6 * scale]):
        lo, hi = r * (1.0 - 1e-9), r * (1.0 + 1e-9)
        if markov_node_rho(S, Pi, lo) < 1.0 and abs(markov_node_rho(S, Pi, r) - 1.0) < 1e-9:
            return float(r)
        if markov_node_rho(S, Pi, hi) > 1.0 + 1e-9:  # crossed 1 elsewhere: not this root
            return None
    return None


# -------------------------------------------------------------- components of several nodes
#: The whole operator's state (`N^2` numbers for i.i.d. links, `2^|E| N^2` for Markov links) up
#: to which a network with components of several nodes downstream is solved as one: a dense
#: solve there is exact and cheap; the blocks serve the networks past it.
WHOLE_SMALL_STATE = 1024

#: The largest state (`|C|^2` numbers for i.i.d. links, `2^d |C|^2` for Markov links on `d`
#: edges) of a downstream component's block solved on its own, densely (its quadratic
#: eigenproblem is one QZ of twice this size); a larger block leaves the whole operator to solve.
BLOCK_STATE_MAX = 512


@dataclasses.dataclass(frozen=True)
class GroundedBlock:
    """The block of a downstream component `C` (`components.py`): `T(tau) = T0 + tau T1 +
    tau^2 T2` on `vec(X)`, `X` the `|C| x |C|` second moment of the component's disagreement
    with the source (i.i.d. links), or on the stack of one such `X` per mode of the chains of
    the edges into and inside `C` (Markov links). `scale`: `2 / ` the largest weighted
    in-degree in `C` (all edges on), the scale of the block's `tau`."""

    nodes: np.ndarray
    edges: np.ndarray  # indices of the edges into and inside C
    T0: np.ndarray
    T1: np.ndarray
    T2: np.ndarray
    scale: float
    markov: bool

    def matrix(self, tau: float) -> np.ndarray:
        return self.T0 + tau * self.T1 + (tau * tau) * self.T2

    def rho(self, tau: float) -> float:
        return float(np.abs(np.linalg.eigvals(self.matrix(tau))).max())

    def rounding(self, tau: float) -> float:
        """The rounding error of the dense radius at `tau` (`eigenvalue_rounding`)."""
        K = self.matrix(tau)
        ev, vl, vr = sla.eig(K, left=True, right=True)
        k = _perron_index(ev)
        rho = float(np.abs(ev).max())
        return max(
            DENSE_ULPS * float(np.finfo(np.float64).eps),
            eigenvalue_rounding(K, vr[:, k], vl[:, k], rho),
        )

    def bracket(self, tau: float, d: float) -> tuple[float, float] | None:
        """`(lo, hi)` around the root `tau` with `rho(lo) < 1` and `rho(hi) > 1` by more than
        the radius's rounding (half-width `d tau` at least, doubled until they are): where
        `rho - 1` changes slowly near the root (an edge probability close to 0) float64
        places the root only that far. `None` where no such end is found."""
        lo = hi = None
        w = d
        while w < 0.5 and lo is None:
            t = tau * (1.0 - w)
            if self.rho(t) < 1.0 - self.rounding(t):
                lo = t
            w *= 4.0
        w = d
        while w < 4.0 and hi is None:
            t = tau * (1.0 + w)
            if self.rho(t) > 1.0 + self.rounding(t):
                hi = t
            w *= 4.0
        return None if lo is None or hi is None else (lo, hi)

    def threshold(self, polish: bool = True) -> float | None:
        """The first `tau > 0` with `rho(T(tau)) = 1` (a real root of `det(T(tau) - I) = 0` at
        which the radius crosses 1), polished to rounding (else as the eigenproblem gives it,
        to about `1e-9`); `None` where no root is confirmed (the caller then solves the whole
        operator)."""
        if self.markov:  # T0 is stochastic: a root at 0 besides the others
            roots = quadratic_eigvals(self.T0, self.T1, self.T2)
        else:  # T0 = I: det(tau (T1 + tau T2)) = 0, the roots of the pencil (-T1, T2)
            with np.errstate(divide="ignore", invalid="ignore"):
                roots = sla.eigvals(-self.T1, self.T2, check_finite=False)
            roots = roots[np.isfinite(roots)]
        return _first_crossing(roots, self.rho, self.scale, root_at_zero=self.markov, polish=polish)


def _first_crossing(
    roots, rho, scale: float, *, root_at_zero: bool, polish: bool = True
) -> float | None:
    """The smallest of the real positive `roots` at which `rho` crosses 1 from below (within
    `1e-9` of it), polished by Brent's method on `rho - 1` there; `None` where none is
    confirmed, where a crossing is seen before the root, or (`root_at_zero`) where the roots
    near 0 spread."""
    roots = np.asarray(roots)
    real = roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))].real
    if root_at_zero and np.any((np.abs(real) > 1e-14 * scale) & (np.abs(real) < 1e-6 * scale)):
        return None  # roots near 0 spread: a chain close to reducible
    for r in np.sort(real[real >= 1e-6 * scale]):
        lo, hi = r * (1.0 - 1e-9), r * (1.0 + 1e-9)
        rlo, rhi = rho(lo), rho(hi)
        if rlo < 1.0 <= rhi:
            if not polish:
                return float(r)
            return float(brentq(lambda t: rho(t) - 1.0, lo, hi, xtol=4e-16 * r, rtol=8.9e-16))
        if rhi > 1.0 + 1e-9:  # crossed 1 elsewhere: not this root
            return None
    return None


def whole_is_small(n: int, num_edges: int, markov: bool) -> bool:
    """Whether the whole operator's state is at most `WHOLE_SMALL_STATE`."""
    if markov and num_edges >= 64:
        return False
    return (n * n << num_edges if markov else n * n) <= WHOLE_SMALL_STATE


def block_state(edges, nodes, markov: bool) -> int:
    """The state size of the block of the downstream component `nodes` (`GroundedBlock`):
    `|C|^2`, times `2^d` for Markov links on the `d` edges into and inside it."""
    inside = {int(v) for v in nodes}
    c = len(inside)
    if not markov:
        return c * c
    d = sum(1 for _, b in edges if int(b) in inside)
    return c * c << d if d < 64 else 1 << 64


def grounded_block(n: int, edges, w, q, p, nodes) -> GroundedBlock | None:
    """The block of the downstream component `nodes` (`GroundedBlock`) of a model with edge
    weights `w`, on-probabilities (i.i.d.) or recovery probabilities (Markov) `q` and failure
    probabilities `p` (`None`: i.i.d.); `None` where its state exceeds `BLOCK_STATE_MAX`.

    In the component's coordinates an edge `j -> i` into `C` (`i` in `C`) contributes
    `a (e_i e_i' - e_i e_j')` to `L_C + D_C` when `j` is in `C` too and `a e_i e_i'` when `j`
    is upstream (its term in `j`'s disagreement is driven by the upstream blocks)."""
    nodes = np.asarray(nodes, np.int64)
    index = {int(v): k for k, v in enumerate(nodes)}
    c = nodes.size
    ks = np.array([k for k, (_, b) in enumerate(edges) if int(b) in index], np.int64)
    d = ks.size
    markov = p is not None
    state = block_state(edges, nodes, markov)
    if state > BLOCK_STATE_MAX:
        return None
    w = np.asarray(w, np.float64)
    A = np.zeros((d, c, c))
    for t, k in enumerate(ks):
        a, b = int(edges[k][0]), int(edges[k][1])
        i = index[b]
        A[t, i, i] = w[k]
        if a in index:
            A[t, i, index[a]] = -w[k]
    scale = 2.0 / float(A.sum(axis=0).diagonal().max())
    eye = np.eye(c)
    if not markov:
        qe = np.asarray(q, np.float64)[ks]
        EA = np.einsum("e,eij->ij", qe, A)
        var = qe * (1.0 - qe)
        T1 = -(np.kron(EA, eye) + np.kron(eye, EA))
        T2 = np.kron(EA, EA) + np.einsum("e,eij,ekl->ikjl", var, A, A).reshape(c * c, c * c)
        return GroundedBlock(nodes, ks, np.eye(c * c), T1, T2, scale, False)
    # the modes of the d chains, edge t on in mode m iff bit d - 1 - t of m (the Kronecker
    # order of Pi); the stacked state (mode, vec X)
    pe, qe = np.asarray(p, np.float64)[ks], np.asarray(q, np.float64)[ks]
    Pi = np.ones((1, 1))
    for t in range(d):
        Pi = np.kron(Pi, np.array([[1.0 - qe[t], qe[t]], [pe[t], 1.0 - pe[t]]]))
    modes = np.arange(1 << d)
    bits = ((modes[:, None] >> (d - 1 - np.arange(d))[None, :]) & 1).astype(np.float64)
    Am = np.einsum("me,eij->mij", bits, A)  # (M, c, c)
    lin = np.stack([np.kron(a, eye) + np.kron(eye, a) for a in Am])
    quad = np.stack([np.kron(a, a) for a in Am])
    one = np.broadcast_to(np.eye(c * c), quad.shape)

    def assemble(blocks):  # (Pi' (x) I) diag(blocks): Q_m' <- sum_m Pi[m, m'] (block_m Q_m)
        return np.einsum("st,sab->tasb", Pi, blocks).reshape(state, state)

    return GroundedBlock(nodes, ks, assemble(one), -assemble(lin), assemble(quad), scale, True)


def split_blocks(n: int, edges, w, q, p, comps):
    """`(single nodes, GroundedBlocks)` of the downstream components `comps` (`p`: `None` for
    i.i.d. links); `None` where the whole operator is solved instead: some component has several
    nodes and the whole operator is small (`whole_is_small`: dense, exact and cheap), or a
    block exceeds `BLOCK_STATE_MAX`."""
    singles = np.array([int(c[0]) for c in comps if c.size == 1], np.int64)
    if len(singles) < len(comps) and whole_is_small(n, len(edges), p is not None):
        return None
    blocks = []
    for c in comps:
        if c.size > 1:
            b = grounded_block(n, edges, w, q, p, c)
            if b is None:
                return None
            blocks.append(b)
    return singles, tuple(blocks)


def grounded_split(n: int, edges, markov: bool):
    """`(root, single nodes, components of several nodes)` where a network is taken block by
    block although some component downstream has several nodes: the structure (every weight
    taken as nonzero) is not strongly connected, the whole operator is not small
    (`whole_is_small`), each such component's block fits `BLOCK_STATE_MAX` and (Markov) each
    single node has at most `MARKOV_NODE_MAX_IN` in-edges; else `None`. A function of the
    structure."""
    split = downstream_components(n, edges, np.ones(len(edges)))
    if split is None:
        return None
    root, comps = split
    multi = tuple(c for c in comps if c.size > 1)
    if not multi or whole_is_small(n, len(edges), markov):
        return None
    if any(block_state(edges, c, markov) > BLOCK_STATE_MAX for c in multi):
        return None
    singles = np.array([int(c[0]) for c in comps if c.size == 1], np.int64)
    if markov and singles.size and not markov_nodes_fit(n, edges, singles):
        return None
    return root, singles, multi


# ------------------------------------------------------------------------ block derivatives
# Each block's `rho(tau)` is differentiated in its parameters and `tau`; the threshold's
# derivative follows by implicit differentiation of `rho(tau*) = 1`: `d tau* = - d rho / (d rho /
# d tau)` (the Perron vectors' normalisation cancels).
def node_rho_gradient(w, q, tau: float) -> tuple[np.ndarray, np.ndarray, float]:
    """`(d rho / d a_e, d rho / d q_e, d rho / d tau)` over the in-edges of one downstream
    node's i.i.d. block `rho = 1 - 2 tau m + tau^2 s` (`node_block_values`), with
    `m = sum q a` and `s = sum q (1 - q) a^2 + m^2`."""
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    m = float(np.sum(q * w))
    s = float(np.sum(q * (1.0 - q) * w * w)) + m * m
    ds_dq = w * w * (1.0 - 2.0 * q) + 2.0 * m * w
    ds_dw = 2.0 * q * (1.0 - q) * w + 2.0 * m * q
    t2 = tau * tau
    return -2.0 * tau * q + t2 * ds_dw, -2.0 * tau * w + t2 * ds_dq, -2.0 * m + 2.0 * tau * s


def node_threshold_gradient(w, q) -> tuple[np.ndarray, np.ndarray]:
    """`(d tau / d a_e, d tau / d q_e)` over the in-edges of one downstream node whose i.i.d.
    block sets the threshold `tau = 2 m / s` (`node_thresholds`)."""
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    m = float(np.sum(q * w))
    s = float(np.sum(q * (1.0 - q) * w * w)) + m * m
    gw, gq, gt = node_rho_gradient(w, q, 2.0 * m / s)
    return -gw / gt, -gq / gt


def _perron_vector(M: np.ndarray) -> np.ndarray:
    """The nonnegative eigenvector of the largest real eigenvalue of a nonnegative matrix."""
    ev, vec = np.linalg.eig(M)
    k = int(np.argmax(np.where(np.abs(ev.imag) <= 1e-9 * np.abs(ev).max(), ev.real, -np.inf)))
    v = vec[:, k].real
    return v / v[np.argmax(np.abs(v))]


def markov_node_rho_gradient(w, p, q, tau: float):
    """`(d rho / d a_e, d rho / d q_e, d rho / d p_e, d rho / d tau)` over the in-edges of one
    downstream node's Markov block `M(tau) = diag((1 - tau S)^2) Pi'` (`markov_node_block`):
    `d rho = <u, dM v> / <u, v>` with the block's left and right Perron vectors `u`, `v` (the
    Perron root of a nonnegative matrix is simple where the modes' chain is irreducible)."""
    w = np.asarray(w, np.float64)
    S, Pi = markov_node_block(w, p, q)
    d = len(w)
    modes = np.arange(1 << d)
    f = 1.0 - tau * S
    M = (f * f)[:, None] * Pi.T
    v = _perron_vector(M)
    u = _perron_vector(M.T)
    uv = float(np.dot(u, v))
    # <u, diag(c) Pi' v> for a diagonal factor c, and <u, diag(f^2) dPi' v>
    Piv = Pi.T @ v
    g_tau = float(np.dot(u, -2.0 * S * f * Piv))
    factors = [np.array([[1.0 - qe, qe], [pe, 1.0 - pe]]) for pe, qe in zip(p, q, strict=True)]

    def with_factor(j, dP):  # dPi / d theta_j: edge j's factor replaced by its derivative
        out = np.ones((1, 1))
        for k, P in enumerate(factors):
            out = np.kron(out, dP if k == j else P)
        return out

    gw, gq, gp = (np.zeros(d) for _ in range(3))
    for j in range(d):
        bit = ((modes >> (d - 1 - j)) & 1).astype(np.float64)  # edge j on in mode a
        gw[j] = np.dot(u, -2.0 * tau * bit * f * Piv)
        gq[j] = np.dot(u, (f * f) * (with_factor(j, np.array([[-1.0, 1.0], [0.0, 0.0]])).T @ v))
        gp[j] = np.dot(u, (f * f) * (with_factor(j, np.array([[0.0, 0.0], [1.0, -1.0]])).T @ v))
    return gw / uv, gq / uv, gp / uv, g_tau / uv


def markov_node_threshold_gradient(w, p, q, tau: float):
    """`(d tau / d a_e, d tau / d q_e, d tau / d p_e)` over the in-edges of one downstream node
    whose Markov block sets the threshold `tau` (`rho(M(tau)) = 1`, `markov_node_rho_gradient`)."""
    gw, gq, gp, gt = markov_node_rho_gradient(w, p, q, tau)
    return -gw / gt, -gq / gt, -gp / gt


#: The step of the central differences of a block's matrix in one parameter: the matrix is a
#: polynomial of degree at most 2 in each edge's weight, q and p, so the difference is its
#: derivative up to rounding (a power of two: the shifted parameters are exact).
_BLOCK_STEP = 2.0**-10


def grounded_block_rho_gradient(n: int, edges, w, q, p, nodes, tau: float):
    """`(edges, d rho / d a_e, d rho / d q_e, d rho / d p_e, d rho / d tau)` over the edges
    into and inside the downstream component `nodes` (its block, `GroundedBlock`): `d rho =
    <u, dT v> / <u, v>` with the block's left and right Perron vectors at `tau` (`d p_e` zeros
    for i.i.d. links). `dT` in each parameter is the central difference of the block's matrix
    (exact for its degree-2 polynomial, to rounding; `_BLOCK_STEP`)."""
    markov = p is not None
    params = [np.asarray(w, np.float64), np.asarray(q, np.float64)]
    if markov:
        params.append(np.asarray(p, np.float64))

    def block(ps):
        return grounded_block(n, edges, ps[0], ps[1], ps[2] if markov else None, nodes)

    b = block(params)
    K = b.matrix(tau)
    v = _perron_vector(K)
    u = _perron_vector(K.T)
    uv = float(u @ v)
    g_tau = float(u @ ((b.T1 + 2.0 * tau * b.T2) @ v)) / uv
    out = np.zeros((3, b.edges.size))
    for r, base in enumerate(params):
        for t, k in enumerate(b.edges):
            up, down = base.copy(), base.copy()
            up[k] += _BLOCK_STEP
            down[k] -= _BLOCK_STEP
            hi = block([up if i == r else x for i, x in enumerate(params)]).matrix(tau)
            lo = block([down if i == r else x for i, x in enumerate(params)]).matrix(tau)
            dK = (hi - lo) / (2.0 * _BLOCK_STEP)
            out[r, t] = float(u @ (dK @ v)) / uv
    return b.edges, out[0], out[1], out[2], g_tau


def grounded_block_threshold_gradient(n: int, edges, w, q, p, nodes, tau: float):
    """`(edges, d tau / d a_e, d tau / d q_e, d tau / d p_e)` over the edges into and inside
    the downstream component `nodes` whose block sets the threshold `tau`
    (`grounded_block_rho_gradient`; `d p_e` zeros for i.i.d. links)."""
    ks, gw, gq, gp, gt = grounded_block_rho_gradient(n, edges, w, q, p, nodes, tau)
    return ks, -gw / gt, -gq / gt, -gp / gt
