"""Streaming statistics, the simulation result, and the checkpoint format.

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
import io
import json
import math
import os
from typing import Any

import numpy as np

from ._errors import CheckpointError as CheckpointError
from ._estimators.base import BLOCK, AbstractAccumulator
from ._io import atomic_write_bytes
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
#: Version of the checkpoint layout.
CHECKPOINT_FORMAT = 3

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


# ------------------------------------------------------------------------------ checkpoints
def save_checkpoint(
    path: str | os.PathLike,
    fingerprint: dict,
    acc: StreamingMoments,
    trajectories: np.ndarray | None,
) -> None:
    """Write the run's state atomically (`np.savez` to memory, temp file, `os.replace`)."""
    buf = io.BytesIO()
    extra = {} if trajectories is None else {"trajectories": trajectories}
    np.savez(
        buf,
        format=np.array(CHECKPOINT_FORMAT),
        fingerprint=np.array(json.dumps(fingerprint, sort_keys=True)),
        **acc.arrays(),
        **extra,
    )
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, fingerprint: dict, from_arrays=None):
    """Read a checkpoint: `(accumulator, trajectories or None)`, or `None` if `path` does not
    exist. `from_arrays` rebuilds the accumulator (default `StreamingMoments.from_arrays`).

    **Raises:** `CheckpointError` if the file is unreadable or was made with other parameters
    (the message names the differing ones).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as d:
            data = {k: d[k] for k in d.files}
        fmt = int(data["format"])
        stored = json.loads(str(data["fingerprint"]))
    except Exception as exc:  # noqa: BLE001 - any failure to parse means an unusable file
        raise CheckpointError(
            f"checkpoint {path!r} is not a readable jaxcons checkpoint ({exc})"
        ) from None
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path!r} has format {fmt}, expected {CHECKPOINT_FORMAT}")
    want = json.loads(json.dumps(fingerprint, sort_keys=True))
    if stored != want:
        keys = sorted(set(stored) | set(want))
        diff = [k for k in keys if stored.get(k) != want.get(k)]
        details = "; ".join(
            f"{k}: checkpoint {stored.get(k)!r}, now {want.get(k)!r}" for k in diff[:4]
        )
        raise CheckpointError(
            f"checkpoint {path!r} was made with different parameters ({details}); "
            "use another checkpoint file or delete this one"
        )
    traj = data.get("trajectories")
    return (from_arrays or StreamingMoments.from_arrays)(data), traj


# ---------------------------------------------------------------------------------- result
@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """Monte Carlo estimates for every step `k = 0..steps` (all arrays shape `(steps+1,)`, float64).

    **Attributes:**

    - `k`: the steps.
    - `mean_X`, `se_X`: mean and standard error of `X(k) = max_i x_i - min_i x_i`.
    - `mean_X2`, `se_X2`: of `X(k)^2`; `mean_d2`, `se_d2`: of `||d(k)||^2`, `d = J x`.
    - `frac_below_eps`: the probability that `X(k) <= eps` (`metadata["eps"]`, the effective
      threshold `effective_eps`: the requested `eps`, never below `EPS_ULPS` units of the state
      dtype's last place at the states' magnitude), a number in [0, 1]; a non-finite path is
      never within it. `se_frac_below_eps` is its standard error.
    - `n_finite`: paths whose state (and squares) are finite at step `k`;
      `frac_nonfinite = 1 - n_finite / paths`; `first_nonfinite_step`: the first `k` with a
      non-finite path, or `None`. **Means and standard errors are over the finite paths only**:
      where `frac_nonfinite > 0` they are conditional estimates (the run says so in `warnings`),
      and where no path is finite they are NaN (flagged likewise).
    - `max_X2`, `max_d2`: the largest finite sample (heavy-tail diagnostic: when a single path
      carries a large share of the sample mean, the standard error is not to be trusted).
    - `trajectories`: `None` or shape `(steps+1, N, keep_paths)`, the states of paths `0..K-1`.
    - `warnings`: human-readable caveats (non-finite states, heavy tails, no spanning tree).
    - `metadata`: seed, model, schedule, graph, paths, steps, dtype, chunk size, block size, number
      of devices, PRNG, library version, initial state.
    """

    k: np.ndarray
    mean_X: np.ndarray
    se_X: np.ndarray
    mean_X2: np.ndarray
    se_X2: np.ndarray
    mean_d2: np.ndarray
    se_d2: np.ndarray
    frac_below_eps: np.ndarray
    n_finite: np.ndarray
    frac_nonfinite: np.ndarray
    first_nonfinite_step: int | None
    max_X2: np.ndarray
    max_d2: np.ndarray
    trajectories: np.ndarray | None
    warnings: tuple[str, ...]
    metadata: dict[str, Any]
    #: Which estimator produced the numbers: `"plain"` (independent sample paths) or `"guided"`
    #: (importance sampling guided by the exact second-moment recursion).
    estimator: str = "plain"
    #: Shape `(steps+1,)`: effective sample size of the estimate of `E||d(k)||^2` per step,
    #: `(sum c)^2 / sum c^2` over the paths' contributions `c` (`L ||d||^2` guided, `||d||^2`
    #: plain; `jaxcons._selfcheck.effective_sample_size`).
    ess: np.ndarray | None = None
    #: The exact `E||d(k)||^2` (second-moment recursion) where it was computed, else `None`;
    #: `exact_X2_lo = exact_d2 / N` and `exact_X2_hi = 2 exact_d2` bracket `E[X(k)^2]`.
    exact_d2: np.ndarray | None = None
    exact_X2_lo: np.ndarray | None = None
    exact_X2_hi: np.ndarray | None = None
    #: `(mean_d2 - exact_d2) / se_d2` per step (the self-check), or `None`.
    z_d2: np.ndarray | None = None
    #: The first step whose estimate of `E||d(k)||^2` the self-check finds inconsistent with the
    #: exact value (see `jaxcons._selfcheck`), or `None`.
    first_untrusted_step: int | None = None
    #: Plain estimator, small graphs: the true standard error `sqrt((E||d||^4 - m_k^2) / n)`
    #: from the exact fourth moment, or `None`.
    se_d2_exact: np.ndarray | None = None
    #: The standard error of `frac_below_eps` (binomial for plain runs, of the weighted
    #: complement for guided ones), or `None`.
    se_frac_below_eps: np.ndarray | None = None
    #: The tail diagnostic (`jaxcons._tail`): the Pareto shape estimate of the largest per-path
    #: contributions to `mean_d2` (plain `||d||^2`, guided `L ||d||^2`) per step; `-inf` where
    #: the largest are all equal (no tail), NaN where too few paths for a fit; or `None`.
    k_hat: np.ndarray | None = None
    #: The trust status of `mean_d2`, `mean_X2`, `mean_X` (and their error bars) per step:
    #: `"checked"` (an exact reference exists and the estimate agrees with it, and the tail
    #: diagnostic is quiet), `"diagnosed"` (no exact reference; the tail diagnostic says the
    #: interval is reliable), `"unreliable"` (a test fails, or nothing could check it); see
    #: `jaxcons._selfcheck.trust_status`. `None` on results made without it.
    trust_d2: np.ndarray | None = None
    trust_X2: np.ndarray | None = None
    trust_X: np.ndarray | None = None

    #: Per-step columns every result has (in this order).
    SERIES = (
        "k",
        "mean_X",
        "se_X",
        "mean_X2",
        "se_X2",
        "mean_d2",
        "se_d2",
        "frac_below_eps",
        "n_finite",
        "frac_nonfinite",
        "max_X2",
        "max_d2",
    )
    #: Per-step columns present when computed (`None` on the result otherwise).
    OPTIONAL_SERIES = (
        "ess",
        "exact_d2",
        "exact_X2_lo",
        "exact_X2_hi",
        "z_d2",
        "se_d2_exact",
        "se_frac_below_eps",
        "k_hat",
        "trust_d2",
        "trust_X2",
        "trust_X",
    )
    #: Integer columns (all others are float64, except `STRING_SERIES`).
    INTEGER_SERIES = ("k", "n_finite")
    #: Text columns (the trust statuses).
    STRING_SERIES = ("trust_d2", "trust_X2", "trust_X")
    #: Keys of the JSON document besides the table (`schema`, `data`, `nonfinite`).
    DOCUMENT_KEYS = (
        "estimator",
        "first_nonfinite_step",
        "first_untrusted_step",
        "warnings",
        "metadata",
    )

    @property
    def paths(self) -> int:
        return int(self.metadata["paths"])

    @property
    def steps(self) -> int:
        return int(self.metadata["steps"])

    # ---------------------------------------------------------------- output: tables, JSON
    def columns(self) -> dict[str, np.ndarray]:
        """The per-step columns that this result holds, name -> array of shape `(steps+1,)`:
        `SERIES`, then those of `OPTIONAL_SERIES` that were computed."""
        out = {name: np.asarray(getattr(self, name)) for name in self.SERIES}
        for name in self.OPTIONAL_SERIES:
            val = getattr(self, name, None)
            if val is not None:
                out[name] = np.asarray(val)
        return out

    def to_dataframe(self):
        """The per-step table as a `pandas.DataFrame`: index `k`, one numeric column per
        per-step quantity (`columns()`), non-finite values as `inf` / `NaN`.

        **Returns:** a `pandas.DataFrame` with `steps + 1` rows. The run's other information is
        in `attrs` (`estimator`, `first_nonfinite_step`, `first_untrusted_step`, `warnings`,
        `metadata`).

        **Raises:** `ImportError` when pandas is not installed (it is optional for jaxcons).
        """
        try:
            import pandas as pd
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "SimulationResult.to_dataframe() needs pandas, which jaxcons does not install: "
                "pip install pandas"
            ) from exc
        cols = self.columns()
        k = cols.pop("k")

        def typed(name, arr):
            if name in self.STRING_SERIES:
                return arr.astype(object)
            return arr.astype(np.int64 if name in self.INTEGER_SERIES else np.float64)

        df = pd.DataFrame(
            {name: typed(name, arr) for name, arr in cols.items()},
            index=pd.Index(k.astype(np.int64), name="k"),
        )
        df.attrs.update({key: getattr(self, key) for key in self.DOCUMENT_KEYS})
        return df

    def to_csv(self) -> str:
        """The per-step table as CSV text: a header line (`k` and the names of `columns()`),
        then one line per step; non-finite values as `inf`, `-inf`, `nan` (which pandas'
        `read_csv` and NumPy's `loadtxt` read as floats). Numbers are written with `repr`, so
        they read back exactly."""
        cols = self.columns()
        names = list(cols)
        lines = [",".join(names)]
        for row in range(len(cols["k"])):
            vals = []
            for name in names:
                v = cols[name][row]
                if name in self.INTEGER_SERIES:
                    vals.append(str(int(v)))
                elif name in self.STRING_SERIES:
                    vals.append(str(v))
                else:
                    vals.append(repr(float(v)))
            lines.append(",".join(vals))
        return "\n".join(lines) + "\n"

    def to_dict(self) -> dict[str, Any]:
        """The result as a JSON-ready document (what `jaxcons simulate --json` writes).

        The per-step part is a Table Schema table, the layout pandas writes with
        `orient="table"`: `schema` (`fields` with a name and type per column, `primaryKey`
        `["k"]`) and `data` (one record per step). So `pd.read_json(path, orient="table")` or
        `pd.DataFrame(doc["data"])` gives a frame with numeric columns. The other keys are
        `estimator`, `first_nonfinite_step`, `first_untrusted_step`, `warnings`, `metadata`, and
        `trajectories` when kept.

        Non-finite numbers: strict JSON has none, so a non-finite value is `None` (JSON `null`)
        in `data`, and `nonfinite[column][str(k)]` records it as `"inf"`, `"-inf"` or `"nan"`
        (every `null` has an entry). `from_dict` restores the values exactly.
        """
        cols = self.columns()

        def kind(name):
            if name in self.STRING_SERIES:
                return "string"
            return "integer" if name in self.INTEGER_SERIES else "number"

        fields = [{"name": name, "type": kind(name)} for name in cols]
        lists: dict[str, list] = {}
        nonfinite: dict[str, dict[str, str]] = {}
        for name, arr in cols.items():
            if name in self.INTEGER_SERIES:
                lists[name] = [int(v) for v in arr]
                continue
            if name in self.STRING_SERIES:
                lists[name] = [str(v) for v in arr]
                continue
            vals = []
            for k, v in enumerate(np.asarray(arr, np.float64).tolist()):
                if math.isfinite(v):
                    vals.append(v)
                else:
                    vals.append(None)
                    nonfinite.setdefault(name, {})[str(k)] = (
                        "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
                    )
            lists[name] = vals
        names = list(cols)
        data = [dict(zip(names, row, strict=True)) for row in zip(*lists.values(), strict=True)]
        out: dict[str, Any] = {
            "schema": {"fields": fields, "primaryKey": ["k"], "pandas_version": "1.4.0"},
            "data": data,
            "nonfinite": nonfinite,
        }
        for key in self.DOCUMENT_KEYS:
            val = getattr(self, key)
            out[key] = list(val) if key == "warnings" else val
        if self.trajectories is not None:
            out["trajectories"] = np.asarray(self.trajectories, np.float64).tolist()
        return out

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> SimulationResult:
        """Rebuild a result from `to_dict()`'s document (or a `jaxcons simulate --json` file
        loaded with `json.load`); the inverse of `to_dict`, non-finite values included."""
        names = [f["name"] for f in doc["schema"]["fields"]]
        nonfinite = doc.get("nonfinite", {})
        special = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}
        cols: dict[str, np.ndarray] = {}
        for name in names:
            raw = [row[name] for row in doc["data"]]
            if name in cls.INTEGER_SERIES:
                cols[name] = np.asarray(raw, np.int64)
                continue
            if name in cls.STRING_SERIES:
                cols[name] = np.asarray(raw, dtype=str)
                continue
            fixed = nonfinite.get(name, {})
            cols[name] = np.asarray(
                [special[fixed[str(k)]] if v is None else v for k, v in enumerate(raw)],
                np.float64,
            )
        traj = doc.get("trajectories")
        kwargs = {name: cols.get(name) for name in cls.SERIES + cls.OPTIONAL_SERIES}
        return cls(
            **kwargs,
            first_nonfinite_step=doc.get("first_nonfinite_step"),
            first_untrusted_step=doc.get("first_untrusted_step"),
            estimator=doc.get("estimator", "plain"),
            trajectories=None if traj is None else np.asarray(traj, np.float64),
            warnings=tuple(doc.get("warnings", ())),
            metadata=doc.get("metadata", {}),
        )

    def __repr__(self) -> str:
        """One short line: the run and the last step's estimates, never the arrays."""
        md = self.metadata or {}
        model = md.get("model", {}) if isinstance(md.get("model"), dict) else {}
        parts = [f"estimator={self.estimator!r}"]
        for key in ("paths", "steps", "seed"):
            if key in md:
                parts.append(f"{key}={md[key]}")
        if model.get("kind"):
            parts.append(f"model={model['kind']!r}")
        if len(self.k):
            last = len(self.k) - 1
            parts.append(
                f"mean_X2[{last}]={float(self.mean_X2[last]):.4g} ± {float(self.se_X2[last]):.2g}"
            )
            if self.exact_X2_lo is not None and self.exact_X2_hi is not None:
                parts.append(
                    f"exact_X2[{last}] in [{float(self.exact_X2_lo[last]):.4g}, "
                    f"{float(self.exact_X2_hi[last]):.4g}]"
                )
        if self.first_untrusted_step is not None:
            parts.append(f"first_untrusted_step={self.first_untrusted_step}")
        if self.first_nonfinite_step is not None:
            parts.append(f"first_nonfinite_step={self.first_nonfinite_step}")
        parts.append(f"warnings={len(self.warnings)}")
        return "SimulationResult(" + ", ".join(parts) + ")"

    @classmethod
    def from_moments(
        cls, acc: StreamingMoments, paths: int, metadata: dict, trajectories=None, extra_warnings=()
    ) -> SimulationResult:
        steps = acc.n.shape[0] - 1
        n = acc.n
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            means = np.where(n[:, None] > 0, acc.mean, np.nan)
            var = np.where(n[:, None] > 1, acc.m2 / (n[:, None] - 1), np.nan)
            se = np.sqrt(np.maximum(var, 0.0) / n[:, None])
            se = np.where(n[:, None] > 1, se, np.nan)
        nonfinite = paths - n
        bad = np.flatnonzero(nonfinite > 0)
        first = int(bad[0]) if bad.size else None
        warns = list(extra_warnings)
        frac = acc.n_below / paths
        se_frac = np.sqrt(np.maximum(frac * (1.0 - frac), 0.0) / paths)
        k_hat = None
        if acc.tail is not None:
            k_hat = acc.tail.khat(acc.tail.keep - 1)
        if first is not None:
            last = float(nonfinite[-1] / paths)
            warns.append(
                f"non-finite states (overflow) from step {first} on; at the last step "
                f"{last:.3g} of the paths are non-finite. mean_* and se_* at those steps are over "
                "the finite paths only (see n_finite), which understates a diverging moment"
            )
            if np.any(n == 0):
                warns.append(
                    f"no finite path from step {int(np.flatnonzero(n == 0)[0])} on: "
                    "mean_* and se_* are NaN there"
                )
        # Whether the error bars can be trusted is judged against the exact moments by the
        # self-check (`jaxcons._selfcheck`), not by a heavy-tail rule of thumb.
        return cls(
            k=np.arange(steps + 1),
            mean_X=means[:, 0],
            se_X=se[:, 0],
            mean_X2=means[:, 1],
            se_X2=se[:, 1],
            mean_d2=means[:, 2],
            se_d2=se[:, 2],
            frac_below_eps=frac,
            n_finite=n.astype(np.int64),
            frac_nonfinite=nonfinite / paths,
            first_nonfinite_step=first,
            max_X2=acc.max_X2.copy(),
            max_d2=acc.max_d2.copy(),
            trajectories=trajectories,
            warnings=tuple(warns),
            metadata=metadata,
            se_frac_below_eps=se_frac,
            k_hat=k_hat,
        )
