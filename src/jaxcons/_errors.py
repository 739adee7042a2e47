"""Error types raised on bad user input.

Every check on user input raises a subclass of :class:`InputError` (itself a ``ValueError``) with a
message that names the argument and its allowed range. The command line prints such errors as one
line, without a traceback.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: the message names the argument and the allowed range."""


class GraphError(InputError):
    """An invalid graph: too few nodes, bad ids, self-loops, duplicates, bad weights or file."""


class ModelError(InputError):
    """Invalid parameters of a random network model or a sampling schedule."""


class SpanningTreeError(GraphError):
    """The graph violates assumption (A1): it has no directed spanning tree."""
