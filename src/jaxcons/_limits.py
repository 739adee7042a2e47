"""Every size limit of the package, in one module: the limits that refuse an input (with an
error that names the argument and the limit), and the graph-size check.

Tuning constants that only choose how a computation runs (tile sizes, unrolling thresholds)
stay beside the code they tune; they never refuse anything.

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
#: Largest node count of a graph (node ids are int32).
GRAPH_MAX_NODES = 2**31 - 1

# ------------------------------------------------------------------------------ runs
#: Largest number of paths of a simulation or Lyapunov run (global path indices are uint32
#: with room for padding).
PATHS_MAX = 2**31
#: Most trajectories `simulate(keep_paths=)` may keep.
KEEP_MAX = 1024
#: Default largest chunk of `simulate` (paths per device call, all devices together).
SIMULATE_CHUNK_MAX = 1 << 20
#: Default largest chunk of the Lyapunov estimator (paths per device call).
LYAPUNOV_CHUNK_MAX = 1 << 16
#: Largest edge count for the written-out program, for models without array draws (its size
#: and compile time grow with the edges). Models with array draws (`IIDModel`, `MarkovModel`)
#: take the array layout past `jaxcons._kernels.UNROLL_MAX_EDGES` edges and have no such limit.
ROWS_MAX_EDGES = 1024

# ------------------------------------------------------------------- enumerations
#: Largest number of edges for which a model's `modes()` and mode laws are enumerated.
MODES_MAX_EDGES = 20
#: The largest number of random edges whose 2^E subgraphs `tau_sharp` enumerates.
MAX_ENUMERATED_EDGES = 20


def check_edge_count(what: str, edges: float, argument: str, remedy: str = "") -> None:
    """`GraphError` naming `what` and `argument` when `edges` exceeds `MAX_FAMILY_EDGES`."""
    if edges > MAX_FAMILY_EDGES:
        raise GraphError(
            f"{what}: {argument} is {edges:,.0f} edges, above the limit of {MAX_FAMILY_EDGES:,} "
            f"edges (about {GRAPH_BYTES_PER_EDGE} bytes of host memory per edge, at most "
            f"{MAX_GRAPH_BYTES // 2**30} GiB per graph){remedy}"
        )
