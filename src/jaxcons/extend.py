"""The names for extending jaxcons: a network model of your own, its exact analysis, a tile
kernel. Everything here is public and kept stable like the rest of the API.

**A network model** is a concrete subclass of `AbstractNetworkModel` (an `eqx.Module`) with a
`graph` field and its parameters, implementing the law of the edge states: how many uniform
32-bit words a step consumes (`words_per_step`), the draws of the first and of the next edge
states from those words (`draw_initial`, `draw_next`, returning the states packed with
`pack_bits`; `on_thresholds` turns probabilities into the integer thresholds that make a
Bernoulli draw from one word), and the probabilities the analyses read (`drawn_probabilities`,
`stationary_on_prob`, `initial_on_prob`, `next_on_prob`, and for exact analysis the mode laws
`initial_mode_probs`, `mode_transition`). Parameters are passed through `as_param` (float64
when concrete, traced values untouched, so the model can be differentiated). Such a model is
simulated by `jaxcons.simulate` (plain Monte Carlo) without any other change; the
`tests/node_failure_model.py` file of the source tree is a complete example. Its thresholds
are then computed inside the compiled program from the traced parameters; the built-in models
also give them as host arrays (`draw_tables`, optional: the default `None` means "draw with
`draw_initial` / `draw_next`"), which keeps that arithmetic out of the program.

**Exact analysis and guidance** for a new model type are looked up by type:
`register_analysis_core(model_type, core)` gives the mean-square analysis its operator core,
`register_guided_tables(model_type, tables)` the guided estimator its exact tables.

**A tile kernel** computes a whole tile of plain Monte Carlo paths in another backend:
`register_tile_kernel(TileKernel(...))`; `simulate(kernel=name)` then runs it
(`kernel="auto"` takes it only where its `auto` field says so).
"""

from ._estimators.plain import TileKernel as TileKernel
from ._estimators.plain import register_tile_kernel as register_tile_kernel
from ._estimators.tables import register_guided_tables as register_guided_tables
from ._graph import Graph as Graph
from ._kernels import MASK_BITS as MASK_BITS
from ._kernels import on_thresholds as on_thresholds
from ._network.base import AbstractNetworkModel as AbstractNetworkModel
from ._network.base import as_param as as_param
from ._network.base import pack_bits as pack_bits
from ._spectral.operators import register_analysis_core as register_analysis_core

__all__ = [
    "AbstractNetworkModel",
    "Graph",
    "MASK_BITS",
    "TileKernel",
    "as_param",
    "on_thresholds",
    "pack_bits",
    "register_analysis_core",
    "register_guided_tables",
    "register_tile_kernel",
]
