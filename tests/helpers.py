"""A zoo of small graphs and brute-force references shared by the tests."""

from __future__ import annotations

import itertools

import numpy as np

import jaxcons as jc


def zoo():
    """Small graphs with a directed spanning tree, by name."""
    return {
        "paper4": jc.paper4(),
        "cycle3": jc.cycle(3),
        "cycle4": jc.cycle(4),
        "cycle5": jc.cycle(5),
        "complete3": jc.complete(3),
        "complete4": jc.complete(4),
        "path4": jc.path(4),
        "star4": jc.star(4),
    }


def subgraphs(num_edges: int):
    """All 2^E on/off patterns as a (2^E, E) boolean array, in binary order."""
    return np.array(list(itertools.product([False, True], repeat=num_edges)), dtype=bool)


def edge_laplacians_np(graph: jc.Graph) -> np.ndarray:
    """(E, n, n) float64 single-edge Laplacians L_e = a_e e_i (e_i - e_j)'."""
    w = np.asarray(graph.weights, dtype=np.float64)
    out = np.zeros((graph.num_edges, graph.n, graph.n))
    for e, (j, i) in enumerate(graph.edges):
        out[e, i, i] = w[e]
        out[e, i, j] = -w[e]
    return out
