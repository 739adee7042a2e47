"""The plain estimator's statistics: its block columns and the streaming accumulator.

The simulation result is in `jaxcons._simulation_result`, the checkpoint format in
`jaxcons._checkpoint`.

**How the statistics are accumulated (and why they are bitwise reproducible).** Paths are grouped
in fixed blocks of `BLOCK` consecutive global path indices. On the device, each block's named
columns (`PLAIN_COLUMNS`: counts, sums of `X`, `X^2`, `X^4`, `||d||^2`, `||d||^4`, maxima, over
its finite paths) are computed in float64 by explicit pairwise trees (`jaxcons._engine.reduce`,
run inside a scoped `jax.enable_x64(True)`, so the user's global x64 setting is never changed).
On the host, blocks are merged in increasing block index with Chan, Golub and LeVeque's
update written as sequential running sums, in float64 NumPy (`StreamingMoments.merge`). Neither
step depends on the chunk size, the tile size or the number of devices, so the result is the same
bit for bit however the paths are batched, and an
interrupted run resumed from its checkpoint equals the uninterrupted one.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ._estimators.base import BLOCK, AbstractAccumulator
from ._tail import TailTop

__all__ = ["BLOCK", "PLAIN_COLUMNS"]

#: The per-block columns of the plain estimator, `(name, reduction)`: paths with finite state
#: (and squares), paths with `X <= eps`, the sums over the finite paths of `X, X^2, X^4,
#: ||d||^2, ||d||^4`, and the largest finite `X^2` and `||d||^2`.
PLAIN_COLUMNS = (
    ("n_finite", "sum"),
    ("n_below", "sum"),
    ("sum_X", "sum"),
    ("sum_X2", "sum"),
    ("sum_X4", "sum"),
    ("sum_d2", "sum"),
    ("sum_d4", "sum"),
    ("max_X2", "max"),
    ("max_d2", "max"),
)
#: The device computes `n_finite` and `n_below` as one column, `counts = n_finite + COUNT_SCALE *
#: n_below` (per path `1 + COUNT_SCALE * [X <= eps]` where used, else 0): integers below
#: `2^53` for blocks of fewer than `2^20` paths, so every tree sum is exact and `split_counts`
#: recovers both.
COUNT_SCALE = 2**20


def split_counts(counts) -> tuple[np.ndarray, np.ndarray]:
    """`(n_finite, n_below)` from the combined `counts` column (float64, exact integers)."""
    c = np.asarray(counts, np.float64)
    below = np.floor(c / COUNT_SCALE)
    return c - COUNT_SCALE * below, below


#: `frac_below_eps` counts `X(k) <= eps_effective` with `eps_effective = max(eps, EPS_ULPS *
#: eps(dtype) * scale)` (`effective_eps`): a state of magnitude `scale` carries rounding errors of
#: a few units of its last place, which differ between the native kernel and the XLA program
#: (multiply-add contraction) and between float32 and float64; a threshold this many units
#: above them leaves only the paths within a relative `~ 1 / EPS_ULPS` of it to be moved.
EPS_ULPS = 1024.0
#: The `scale` of random initial states in `effective_eps`: `x_init="normal"` (N(0, 1) entries:
#: beyond 8 with probability below 1e-15) and `"uniform"` (U(0, 1)).
EPS_SCALE = {"normal": 8.0, "uniform": 1.0}


def effective_eps(eps: float, dtype, x_init: str, x0) -> float:
    """The threshold `frac_below_eps` uses: `max(eps, EPS_ULPS * eps(dtype) * scale)`, with
    `scale = max |x0|` for a fixed initial state (the states of a consensus run stay within it
    while they converge) and `EPS_SCALE[x_init]` for random ones; never below the state dtype's
    resolution at the states' magnitude, so that the kernel, the dtype and the device count
    cannot move the answer beyond its standard error."""
    if x_init == "fixed":
        scale = float(np.max(np.abs(np.asarray(x0, np.float64)))) if np.size(x0) else 0.0
    else:
        scale = EPS_SCALE[x_init]
    floor = EPS_ULPS * float(np.finfo(np.dtype(dtype)).eps) * scale
    return float(max(float(eps), floor))


#: For each reported quantity (`X`, `X^2`, `||d||^2`): the columns of its sum and sum of squares.
_MOMENT_COLUMNS = (("sum_X", "sum_X2"), ("sum_X2", "sum_X4"), ("sum_d2", "sum_d4"))

_QUANTITIES = ("X", "X2", "d2")


@dataclasses.dataclass
class StreamingMoments(AbstractAccumulator):
    """Running per-step statistics over the blocks merged so far (float64, shape `(steps+1,)`).

    `n`: finite paths; `n_below`: paths with `X <= eps`; `total`: running sums of `X`, `X^2`,
    `||d||^2` over the finite paths (shape `(steps+1, 3)`), `m2`: their sums of squared
    deviations; `mean = total / n`; `max_X2`, `max_d2`: the largest finite values;
    `paths_done`: valid paths merged; `blocks_done`: blocks merged.
    """

    n: np.ndarray
    n_below: np.ndarray
    total: np.ndarray  # (steps+1, 3)
    m2: np.ndarray  # (steps+1, 3)
    max_X2: np.ndarray
    max_d2: np.ndarray
    paths_done: int = 0
    blocks_done: int = 0
    #: The largest `||d||^2` entries of every step (`jaxcons._tail.TailTop`), or None.
    tail: Any = None

    @classmethod
    def zeros(cls, steps: int, tail_keep: int = 0) -> StreamingMoments:
        """Empty statistics of `steps + 1` steps; `tail_keep > 0`: with a `TailTop` keeping that
        many of the largest `tail_d2` entries per step."""

        z = np.zeros(steps + 1)
        return cls(
            z.copy(),
            z.copy(),
            np.zeros((steps + 1, 3)),
            np.zeros((steps + 1, 3)),
            z.copy(),
            z.copy(),
            tail=TailTop(steps, tail_keep) if tail_keep else None,
        )

    @property
    def mean(self) -> np.ndarray:
        """Shape `(steps+1, 3)`: the means of `X`, `X^2`, `||d||^2` (0 where `n = 0`)."""
        n = self.n[:, None]
        return np.divide(self.total, n, out=np.zeros_like(self.total), where=n > 0)

    def merge(self, blocks: dict[str, np.ndarray], valid_paths: np.ndarray) -> None:
        """Merge per-block statistics (`PLAIN_COLUMNS`, each shape `(steps+1, nb)`; or with
        `counts` in place of `n_finite` and `n_below`, see `COUNT_SCALE`) in block order.

        `valid_paths` (shape `(nb,)`) are the numbers of real (non-padding) paths per block.
        Block `b` (count `n_b`, mean `m_b`, sum of squared deviations `M_b`) joins the `N`
        paths before it (mean `mu = total / N`) by the pairwise update of Chan, Golub and
        LeVeque: `total += n_b m_b`, `m2 += M_b + (m_b - mu)^2 N n_b / (N + n_b)`. Every
        running quantity is a sequential sum over the blocks in increasing order
        (`np.cumsum`, which accumulates left to right), vectorised over the chunk: the result
        is bitwise the same however the blocks are split into chunks.
        """
        col = {k: np.asarray(v, dtype=np.float64) for k, v in blocks.items()}
        top = col.pop("tail_d2", None)
        if top is not None and self.tail is not None:
            self.tail.merge(top)
        if "counts" in col:  # the device's combined count column
            col["n_finite"], col["n_below"] = split_counts(col.pop("counts"))
        n_b = col["n_finite"]  # (S, nb)
        nblk = n_b.shape[1]
        if nblk == 0:
            return
        # a diverging run's sums overflow to inf (its statistics say so): no NumPy warnings
        with np.errstate(over="ignore", invalid="ignore"):
            self._merge_moments(col, n_b)
        self.n_below = self.n_below + col["n_below"].sum(axis=1)  # exact integer counts
        self.max_X2 = np.maximum(self.max_X2, col["max_X2"].max(axis=1))
        self.max_d2 = np.maximum(self.max_d2, col["max_d2"].max(axis=1))
        self.paths_done += int(np.sum(valid_paths))
        self.blocks_done += nblk

    def _merge_moments(self, col, n_b) -> None:
        n_after = self.n[:, None] + np.cumsum(n_b, axis=1)  # exact: integer counts
        n_before = n_after - n_b
        wgt = np.divide(n_before * n_b, n_after, out=np.zeros_like(n_after), where=n_after > 0)
        safe_before = np.where(n_before > 0, n_before, np.inf)  # mean 0 before any path
        safe_b = np.maximum(n_b, 1.0)
        total, m2 = self.total.copy(), self.m2.copy()
        for q, (a, b) in enumerate(_MOMENT_COLUMNS):
            s1, s2 = col[a], col[b]
            mb = s1 / safe_b
            m2b = np.maximum(s2 - s1 * mb, 0.0)
            # running sums before each block: sequential, starting from the stored total
            tot = np.cumsum(np.concatenate([self.total[:, q, None], s1], axis=1), axis=1)
            delta = mb - tot[:, :-1] / safe_before
            terms = np.concatenate([self.m2[:, q, None], m2b + delta * delta * wgt], axis=1)
            m2[:, q] = np.cumsum(terms, axis=1)[:, -1]
            total[:, q] = tot[:, -1]
        self.total, self.m2 = total, m2
        self.n = n_after[:, -1].copy()

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "n": self.n,
            "n_below": self.n_below,
            "total": self.total,
            "m2": self.m2,
            "max_X2": self.max_X2,
            "max_d2": self.max_d2,
            "counters": np.array([self.paths_done, self.blocks_done], dtype=np.int64),
            **({"tail_top": self.tail.top} if self.tail is not None else {}),
        }

    @classmethod
    def from_arrays(cls, d) -> StreamingMoments:

        c = np.asarray(d["counters"])
        tail = None
        if "tail_top" in d:
            top = np.array(d["tail_top"], np.float64)
            tail = TailTop(top.shape[0] - 1, top.shape[1])
            tail.top = top
        return cls(
            np.array(d["n"]),
            np.array(d["n_below"]),
            np.array(d["total"]),
            np.array(d["m2"]),
            np.array(d["max_X2"]),
            np.array(d["max_d2"]),
            int(c[0]),
            int(c[1]),
            tail,
        )
