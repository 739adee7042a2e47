"""The tail diagnostic: the Pareto shape `k_hat` of the largest per-path contributions.

A Monte Carlo mean `(1/S) sum_i c_i` of non-negative contributions (plain: `c_i = ||d_i(k)||^2`;
guided: `c_i = L_i ||d_i(k)||^2`) has a trustworthy normal error bar only when the
contributions' upper tail is light enough. The tail of `c` is summarised by the shape `k` of a
generalized Pareto distribution (GPD) fitted to its largest values: `k < 1/2` means a finite
variance, `k >= 1` not even a finite mean, and in between the sample mean converges slowly and
its sample error bar is too small. Following Vehtari, Simpson, Gelman, Yao and Gabry, "Pareto
Smoothed Importance Sampling" (JMLR 25, 2024, Sections 3.2-3.3), the shape is fitted to the
`M = ceil(min(S / 5, 3 sqrt(S)))` largest of `S` values, as exceedances over the next largest
one, by the profile-likelihood estimator of Zhang and Stephens (Technometrics 51, 2009) with
the weakly informative prior of the PSIS reference implementation, and the estimate of the mean
is unreliable at this `S` when `k_hat > khat_limit(S) = min(1 - 1/log10(S), 0.7)`.

**Streaming.** The fit needs only the `M + 1` largest contributions of every step. The engine's
`"top"` columns give, for each block of `BLOCK` consecutive global paths, the maxima of its
`lanes` interleaved groups of `G = BLOCK / lanes` paths (`tail_group`): every single path's
value for runs of at most `TAIL_ENTRIES` paths, else the maxima of groups of `G` paths, so that
a run never carries more than about `TAIL_ENTRIES` values per step. A maximum of `G` values has
the same Pareto shape as the values themselves (max-stability), and the largest group maxima are
almost always the largest values (two of the `M` largest share a group with probability about
`M^2 / (2 S / G)`). The host keeps the `M + 1` largest entries seen so far (`TailTop`): a sorted
multiset, so the same whatever the order in which chunks, devices or processes deliver them,
and saved with the checkpoint.

Computing an exact per-tile top-`M` on the device (`jax.lax.top_k`, a sort) costs many times a
plain Monte Carlo step; the group maxima cost about as much as one more `"max"` column.
"""

from __future__ import annotations

import math

import numpy as np

from ._estimators.base import BLOCK

#: Most entries per step the tail columns carry over a run (about): runs of at most this many
#: paths give every path's value, larger ones the maxima of groups of paths.
TAIL_ENTRIES = 1 << 14
#: Fewest tail values a fit uses (`tail_size`); below, `k_hat` is NaN (not diagnosed).
MIN_TAIL = 5
#: The sample-size-independent cap of `khat_limit` (PSIS, Section 3.3).
KHAT_CAP = 0.7
#: The Zhang-Stephens grid of the profile likelihood: `GRID_BASE + floor(sqrt(M))` points (their
#: paper's size; the PSIS reference implementation takes 80 + floor(sqrt(M)), which costs four
#: times as much for the same estimate to within a small fraction of its standard error), and
#: the prior strength of its spread.
GRID_BASE = 20
GRID_PRIOR = 3.0
#: The weakly informative prior on `k` (Gaussian at 0.5) of the PSIS reference implementation,
#: worth this many observations: `k = (M k + WIP_N * 0.5) / (M + WIP_N)`.
WIP_N = 10.0
#: Values within `TIE_RTOL` times the largest of the threshold (the `(m + 1)`-th largest) are
#: part of the threshold's atom: copies of one contribution, equal up to a few units of the
#: state dtype's last place (float32's is `2^-24`). See `khat_of_top`.
TIE_RTOL = 2.0**-20


def tail_group(paths: int) -> int:
    """`G`: paths per group of the tail columns for a run of `paths` paths, a power of two in
    `[1, BLOCK]`: 1 up to `TAIL_ENTRIES` paths, then doubling so that `paths / G <=
    TAIL_ENTRIES` (at most `BLOCK`)."""
    if paths <= TAIL_ENTRIES:
        return 1
    return min(BLOCK, 1 << math.ceil(math.log2(paths / TAIL_ENTRIES)))


def tail_lanes(paths: int) -> int:
    """Entries per block of the tail columns, `BLOCK // tail_group(paths)`."""
    return BLOCK // tail_group(paths)


def tail_entries(paths: int) -> int:
    """The number of groups (tail entries per step) holding a real path: `ceil(paths / G)`."""
    g = tail_group(paths)
    return -(-paths // g)


def tail_size(n: int) -> int:
    """`M = ceil(min(n / 5, 3 sqrt(n)))`, the number of largest values the fit uses."""
    return int(math.ceil(min(0.2 * n, 3.0 * math.sqrt(n))))


def khat_limit(paths: int) -> float:
    """The largest `k_hat` at which a mean of `paths` contributions is reliable:
    `min(1 - 1/log10(paths), KHAT_CAP)` (PSIS, Sections 3.2-3.3); `-inf` for `paths <= 10`."""
    if paths <= 10:
        return -math.inf
    return min(1.0 - 1.0 / math.log10(paths), KHAT_CAP)


def gpd_fit(x: np.ndarray) -> tuple[float, float]:
    """Zhang-Stephens estimate `(k, sigma)` of a generalized Pareto distribution
    `F(x) = 1 - (1 + k x / sigma)^(-1/k)` (scipy's `genpareto(c=k, scale=sigma)`) from the
    exceedances `x >= 0` (shape `(n,)`), without the weakly informative prior (`gpd_khat` adds
    it). The profile log-likelihood is averaged over a grid of `theta = -k / sigma` with
    posterior weights (Zhang and Stephens, 2009)."""
    x = np.sort(np.asarray(x, np.float64))
    n = x.shape[0]
    if n < 2 or not x[-1] > 0:
        raise ValueError("gpd_fit needs at least 2 exceedances, the largest positive")
    scale = x[-1]
    x = x / scale  # the fit is scale-equivariant: no overflow whatever the magnitude
    m = GRID_BASE + int(math.floor(math.sqrt(n)))
    j = np.arange(1, m + 1, dtype=np.float64)
    xq = x[int(math.floor(n / 4.0 + 0.5)) - 1]
    if not xq > 0:  # most exceedances tied at 0: the quartile from the positive ones
        xq = x[x > 0][0]
    theta = 1.0 / x[-1] + (1.0 - np.sqrt(m / (j - 0.5))) / GRID_PRIOR / xq  # all < 1 / max
    k = np.mean(np.log1p(-theta[:, None] * x[None, :]), axis=1)  # (m,)
    with np.errstate(divide="ignore", invalid="ignore"):
        prof = n * (np.log(-theta / k) - k - 1.0)
    prof = np.where(np.isfinite(prof), prof, -np.inf)
    w = np.exp(prof - prof.max())
    w /= w.sum()
    th = float(np.sum(theta * w))
    kk = float(np.mean(np.log1p(-th * x)))
    sigma = -kk / th * scale if th != 0 else float(np.mean(x)) * scale
    return kk, sigma


def gpd_khat(x: np.ndarray) -> float:
    """The shape estimate with the weakly informative prior, `(n k + WIP_N / 2) / (n + WIP_N)`."""
    n = np.asarray(x).shape[0]
    k, _ = gpd_fit(x)
    return (n * k + 0.5 * WIP_N) / (n + WIP_N)


def khat_of_top(top: np.ndarray, m: int) -> float:
    """`k_hat` of one step from its largest values `top` (shape `(>= m + 1,)`, any order; `-inf`
    entries are missing values): the fit to the `m` largest as exceedances over the next one.

    **Atoms.** Where the contributions take few distinct values (a small graph's paths repeat,
    so copies of one contribution recur, equal up to rounding), the threshold may sit inside
    an atom: many exceedances at (nearly) zero, which a continuous fit reads as an extreme
    shape. The values within `TIE_RTOL * max` of the threshold are therefore taken as the
    atom, the threshold is moved to its top, and the fit uses the exceedances above it (fewer
    than `m`). An atom that leaves fewer than `MIN_TAIL` values above it is no tail (`-inf`).

    `-inf` when the `m + 1` values are all equal and positive (no tail: an atom at the
    maximum), `inf` when one of them is not finite (an overflowing contribution), NaN when
    `m < MIN_TAIL`, fewer than `m + 1` values are present, or fewer than `m + 1` are positive
    (the mean then rests on fewer non-zero contributions than the fit needs: a rare-event
    estimate, not diagnosable; all of them 0 included)."""
    v = np.sort(np.asarray(top, np.float64))[::-1]
    v = v[v > -np.inf]
    if m < MIN_TAIL or v.shape[0] < m + 1:
        return math.nan
    v = v[: m + 1]
    if not np.all(np.isfinite(v)):
        return math.inf
    if not v[m] > 0:  # fewer than m + 1 non-zero contributions: a rare-event estimate
        return math.nan
    above = v[:m] - v[m] > TIE_RTOL * v[0]
    if above.sum() < MIN_TAIL:
        return -math.inf
    u = v[m] if above.all() else v[:m][~above][0]  # the top of the threshold's atom
    return gpd_khat(v[:m][above] - u)


class TailTop:
    """The running `keep` largest tail entries of every step (float64, shape `(steps + 1,
    keep)`, each row sorted in decreasing order, `-inf` where fewer have been seen): a function
    of the multiset of entries merged, whatever their order or grouping."""

    def __init__(self, steps: int, keep: int):
        self.top = np.full((steps + 1, keep), -np.inf)

    @property
    def keep(self) -> int:
        return self.top.shape[1]

    def merge(self, values: np.ndarray) -> None:
        """Merge entries `values` (shape `(steps + 1, n)`)."""
        v = np.asarray(values, np.float64)
        if v.shape[1] == 0:
            return
        both = np.concatenate([self.top, v], axis=1)
        keep = self.keep
        if both.shape[1] > keep:
            both = np.partition(both, both.shape[1] - keep, axis=1)[:, -keep:]
        self.top = np.sort(both, axis=1)[:, ::-1].copy()

    def khat(self, m: int) -> np.ndarray:
        """`k_hat` of every step (`khat_of_top`, all steps' fits at once: `khat_rows`), shape
        `(steps + 1,)`."""
        return khat_rows(self.top, m)


def khat_rows(top: np.ndarray, m: int, batch: int = 64) -> np.ndarray:
    """`khat_of_top` of every row of `top` (shape `(rows, >= m + 1)`, each row sorted in
    decreasing order, `-inf` for missing values), the regular fits vectorised over the rows
    (`batch` at a time): the same estimator as `gpd_fit` / `gpd_khat`, to rounding."""
    top = np.asarray(top, np.float64)
    out = np.full(top.shape[0], math.nan)
    if m < MIN_TAIL or top.shape[1] < m + 1:
        return out
    v = top[:, : m + 1]
    present = np.all(v > -np.inf, axis=1)
    finite = np.all(np.isfinite(v), axis=1)
    out[present & ~finite] = math.inf
    ok = present & finite
    with np.errstate(invalid="ignore"):  # rows without values (-inf - -inf) are not `ok`
        flat = ok & ~(v[:, 0] - v[:, m] > 0) & (v[:, m] > 0)
    out[flat] = -math.inf
    ok &= ~flat & (v[:, m] > 0)  # else NaN: a rare-event estimate (khat_of_top)
    with np.errstate(invalid="ignore"):
        atom = ok & (v[:, m - 1] - v[:, m] <= TIE_RTOL * v[:, 0])
    for r in np.flatnonzero(atom):  # a threshold inside an atom: fewer exceedances, one by one
        out[r] = khat_of_top(v[r], m)
    ok &= ~atom
    rows = np.flatnonzero(ok)
    g = GRID_BASE + int(math.floor(math.sqrt(m)))
    j = np.arange(1, g + 1, dtype=np.float64)
    iq = int(math.floor(m / 4.0 + 0.5)) - 1
    for b0 in range(0, rows.size, batch):
        r = rows[b0 : b0 + batch]
        x = (v[r, :m] - v[r, m : m + 1])[:, ::-1]  # increasing exceedances
        x = x / x[:, -1:]
        xq = x[:, iq].copy()
        zero = ~(xq > 0)
        if zero.any():  # the quartile from the positive exceedances
            pos = np.where(x > 0, x, np.inf)
            xq[zero] = pos[zero].min(axis=1)
        theta = 1.0 / x[:, -1:] + (1.0 - np.sqrt(g / (j - 0.5)))[None, :] / GRID_PRIOR / xq[:, None]
        k = np.empty_like(theta)  # (rows, g), one grid point at a time (no (rows, g, m) array)
        for i in range(g):
            k[:, i] = np.mean(np.log1p(-theta[:, i : i + 1] * x), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            prof = m * (np.log(-theta / k) - k - 1.0)
        prof = np.where(np.isfinite(prof), prof, -np.inf)
        w = np.exp(prof - prof.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)
        th = np.sum(theta * w, axis=1)
        kk = np.mean(np.log1p(-th[:, None] * x), axis=1)
        out[r] = (m * kk + 0.5 * WIP_N) / (m + WIP_N)
    return out


def tail_plan(paths: int) -> tuple[int, int, int]:
    """`(lanes, m, keep)` of a run of `paths` paths: entries per block (`tail_lanes`), the
    fitted tail size `m = tail_size(tail_entries(paths))` and the entries kept per step
    (`m + 1`)."""
    m = tail_size(tail_entries(paths))
    return tail_lanes(paths), m, m + 1


def with_tail(est, paths: int):
    """`est` (an estimator with a static `tail` field) with the tail diagnostic of a run of
    `paths` paths (`tail_plan`); other estimators unchanged."""
    import dataclasses

    if not hasattr(est, "tail") or getattr(est, "output", "blocks") != "blocks":
        return est
    return dataclasses.replace(est, tail=tail_plan(paths))
