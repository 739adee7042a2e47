"""Optional figures. matplotlib is imported inside each function, never at `import jaxcons`."""

from __future__ import annotations

import os

import numpy as np


def plot_mean_square(
    results,
    path: str | os.PathLike | None = None,
    *,
    labels=None,
    ax=None,
    quantity: str = "X2",
    title: str | None = None,
):
    """Draw `E[X^2(k)]` (or `E||d(k)||^2` with `quantity="d2"`) on a log scale with error bands.

    **Arguments:**

    - `results`: a `SimulationResult` or a sequence of them (one curve each).
    - `path`: where to save the figure (PNG etc.); `None` to only return it.
    - `labels`: one label per result (default: `tau` from the metadata).
    - `ax`: an existing matplotlib axes to draw into.
    - `quantity`: `"X2"` or `"d2"`.

    The band is the mean plus/minus two standard errors, clipped below at a small positive value
    for the log scale. Steps where every path is exactly at consensus (mean 0) are not drawn (a
    log scale has no 0). Returns the matplotlib `Figure`.
    """
    import matplotlib

    if ax is None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if quantity not in ("X2", "d2"):
        raise ValueError(f"quantity must be 'X2' or 'd2', got {quantity!r}")
    if not isinstance(results, (list, tuple)):
        results = [results]
    if labels is None:
        labels = []
        for r in results:
            tau = r.metadata.get("schedule", {}).get("tau")
            labels.append(f"tau = {tau[0]:g}" if tau and len(tau) == 1 else f"tau = {tau}")
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
    else:
        fig = ax.figure
    for r, lab in zip(results, labels, strict=False):
        m = np.asarray(getattr(r, f"mean_{quantity}"), float)
        se = np.nan_to_num(np.asarray(getattr(r, f"se_{quantity}"), float))
        k = np.asarray(r.k)
        ok = np.isfinite(m) & (m > 0)
        (line,) = ax.semilogy(k[ok], m[ok], label=lab)
        lo = np.maximum(m - 2 * se, m * 1e-3)
        ax.fill_between(
            k[ok], lo[ok], (m + 2 * se)[ok], color=line.get_color(), alpha=0.25, linewidth=0
        )
        if r.first_nonfinite_step is not None:
            ax.axvline(r.first_nonfinite_step, color=line.get_color(), ls=":", lw=1)
    ax.set_xlabel("k")
    ax.set_ylabel("E[X(k)^2]" if quantity == "X2" else "E||d(k)||^2")
    ax.set_title(
        title or (f"Monte Carlo estimate, band = mean +/- 2 s.e., paths = {results[0].paths:,}")
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    if path is not None:
        fig.savefig(os.fspath(path), dpi=120)
    return fig
