"""Beyond the paper: the almost-sure boundary on `paper4` from the top Lyapunov exponent.

The paper certifies a.s. consensus for tau <= tau_dagger and a.s. divergence for
tau > tau_natural, but tau_natural is infinite for N >= 3 (Theorem 5's condition can never hold
for a single-edge subgraph). The sharp boundary is tau_as, where
lambda(tau) = lim (1/k) log ||d(k)|| changes sign; by Jensen, 2 lambda <= log rho, so
tau_as >= tau_dagger, and in between E[X²] diverges while almost every path converges.
"""

from __future__ import annotations

import numpy as np

import jaxcons as jc
from jaxcons._limits import KEEP_MAX as HIST_MAX  # kept trajectories per simulation

from . import api
from .report import Row, fmt

NAME = "almost_sure"
TITLE = "Beyond the paper: the almost-sure boundary tau_as on paper4 (i.i.d. q = 0.5)"
FILE = "figure_almost_sure.png"

Q = 0.5
X0 = (5.0, 2.0, 1.0, 1.0)
TAU_GRID = (0.5, 2.5)  # the lambda(tau) scan range
#: The sampling intervals of the classification table (the band's tau is added at run time).
CLASSIFY_TAUS = (0.4, 1.0, 2.0)


def scan_taus(n: int) -> np.ndarray:
    t = np.linspace(*TAU_GRID, n)
    return np.unique(np.concatenate([t, [1.0]]))  # tau = 1: exact consensus, lambda = -inf


def compute(size, log=None) -> dict:
    model = jc.IIDModel(jc.paper4(), Q)
    td = api.tau_dagger(model)
    bnds = api.bounds(model)
    taus = scan_taus(size.lyap_taus)
    if log:
        log(f"  lambda(tau) at {len(taus)} taus: {size.lyap_paths} paths x {size.lyap_steps} steps")
    scan = api.lyapunov_scan(
        model,
        taus,
        paths=size.lyap_paths,
        steps=size.lyap_steps,
        burn_in=size.lyap_burn_in,
        seed=size.seed + 30,
    )
    scan["seed"] = size.seed + 30
    scan["half_log_rho"] = np.array([0.5 * np.log(api.rho(model, t)) for t in taus])
    if log:
        log("  tau_as: root of lambda(tau) with its interval")
    tas = api.tau_as(
        model,
        paths=size.lyap_paths,
        steps=size.lyap_steps,
        burn_in=size.lyap_burn_in,
        seed=size.seed + 31,
        grid=len(taus),
        levels=1,
    )
    tas.update(seed=size.seed + 31, grid=len(taus), levels=1)
    tau_band = 0.5 * (td["value"] + tas["tau_as"])
    keep = min(HIST_MAX, size.band_paths)
    if log:
        log(
            f"  simulate in the band, tau = {tau_band:.4f}: {size.band_paths} paths x "
            f"{size.band_steps} steps"
        )
    band = api.moment_runs(
        model,
        tau_band,
        X0,
        steps=size.band_steps,
        seed=size.seed + 32,
        plain_paths=size.band_paths,
        guided_paths=size.band_paths,
        keep_paths=keep,
        float64=True,
    )
    band["median_X2"] = np.median(band["kept_X"] ** 2, axis=1)
    ctaus = sorted({*CLASSIFY_TAUS, tau_band})
    if log:
        log(f"  classify at tau = {', '.join(f'{t:.4g}' for t in ctaus)}")
    table = [
        api.classify(
            model,
            t,
            paths=size.lyap_paths,
            steps=size.lyap_steps,
            burn_in=size.lyap_burn_in,
            seed=size.seed + 34,
        )
        for t in ctaus
    ]
    at_band = next(c for c in table if c["tau"] == tau_band)
    band["lyapunov"] = {
        "lyapunov": [at_band["numbers"]["lyapunov"]],
        "se": [at_band["numbers"]["se"]],
    }
    return {
        "graph": "paper4",
        "q": Q,
        "x0": list(X0),
        "tau_dagger": td["value"],
        "bounds": bnds,
        "scan": scan,
        "tau_as": tas,
        "band": band,
        "classification": table,
        "classify_seed": size.seed + 34,
        "lyap": {"paths": size.lyap_paths, "steps": size.lyap_steps, "burn_in": size.lyap_burn_in},
        "band_paths": size.band_paths,
        "band_steps": size.band_steps,
    }


def rows(d) -> list[Row]:
    b, tas, band = d["bounds"], d["tau_as"], d["band"]
    lam_band = float(band["lyapunov"]["lyapunov"][0])
    se_band = float(band["lyapunov"]["se"][0])
    K = d["band_steps"]
    out = [
        Row(
            "as.tau_lemma1",
            "a.s.: Lemma 1 bound 1/(N-1) (all notions hold below)",
            "1/(N-1)",
            fmt(b["tau_lemma1"]["value"], 6),
            "jaxcons.almost_sure_bounds: " + b["tau_lemma1"]["method"],
            b["tau_lemma1"]["value"],
        ),
        Row(
            "as.tau_indegree",
            "a.s.: graph-aware bound 1/max in-degree",
            "— (not in the paper)",
            fmt(b["tau_indegree"]["value"], 6),
            "jaxcons.almost_sure_bounds: " + b["tau_indegree"]["method"],
            b["tau_indegree"]["value"],
        ),
        Row(
            "as.tau_natural",
            "a.s.: Theorem 5's tau_natural (a.s. divergence above)",
            "max(tau_sharp, tau_flat), finite",
            fmt(b["tau_natural"]["value"]),
            "jaxcons.almost_sure_bounds: "
            + (b["tau_natural"]["reason"] or b["tau_natural"]["method"]),
            b["tau_natural"]["value"],
        ),
        Row(
            "as.tau_flat",
            "a.s.: Theorem 5's tau_flat (closed form)",
            "1 + (N-1)(2N)^((1-a)/a)",
            fmt(b["tau_flat"]["value"]),
            "jaxcons.almost_sure_bounds: " + b["tau_flat"]["method"],
            b["tau_flat"]["value"],
        ),
        Row(
            "as.tau_as",
            "a.s.: sharp boundary tau_as (lambda(tau) = 0), 95% interval",
            "— (not in the paper)",
            f"{fmt(tas['tau_as'], 5)} [{fmt(tas['lo'], 5)}, {fmt(tas['hi'], 5)}]",
            f"jaxcons.tau_as ({d['lyap']['paths']} paths x {d['lyap']['steps']} steps)",
            {"tau_as": tas["tau_as"], "lo": tas["lo"], "hi": tas["hi"]},
        ),
        Row(
            "as.band_lambda",
            f"a.s.: lambda at tau = {band['tau']:.4f} (in the band)",
            "—",
            f"{fmt(lam_band, 4)} ± {fmt(se_band, 2)} (< 0: a.s. consensus)",
            "jaxcons.classify (its Lyapunov estimate)",
            {"lyapunov": lam_band, "se": se_band},
        ),
        Row(
            "as.band_rho",
            f"a.s.: rho at tau = {band['tau']:.4f} (in the band)",
            "—",
            f"{fmt(band['rho'], 6)} (> 1: E[X²] diverges)",
            "jaxcons.spectral_radius",
            band["rho"],
        ),
        Row(
            "as.band_median",
            f"a.s.: median X²({K}) over {band['kept_X'].shape[1]} paths vs exact E||d({K})||²",
            "—",
            f"median {fmt(float(band['median_X2'][K]))}; E||d||² {fmt(float(band['exact_d2'][K]))}",
            "jaxcons.simulate (kept paths) and the exact second moment",
            {"median_X2": float(band["median_X2"][K]), "exact_d2": float(band["exact_d2"][K])},
        ),
    ]
    g = band["guided"]
    if g is not None:
        out.append(
            Row(
                "as.band_guided_z",
                f"a.s.: guided E||d(k)||² against the exact value at tau = {band['tau']:.4f}",
                "—",
                f"max |z| = {fmt(band['guided_max_abs_z'], 3)} over k = 1..{K}",
                f"jaxcons.simulate(estimator='guided'), {g['paths']} paths; z = (estimate - "
                "exact) / s.e.",
                band["guided_max_abs_z"],
            )
        )
    for c in d["classification"]:
        out.append(
            Row(
                f"as.classify_{c['tau']:.4g}",
                f"a.s.: regimes at tau = {c['tau']:.4g}",
                "—",
                c["summary"],
                "jaxcons.classify",
                {v["regime"]: v["holds"] for v in c["verdicts"]},
            )
        )
    return out


def caption(d) -> str:
    tas = d["tau_as"]
    return (
        f"(a) The top Lyapunov exponent lambda(tau) of the consensus error on `paper4` (i.i.d. "
        f"q = {d['q']}), {d['lyap']['paths']} paths x {d['lyap']['steps']} steps after "
        f"{d['lyap']['burn_in']} burn-in (± 2 s.e.), with the Jensen bound (1/2) log rho(tau) "
        "(dashed): lambda < 0 means almost-sure consensus. tau = 1 gives exact consensus in "
        f"finite time (lambda = -inf, the marker at the bottom). tau_dagger = "
        f"{d['tau_dagger']:.5f} (mean square, Theorem 2), tau_as = {tas['tau_as']:.4f} "
        f"[{tas['lo']:.4f}, {tas['hi']:.4f}] (95%), Lemma 1's 1/(N-1) and the in-degree bound "
        "are marked; Theorem 5's tau_natural is infinite (vacuous). In the shaded band "
        "tau_dagger < tau < tau_as, E[X²] diverges while almost every path converges. (b) The "
        f"histogram of log10 X(k) over {d['band']['kept_X'].shape[1]} paths (float64 states, so "
        "that X(k) does not round to 0 at the consensus value's float32 resolution) at tau = "
        f"{d['band']['tau']:.4f} in the band, at three steps: the bulk moves down at rate "
        "lambda. (c) At the same tau: the exact E[X²] bracket grows like rho^k"
        + _band_story(d)
        + ", while the median path X²(k) goes to 0. (d) The regime classification "
        "(`jaxcons.classify`) at four sampling intervals."
    )


def _band_story(d) -> str:
    band, K = d["band"], d["band_steps"]
    at = band["plain_outside_at"]
    plain = (
        f"plain Monte Carlo ({d['band_paths']} paths, dotted) stays within it at every k ≤ {K}"
        if at is None
        else f"plain Monte Carlo ({d['band_paths']} paths, dotted; carried by rare paths) "
        f"leaves it at k = {at}"
    )
    if band["guided"] is None:
        return f"; {plain}"
    g_at = band["guided_outside_at"]
    g = "stays within it at every k" if g_at is None else f"leaves it at k = {g_at}"
    return f"; the guided estimate ({d['band_paths']} paths, solid) {g}; {plain}"


def draw(d, path) -> None:
    from .figures import figure_almost_sure

    figure_almost_sure(d, path)
