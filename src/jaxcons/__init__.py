"""jaxcons: Monte Carlo and analysis of sampled-data consensus over random networks.

Importing jaxcons changes no global JAX setting (x64, PRNG implementation, device count) and
imports no plotting library. Functions that need float64 say so and check it.
"""

from importlib.metadata import PackageNotFoundError as _PNF
from importlib.metadata import version as _version

# --- core: graphs, models, schedules, errors -------------------------------------------------
from ._errors import GraphError as GraphError
from ._errors import InputError as InputError
from ._errors import ModelError as ModelError
from ._errors import SpanningTreeError as SpanningTreeError
from ._graph import Graph as Graph
from ._graph import SpanningTreeInfo as SpanningTreeInfo
from ._graph import as_graph as as_graph
from ._graph import complete as complete
from ._graph import cycle as cycle
from ._graph import erdos_renyi as erdos_renyi
from ._graph import from_spec as from_spec
from ._graph import paper4 as paper4
from ._graph import path as path
from ._graph import star as star
from ._network import AbstractNetworkModel as AbstractNetworkModel
from ._network import IIDModel as IIDModel
from ._network import MarkovModel as MarkovModel
from ._schedule import Schedule as Schedule
from ._schedule import as_schedule as as_schedule

# --- simulation (issue 2) ----------------------------------------------------------------------
# (simulator exports go here)

# --- mean-square analysis (issue 3) ------------------------------------------------------------
# (spectral exports go here)

# --- almost-sure analysis (issue 4) ------------------------------------------------------------
# (almost-sure exports go here)

try:
    __version__ = _version("jaxcons")
except _PNF:  # pragma: no cover - running from a source tree without installation
    __version__ = "0+unknown"
