"""One function per figure of the reproduction. matplotlib is imported inside the functions.

Each function takes the data dictionary of its experiment (see the experiment modules) and a PNG
path, draws on a `matplotlib.figure.Figure` with the Agg canvas (no pyplot, no global backend
change) and writes the file atomically.
"""

from __future__ import annotations

import io
import math

import numpy as np

from .._io import atomic_write_bytes

DPI = 130


def _new_figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    atomic_write_bytes(path, buf.getvalue())


def _pos(a) -> np.ndarray:
    """Values for a log axis: non-positive and non-finite entries become NaN (not drawn)."""
    a = np.asarray(a, np.float64)
    return np.where(np.isfinite(a) & (a > 0), a, np.nan)


def _mc_with_band(ax, run, color, label, z: float = 2.0):
    k = np.asarray(run["k"])
    m = np.asarray(run["mean_X2"], np.float64)
    se = np.asarray(run["se_X2"], np.float64)
    ax.plot(k, _pos(m), color=color, lw=1.8, label=label)
    lo = np.maximum(m - z * se, m * 1e-3)
    ax.fill_between(k, _pos(lo), _pos(m + z * se), color=color, alpha=0.25, lw=0)


def _exact_band(ax, run, color="k", label="exact bracket [E‖d‖²/N, 2E‖d‖²]"):
    if run.get("exact_X2_lo") is None:
        return
    k = np.asarray(run["k"])
    ax.fill_between(k, _pos(run["exact_X2_lo"]), _pos(run["exact_X2_hi"]), color="0.5",
                    alpha=0.18, lw=0.0, label=label)
    ax.plot(k, _pos(run["exact_X2_lo"]), color=color, lw=0.8, ls="--")
    ax.plot(k, _pos(run["exact_X2_hi"]), color=color, lw=0.8, ls="--")


def figure2(d: dict, path) -> None:
    """Section 6.1 / Figure 2: E[X²(k)] at tau = 1 (top) and 1.14 (bottom), log scale."""
    runs = d["runs"]
    fig = _new_figure(7.5, 3.0 * len(runs))
    axes = fig.subplots(len(runs), 1, sharex=True, squeeze=False)[:, 0]
    for ax, run, color in zip(axes, runs, ("tab:blue", "tab:red")):
        kept = run.get("kept_X2")
        if kept is not None and np.size(kept):
            kept = np.asarray(kept)
            for j in range(kept.shape[1]):
                ax.plot(run["k"], _pos(kept[:, j]), color="0.6", lw=0.5, alpha=0.6,
                        label="single paths X²(k)" if j == 0 else None)
        _exact_band(ax, run)
        _mc_with_band(ax, run, color, f"Monte Carlo E[X²(k)] ± 2 s.e. ({d['paths']} paths)")
        ax.set_yscale("log")
        ax.set_ylabel("E[X²(k)]")
        verdict = "ρ < 1: converges" if run["rho"] < 1 else "ρ > 1: diverges"
        ax.set_title(f"τ = {run['tau']}   (ρ = {run['rho']:.4f}, {verdict})", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("k")
    fig.suptitle(
        f"paper4, i.i.d. q = {d['q']}, x0 = {d['x0']}:  τ† = {d['tau_dagger']:.5f} (paper: 1.07)",
        fontsize=11)
    _save(fig, path)


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))
