"""jaxcons: Monte Carlo and analysis of sampled-data consensus over random networks.

Importing jaxcons changes no global JAX setting (x64, PRNG implementation, device count) and
imports no plotting library. Functions that need float64 say so and check it.

The public names, by topic: graphs and models (`Graph`, the families `paper4`, `cycle`, ...,
`IIDModel`, `MarkovModel`, `Schedule`); Monte Carlo (`simulate`, `native_status`); mean-square
analysis (`spectral_radius`, `tau_dagger`, `tau_dagger_value`, `exact_second_moments`,
`design_*`); almost-sure analysis (`almost_sure_bounds`, `lyapunov_exponent`, `tau_as`,
`classify`); the paper's reproduction (`reproduce`); multi-process runs (`initialize_distributed`).

Deprecated names (`as_bounds`, `as_verdict`, `AsBounds`: "as" read as "almost sure" beside
`as_graph` / `as_schedule`, which coerce) still resolve, with a `DeprecationWarning`, for one
release.
"""

from ._environment import check_environment_at_import as _check_environment

_check_environment()  # before JAX is imported: a bad JAX_* variable is one clear error

from ._almost_sure import REGIMES as REGIMES
from ._almost_sure import AlmostSureBounds as AlmostSureBounds
from ._almost_sure import Bound as Bound
from ._almost_sure import Classification as Classification
from ._almost_sure import LyapunovResult as LyapunovResult
from ._almost_sure import LyapunovScan as LyapunovScan
from ._almost_sure import TauAsResult as TauAsResult
from ._almost_sure import Verdict as Verdict
from ._almost_sure import almost_sure_bounds as almost_sure_bounds
from ._almost_sure import almost_sure_verdict as almost_sure_verdict
from ._almost_sure import classify as classify
from ._almost_sure import lyapunov_exponent as lyapunov_exponent
from ._almost_sure import lyapunov_scan as lyapunov_scan
from ._almost_sure import m_function as m_function
from ._almost_sure import q_star as q_star
from ._almost_sure import tau_as as tau_as
from ._almost_sure import tau_flat as tau_flat
from ._almost_sure import tau_indegree as tau_indegree
from ._almost_sure import tau_lemma1 as tau_lemma1
from ._almost_sure import tau_natural as tau_natural
from ._almost_sure import tau_sharp as tau_sharp
from ._almost_sure import tau_sharp_subgraphs as tau_sharp_subgraphs
from ._almost_sure import tilde_tau_natural as tilde_tau_natural
from ._design import DesignResult as DesignResult
from ._design import design_reliabilities as design_reliabilities
from ._design import design_weights as design_weights
from ._distributed import DistributedConfig as DistributedConfig
from ._distributed import initialize_distributed as initialize_distributed
from ._errors import CheckpointError as CheckpointError
from ._errors import DistributedError as DistributedError
from ._errors import Float64RequiredError as Float64RequiredError
from ._errors import GraphError as GraphError
from ._errors import InputError as InputError
from ._errors import ModelError as ModelError
from ._errors import OutputError as OutputError
from ._errors import ProblemTooLargeError as ProblemTooLargeError
from ._errors import SolverError as SolverError
from ._errors import SpanningTreeError as SpanningTreeError
from ._graph import Graph as Graph
from ._graph import SpanningTreeInfo as SpanningTreeInfo
from ._graph_families import as_graph as as_graph
from ._graph_families import complete as complete
from ._graph_families import cycle as cycle
from ._graph_families import erdos_renyi as erdos_renyi
from ._graph_families import from_spec as from_spec
from ._graph_families import paper4 as paper4
from ._graph_families import path as path
from ._graph_families import random_geometric as random_geometric
from ._graph_families import star as star
from ._native import native_status as native_status
from ._network import AbstractNetworkModel as AbstractNetworkModel
from ._network import IIDModel as IIDModel
from ._network import MarkovModel as MarkovModel
from ._schedule import Schedule as Schedule
from ._schedule import as_schedule as as_schedule
from ._simulate import simulate as simulate
from ._simulation_result import SimulationResult as SimulationResult
from ._spectral import SecondMomentOperator as SecondMomentOperator
from ._spectral import SecondMoments as SecondMoments
from ._spectral import SpectralRadius as SpectralRadius
from ._spectral import ThresholdGradient as ThresholdGradient
from ._spectral import ThresholdResult as ThresholdResult
from ._spectral import exact_columns as exact_columns
from ._spectral import exact_second_moments as exact_second_moments
from ._spectral import second_moment_operator as second_moment_operator
from ._spectral import spectral_radius as spectral_radius
from ._spectral import spectral_radius_value as spectral_radius_value
from ._spectral import tau_dagger as tau_dagger
from ._spectral import tau_dagger_value as tau_dagger_value
from ._spectral import threshold as _spectral_threshold
from ._spectral import threshold_gradient as threshold_gradient

#: Names served by the `jaxcons.reproduce` subpackage, imported on first use (module `__getattr__`,
#: PEP 562) so that `import jaxcons` does not load the reproduction or its plotting code.
_LAZY_REPRODUCE = (
    "REPRODUCTION_SIZES",
    "Reproduction",
    "ReproductionSize",
    "reproduce",
    "reproduction_size",
)


#: Old public names -> their new names (kept for one release, with a `DeprecationWarning`).
_DEPRECATED = {
    "as_bounds": "almost_sure_bounds",
    "as_verdict": "almost_sure_verdict",
    "AsBounds": "AlmostSureBounds",
    # one threshold function for both models: tau_dagger gives tilde_tau_dagger of a MarkovModel
    "tilde_tau_dagger": "tau_dagger",
}
#: Deprecated names whose object is not the new name's (the old function keeps its checks).
_DEPRECATED_OBJECTS = {"tilde_tau_dagger": _spectral_threshold.tilde_tau_dagger}


def __getattr__(name: str):
    if name in _DEPRECATED:
        import warnings

        new = _DEPRECATED[name]
        warnings.warn(
            f"jaxcons.{name} is deprecated; use jaxcons.{new}", DeprecationWarning, stacklevel=2
        )
        return _DEPRECATED_OBJECTS.get(name, globals()[new])
    if name in _LAZY_REPRODUCE:
        import importlib

        mod = importlib.import_module(".reproduce", __name__)  # callable: jc.reproduce(out, size)
        return mod if name == "reproduce" else getattr(mod, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_REPRODUCE))


from ._version import __version__ as __version__
