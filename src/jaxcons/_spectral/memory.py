"""Size checks of the host-side solves: the bytes a solve needs against a limit, before any work.

The default limit is a fraction of the free memory; it can refuse a problem, never change which
method runs (every method choice is a function of the arguments).
"""

from __future__ import annotations

import os

from .errors import ProblemTooLargeError


def available_bytes() -> int:
    """Free physical memory (MemAvailable), or 4 GiB when it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - non-Linux
        pass
    try:  # pragma: no cover
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 4 << 30


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def markov_state_numbers(num_edges: int, n: int) -> int:
    """`2^|E| N^2`: the size of the Markov mode-conditioned second moment."""
    return (1 << num_edges) * n * n


def _limit(max_bytes: int | None) -> tuple[int, str]:
    """The byte limit of a size check and how to name it in a message. The default (80% of the
    free memory) can only refuse a problem, never change which method runs."""
    if max_bytes is None:
        return int(0.8 * available_bytes()), "80% of this machine's free memory"
    return int(max_bytes), f"max_bytes={int(max_bytes)}"


def check_markov_memory(num_edges: int, n: int, copies: int, max_bytes: int | None, what: str):
    """Raise `ProblemTooLargeError` (before any work) if `copies` Markov states do not fit.

    The rule: a solve holds `copies` float64 states of `2^|E| N^2` numbers, so it needs
    `8 * copies * 2^|E| * N^2` bytes; each further edge doubles it.
    """
    numbers = markov_state_numbers(num_edges, n)
    need = 8 * numbers * copies
    limit, name = _limit(max_bytes)
    if need > limit:
        raise ProblemTooLargeError(
            f"{what}: the Markov state has 2^|E| N^2 = 2^{num_edges} * {n}^2 = {numbers:.4g} "
            f"numbers ({_gib(8 * numbers)} in float64) and the solve holds {copies} of them: "
            f"it needs 8 * {copies} * 2^{num_edges} * {n}^2 bytes = {_gib(need)}, more than the "
            f"{_gib(limit)} allowed ({name}). Each edge doubles the need: use a graph with "
            "fewer edges, or raise max_bytes on a machine with that much memory."
        )
    return need


def check_iid_memory(n: int, num_edges: int, copies: int, max_bytes: int | None, what: str):
    """Raise `ProblemTooLargeError` (before any work) if `copies` `N x N` states do not fit.

    The rule: a solve holds `copies` float64 `N x N` matrices, `8 * copies * N^2` bytes (the
    threshold's Schur factorisation and each Lyapunov solve also cost `O(N^3)` operations).
    """
    numbers = n * n
    need = 8 * numbers * copies
    limit, name = _limit(max_bytes)
    if need > limit:
        raise ProblemTooLargeError(
            f"{what}: the i.i.d. second-moment state is an N x N matrix, N^2 = {n}^2 = "
            f"{numbers:.4g} numbers ({_gib(8 * numbers)} in float64), and the solve holds "
            f"{copies} of them: it needs 8 * {copies} * {n}^2 bytes = {_gib(need)}, more than "
            f"the {_gib(limit)} allowed ({name}). The need grows as N^2 (the work as N^3): use "
            "a graph with fewer nodes, or raise max_bytes on a machine with that much memory."
        )
    return need
