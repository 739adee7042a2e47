"""Size limits of graphs built from families and files, and the check that names them.

**The memory rule.** A graph's host memory is about `GRAPH_BYTES_PER_EDGE` bytes per edge: the
int32 edge array and the float64 weights (16 bytes), and the tuple form `Graph.edges` that many
analyses read (a 2-tuple of Python ints and its slot in the outer tuple: 56 + 2 x 28 + 8 = 120
bytes). `MAX_FAMILY_EDGES` keeps that under `MAX_GRAPH_BYTES` (1 GiB).
"""

from __future__ import annotations

from ._errors import GraphError

#: Host bytes per edge of a `Graph` (arrays and the `Graph.edges` tuple; see the module docstring).
GRAPH_BYTES_PER_EDGE = 136
#: Host memory allowed for one graph built from a family or a file.
MAX_GRAPH_BYTES = 2**30
#: The largest family or file graph, in edges: `MAX_GRAPH_BYTES // GRAPH_BYTES_PER_EDGE`.
MAX_FAMILY_EDGES = MAX_GRAPH_BYTES // GRAPH_BYTES_PER_EDGE

def check_edge_count(what: str, edges: float, argument: str, remedy: str = "") -> None:
    """`GraphError` naming `what` and `argument` when `edges` exceeds `MAX_FAMILY_EDGES`."""
    if edges > MAX_FAMILY_EDGES:
        raise GraphError(
            f"{what}: {argument} is {edges:,.0f} edges, above the limit of {MAX_FAMILY_EDGES:,} "
            f"edges (about {GRAPH_BYTES_PER_EDGE} bytes of host memory per edge, at most "
            f"{MAX_GRAPH_BYTES // 2**30} GiB per graph){remedy}"
        )
