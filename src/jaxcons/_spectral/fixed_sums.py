"""Reductions and combinations of host states whose last bits do not depend on the machine,
run on a small thread pool.

BLAS `ddot` (NumPy's `vdot`, `dot` of two vectors, `linalg.norm`) and its matrix-vector
product over many rows split their sums between BLAS threads, so the rounding of the result,
and of everything computed from it, changes with the thread count. Here every sum runs over
fixed chunks of `CHUNK` entries (NumPy's own summation, `einsum`) and the chunks' partial sums
are added in chunk order: the same bits whatever the number of threads. The chunks are shared
among `POOL_THREADS` threads (NumPy releases the GIL in these loops).
"""

from __future__ import annotations

import os

import numpy as np

#: entries per chunk (a chunk of a few rows of the Krylov basis stays in a core's cache)
CHUNK = 1 << 16
#: threads of the pool (the sparse products of `iid_forward` run on it too); the results do
#: not depend on the count
POOL_THREADS = max(1, min(4, os.cpu_count() or 1))
#: below this many entries the work runs in the calling thread
_PARALLEL_MIN = 1 << 20
_POOL: list = []


def pool():
    """The shared thread pool (created on first use)."""
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor

        _POOL.append(ThreadPoolExecutor(POOL_THREADS, thread_name_prefix="jaxcons-host"))
    return _POOL[0]


def run_chunks(fn, size: int, chunk: int | None = None) -> list:
    """`[fn(a, b) for (a, b) in chunks of [0, size)]` (`chunk` entries each, default
    `CHUNK`), in chunk order, the chunks spread over the pool's threads in contiguous groups
    (in the calling thread when `size` is small)."""
    chunk = CHUNK if chunk is None else int(chunk)
    starts = list(range(0, size, chunk))
    spans = [(a, min(size, a + chunk)) for a in starts]
    if size < _PARALLEL_MIN or POOL_THREADS == 1 or len(spans) < 2:
        return [fn(a, b) for a, b in spans]
    k = min(POOL_THREADS, len(spans))
    cuts = np.linspace(0, len(spans), k + 1).astype(int)
    groups = [spans[c0:c1] for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True)]
    out = pool().map(lambda g: [fn(a, b) for a, b in g], groups)
    return [r for g in out for r in g]


def projections(V: np.ndarray, w: np.ndarray) -> np.ndarray:
    """`V @ w` (`V`: `(k, size)`, `w`: `(size,)`) in a fixed summation order."""
    parts = run_chunks(lambda a, b: np.einsum("ij,j->i", V[:, a:b], w[a:b]), w.shape[0])
    h = parts[0].copy()
    for p in parts[1:]:
        h += p
    return h


def subtract_combination(w: np.ndarray, h: np.ndarray, V: np.ndarray) -> np.ndarray:
    """`w -= h @ V` in place (`V`: `(k, size)`), chunk by chunk (each entry's sum runs over
    the `k` rows only)."""

    def one(a, b):
        w[a:b] -= np.einsum("i,ij->j", h, V[:, a:b])

    run_chunks(one, w.shape[0])
    return w


def combination_into(h: np.ndarray, V: np.ndarray, out: np.ndarray) -> np.ndarray:
    """`out = h @ V` (`V`: `(k, size)`), chunk by chunk."""

    def one(a, b):
        np.einsum("i,ij->j", h, V[:, a:b], out=out[a:b])

    run_chunks(one, out.shape[0])
    return out


def fdot(a: np.ndarray, b: np.ndarray) -> float:
    """`<a, b>` (Frobenius: arrays of one size, any shape) in a fixed summation order."""
    x, y = np.ravel(a), np.ravel(b)
    return float(sum(run_chunks(lambda i, j: float(np.einsum("i,i->", x[i:j], y[i:j])), x.size)))


def fnorm(a: np.ndarray) -> float:
    """`|a|` (Frobenius), summed as in `fdot`."""
    return float(np.sqrt(fdot(a, a)))
