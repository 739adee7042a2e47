"""Every error type of the package, in one module.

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


class OutputError(InputError):
    """An output (file, folder, stream) cannot be written: the message names the option and path.

    Raised before any heavy work where the check can be made up front (missing or read-only
    folder, a directory given as a file, the same file named twice), and for OS errors while
    writing (disk full, I/O error, broken pipe).
    """


class CheckpointError(InputError):
    """A checkpoint file that cannot be used: unreadable, or made with different parameters."""


class DistributedError(InputError):
    """A misconfigured or failed distributed start-up."""


class Float64RequiredError(InputError):
    """A differentiable (JAX-traced) analysis entry point was called with float64 disabled."""


class ProblemTooLargeError(InputError):
    """The exact analysis would need more memory than allowed (`max_bytes`)."""


class SolverError(RuntimeError):
    """A numerical solver did not converge (eigen-solve, root find): the number is not trustworthy.

    Not a user error: the input was valid but the computation failed. The command line prints it
    as one line with exit status 1.
    """
