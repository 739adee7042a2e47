"""The guided estimator's per-path block columns and their host-side accumulator."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._selfcheck import effective_sample_size
from .._tail import TailTop

#: Block columns of the guided estimator (all float64; `L` the path's likelihood ratio).
GUIDED_COLUMNS = (
    ("n", "sum"),  # paths with a finite state
    ("X", "sum"),  # L X
    ("X_sq", "sum"),  # (L X)^2
    ("X2", "sum"),  # L X^2
    ("X2_sq", "sum"),  # (L X^2)^2
    ("d2", "sum"),  # L ||d||^2
    ("d2_sq", "sum"),  # (L ||d||^2)^2
    ("above", "sum"),  # L 1{not X <= eps} (non-finite paths included)
    ("above_sq", "sum"),  # (L 1{not X <= eps})^2
    ("max_X2", "max"),  # largest L X^2
    ("max_d2", "max"),  # largest L ||d||^2
)


def weighted_columns(v0, d2, logw, eps, valid=None) -> dict:
    """The guided block columns of one step (`GUIDED_COLUMNS`, and the `"top"` column
    `tail_d2`), each shape `(T,)` float64, from `(v0, d2) = step_values(x, valid)` (`X` or -1
    where a path is not used, `||d||^2`) and the log-likelihood ratios `logw`. Unused paths
    (padding, non-finite) contribute 0 to the moments.
    `frac_below_eps` is estimated as `1 - mean(L 1{not X <= eps})`: the proposal may never lead
    to an exact consensus state that the model reaches (such a state has no future value), so
    the indicator of `X <= eps` itself is not weighted unbiasedly, its complement is. A real
    path (`valid`; default: the used ones) whose state is not finite is not within `eps`: it
    counts in the complement with its weight.
    """
    used = v0 >= 0
    X = jnp.maximum(v0, 0).astype(jnp.float64)
    L = jnp.where(used, jnp.exp(logw), 0.0)
    lx, lx2, ld2 = L * X, L * X * X, L * d2
    real = used if valid is None else valid
    above = jnp.where(real & ~(used & (X <= eps)), jnp.exp(logw), 0.0)
    return {
        "n": used.astype(jnp.float64),
        "X": lx,
        "X_sq": lx * lx,
        "X2": lx2,
        "X2_sq": lx2 * lx2,
        "d2": ld2,
        "d2_sq": ld2 * ld2,
        "above": above,
        "above_sq": above * above,
        "max_X2": lx2,
        "max_d2": ld2,
        "tail_d2": ld2,
    }


class GuidedMoments:
    """Host-side accumulator of the guided block columns (float64 running sums, block order).

    Sums over blocks are added one block after the other in increasing block order, so the
    totals (and everything derived from them) are bitwise the same for any chunking.
    """

    names = tuple(name for name, _ in GUIDED_COLUMNS)

    def __init__(self, steps: int, tail_keep: int = 0):
        self.tot = {name: np.zeros(steps + 1) for name in self.names}
        self.paths_done = 0
        self.blocks_done = 0
        #: The largest `L ||d||^2` entries of every step (`jaxcons._tail.TailTop`), or None.
        self.tail = TailTop(steps, tail_keep) if tail_keep else None

    def merge(self, blocks: dict, valid) -> None:
        if "tail_d2" in blocks and self.tail is not None:
            self.tail.merge(blocks["tail_d2"])
        nb = None
        for name, op in GUIDED_COLUMNS:
            b = np.asarray(blocks[name], np.float64)  # (S, nb)
            nb = b.shape[1]
            t = self.tot[name]
            if op == "max":
                if nb:
                    t = np.maximum(t, b.max(axis=1))
            elif nb:  # left to right, one block after the other (np.cumsum is sequential)
                t = np.cumsum(np.concatenate([t[:, None], b], axis=1), axis=1)[:, -1]
            self.tot[name] = t
        self.paths_done += int(np.sum(valid))
        self.blocks_done += int(nb or 0)

    def arrays(self) -> dict:
        out = {f"g_{k}": v for k, v in self.tot.items()}
        out["counters"] = np.array([self.paths_done, self.blocks_done], dtype=np.int64)
        if self.tail is not None:
            out["tail_top"] = self.tail.top
        return out

    @classmethod
    def from_arrays(cls, d):
        steps = np.asarray(d["g_n"]).shape[0] - 1
        top = np.array(d["tail_top"], np.float64) if "tail_top" in d else None
        acc = cls(steps, 0 if top is None else top.shape[1])
        if top is not None:
            acc.tail.top = top
        acc.tot = {k: np.array(d[f"g_{k}"], np.float64) for k in cls.names}
        c = np.asarray(d["counters"])
        acc.paths_done, acc.blocks_done = int(c[0]), int(c[1])
        return acc

    def summary(self, paths: int) -> dict:
        """Means, standard errors, `frac_below_eps`, `ess` (derived from the mean and standard
        error of `L ||d||^2`: `jaxcons._selfcheck.effective_sample_size`), maxima (arrays
        `(steps+1,)`)."""
        t = self.tot
        n = t["n"]
        out = {}
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for q in ("X", "X2", "d2"):
                mean = np.where(n > 0, t[q] / n, np.nan)
                var = (t[q + "_sq"] - n * mean * mean) / (n - 1)
                se = np.sqrt(np.maximum(var, 0.0) / n)
                out["mean_" + q] = mean
                out["se_" + q] = np.where(n > 1, se, np.nan)
            # a probability: the complement's weighted mean, clipped to [0, 1], and its standard
            # error over all the paths (a non-finite path counts in the complement)
            above = t["above"] / paths
            var = (t["above_sq"] - paths * above * above) / max(paths - 1, 1)
            frac = np.clip(1.0 - above, 0.0, 1.0)
            se_frac = np.sqrt(np.maximum(var, 0.0) / paths)
            # no finite path: none is within eps (whatever the weights of the broken proposal)
            none = n == 0
            out["frac_below_eps"] = np.where(none, 0.0, frac)
            out["se_frac_below_eps"] = np.where(none, 0.0, se_frac)
        out["ess"] = effective_sample_size(n, out["mean_d2"], out["se_d2"])
        out["n_finite"] = n
        out["max_X2"], out["max_d2"] = t["max_X2"].copy(), t["max_d2"].copy()
        return out
