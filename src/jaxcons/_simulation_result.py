"""The result of `jaxcons.simulate`: per-step estimates, their standard errors and trust
status, with the run's metadata; its table, CSV and JSON forms."""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # annotations only
    from ._estimate import StreamingMoments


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
      of devices, PRNG, library version, initial state; what ran: estimator, kernel, layout and
      the XLA compiler options of its program (`xla_options`, `None` for native tiles).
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
            warns.append(
                f"non-finite states (overflow) from step {first} on; at the last step "
                f"{int(nonfinite[-1])} of the {paths} paths are non-finite. mean_* and se_* at "
                "those steps are over "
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
