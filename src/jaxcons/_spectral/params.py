"""Concrete float64 parameters of a network model, as the host-side operators read them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._errors import ModelError
from .._network import AbstractNetworkModel


@dataclass(frozen=True)
class HostParams:
    """Concrete float64 parameters of a model: what the host-side solvers need.

    `core` is the model's host-side core class (`IIDCore`, `MarkovCore`, ...), looked up by the
    model's type in `ANALYSIS_CORES` (`analysis_core`); past that lookup the analysis never asks
    for the model's type.
    """

    core: type
    n: int
    edges: tuple
    w: np.ndarray  # (E,) weights a_e
    q: np.ndarray  # (E,) on-probability (iid) / recovery probability (markov)
    p: np.ndarray | None  # (E,) failure probability (markov), None where the model has none

    @property
    def num_edges(self) -> int:
        return len(self.edges)

    @property
    def src(self) -> np.ndarray:
        return np.array([e[0] for e in self.edges], dtype=np.int64)

    @property
    def dst(self) -> np.ndarray:
        return np.array([e[1] for e in self.edges], dtype=np.int64)


def _analysis_model(model):
    if not isinstance(model, AbstractNetworkModel):
        raise ModelError(
            f"model must be a jaxcons IIDModel or MarkovModel, got {type(model).__name__}"
        )
    return model


def params_from_arrays(core, n, edges, w, q, p=None) -> HostParams:
    return HostParams(
        core,
        int(n),
        tuple(edges),
        np.asarray(w, np.float64).reshape(-1).copy(),
        np.asarray(q, np.float64).reshape(-1).copy(),
        None if p is None else np.asarray(p, np.float64).reshape(-1).copy(),
    )


def weight_rescaled(prm):
    """`(prm', e)`: the parameters with every weight divided by `2^e`, the power of two nearest
    below the largest weight (`e = 0`: unchanged). `T_tau` with weights `a` is `T_{tau 2^e}`
    with weights `a / 2^e`, so `rho` and the threshold map exactly (powers of two)."""
    w = prm.w
    top = float(np.max(w)) if w.size else 1.0
    if not (np.isfinite(top) and top > 0.0):
        return prm, 0
    e = int(np.floor(np.log2(top)))
    if e == 0:
        return prm, 0
    return dataclasses.replace(prm, w=np.ldexp(w, -e)), e


def centering(n: int) -> np.ndarray:
    """The `(n, n)` projector `J = I - 11'/n`."""
    return np.eye(n) - np.full((n, n), 1.0 / n)


def disagreement(x) -> np.ndarray:
    """`d = J x = x - mean(x) 1` of a state `(n,)`, float64, exactly 0 where all entries are
    equal: the rounded mean of equal entries need not be their value (three entries 0.1 have
    a float64 mean of 0.1 + 2^-56), which would give a consensus state a disagreement of the
    order of epsilon times the state instead of 0."""
    x = np.asarray(x, np.float64)
    if x.size == 0 or np.ptp(x) == 0:
        return np.zeros_like(x)
    return x - x.mean()


def _project(x: np.ndarray, inplace: bool = False) -> np.ndarray:
    """`J X J` on the last two axes (a new array unless `inplace`)."""
    if not inplace:
        x = x.copy()
    x -= x.mean(axis=-1, keepdims=True)
    x -= x.mean(axis=-2, keepdims=True)
    return x
