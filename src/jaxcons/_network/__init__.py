"""The random network models: i.i.d. edges (A2) and per-edge two-state Markov chains (A4)."""

from .base import AbstractNetworkModel as AbstractNetworkModel
from .iid import IIDModel as IIDModel
from .markov import MarkovModel as MarkovModel
