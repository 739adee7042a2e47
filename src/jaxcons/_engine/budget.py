"""What a run will need, said before it starts: program size, memory and a time projection.

The only limits on a Monte Carlo run are memory and time. The engine checks memory before any
work (`check_memory`: the host and device arrays a run holds at once against the memory this
machine has free; lack of memory is an error that says how much is needed, it never changes
what runs) and, for runs projected to be long, prints a one-line projection first
(`projection`). The written-out ("rows") program, which grows with the edge count, is refused
past `ROWS_MAX_EDGES` edges for models that have no array layout (`check_program_size`).
"""

from __future__ import annotations

import os
import sys

from .._errors import InputError
from .._limits import ROWS_MAX_EDGES as ROWS_MAX_EDGES

#: A deliberately low planning throughput, in path-(edge + node)-steps per second and device,
#: used only to decide whether a run deserves a projection line before it starts and to word
#: it; the progress bar then shows the real rate.
PLANNING_RATE = 1.0e8
#: Runs projected past this many seconds get the projection line (when progress is shown).
PROJECT_AFTER_S = 10.0


def check_program_size(model, what: str) -> None:
    """Refuse, before tracing, a model without array draws on a graph too large for the
    written-out program."""
    e = model.graph.num_edges
    if e > ROWS_MAX_EDGES and not model.has_array_draws:
        raise InputError(
            f"{what}: {type(model).__name__} has no array layout for its edge draws, and its "
            f"written-out program is limited to {ROWS_MAX_EDGES} edges (the graph has {e}); "
            "implement draw_initial_array / draw_next_array to simulate larger graphs"
        )


def available_bytes() -> int | None:
    """Memory this machine has free (`MemAvailable`), or `None` where it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gib(b: float) -> str:
    return f"{b / 2**30:.2f} GiB"


def run_bytes(model, *, tile: int, devices: int, chunk: int, steps: int, columns: int) -> int:
    """An upper estimate of the bytes a run holds at once: per device, a tile's per-step arrays
    (states in float64 at most, the step's words, the edge states and their temporaries); on the
    host, two chunks of block statistics (`columns x (steps + 1) x blocks` float64: the one
    being merged and the one in flight) and the accumulator and result (`(steps + 1)` rows of a
    few dozen float64 columns, and the step sizes)."""
    g = model.graph
    words = getattr(model, "words_per_step", g.num_edges)
    per_tile = tile * (g.n * 8 * 6 + words * 4 * 2 + (-(-g.num_edges // 32)) * 4 * 4)
    blocks = -(-chunk // 512)
    host = 2 * columns * (steps + 1) * blocks * 8 + 64 * (steps + 1) * 8 + 16 * steps
    return devices * per_tile + host


def check_memory(needed: int, what: str, available: int | None = None) -> None:
    """`InputError` when `needed` bytes exceed the memory this machine has free."""
    avail = available_bytes() if available is None else available
    if avail is not None and needed > avail:
        raise InputError(
            f"{what} needs about {_gib(needed)} of memory at once and this machine has "
            f"{_gib(avail)} free: use fewer steps, fewer paths per chunk (chunk_size), or a "
            "machine with more memory"
        )


def projection(
    model,
    *,
    paths: int,
    steps: int,
    devices: int,
    tile: int,
    layout: str,
    what: str,
    needed: int | None = None,
) -> tuple[str, float]:
    """`(line, seconds)`: the one-line projection of a run (its work; the program's layout,
    whose size grows with the edges only for `"rows"`; its tile; the memory it holds, `needed`
    bytes; a time at `PLANNING_RATE`), and that planned time."""
    g = model.graph
    work = float(paths) * steps * (g.num_edges + g.n)
    secs = work / (PLANNING_RATE * max(devices, 1))
    size = "a program of fixed size" if layout == "arrays" else "a written-out program"
    mem = f", about {_gib(needed)} of memory" if needed is not None else ""
    line = (
        f"{what}: {g.n} nodes, {g.num_edges} edges, {paths} paths x {steps} steps "
        f"({work:.3g} path-(edge+node)-steps); {layout} layout ({size}), {tile} paths per "
        f"tile, {devices} device(s){mem}; planned at up to ~{secs:.0f} s (the progress bar "
        "shows the real rate)"
    )
    return line, secs


def announce(line: str, secs: float) -> None:
    """Print `line` to stderr when the planned time passes `PROJECT_AFTER_S`."""
    if secs > PROJECT_AFTER_S:
        print(f"jaxcons: {line}", file=sys.stderr, flush=True)
