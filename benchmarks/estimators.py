"""Plain versus guided Monte Carlo: paths and time to 1% relative standard error, and coverage.

For each case (E[X^2(K)] on paper4 at tau = 1.0, 1.14, 1.3 (i.i.d., q = 0.5), Markov p = 0.6,
q = 0.9 at tau = 0.9, 1.0, 1.1 (K = 50, x0 = [5, 2, 1, 1]), and cycle:32 (q = 0.6, tau = 1.1,
K = 100)):

- **guided**: a timed run (after a warm-up compile) gives the relative standard error of
  E[X^2(K)] and the throughput; the paths and wall time to reach 1% follow from the relative
  variance per path (`paths_1pct = paths * (rel_se / 0.01)^2`).
- **plain**: a timed run with the same wall-clock budget; what it reaches: its sample relative
  standard error, and its actual error against the exact E||d(K)||^2 (the sample error bar of
  plain Monte Carlo is not to be trusted at long horizons). Where the exact fourth moment is
  cheap (paper4), the paths plain needs for 1% *true* relative standard error of E||d(K)||^2.
- **coverage** of the 95% interval for E||d(k)||^2, averaged over k, its minimum over k and at
  k = K: guided over `GUIDED_REPLICATES` replicates of `n` paths (`guided_harness.replicate_d2`; a
  step's coverage then has sd about 0.007, so the minimum over 50 steps sits about 0.015 below
  the lowest true per-step coverage), plain over `PLAIN_REPLICATES` seeds.
- **defensive schemes** (the modes sampler, small graphs): the i.i.d. default (`guided`,
  `defense="terminal"`: the last step weighted `TERMINAL` times in the proposal's value function
  and `delta_k = TERMINAL_DECAY * r_k`) beside the previous default (`guided_decay`, the
  decaying `delta_k = DECAY * (K - k)`, still the Markov default) and the constant
  `delta = K + 1` before it (`guided_constant`), in the same run: paths to 1% from one tile
  of the same paths and seed for each (`paths_to_1pct_tile` for the default) and the per-step
  coverage of each over the same replicates.

Writes `benchmarks/results/estimators.json` (atomically; with `--only`, the cases not rerun are
kept from the file, marked `from_earlier_run`) and prints a side-by-side table.
`--size small` (default) runs in a few minutes on 2 cores; `--size full` uses more paths.
`--markdown FILE` prints the README's table from a results file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import jaxcons as jc
from jaxcons import _selfcheck
from jaxcons._estimators import guided as G
from jaxcons._estimators import guided_harness as GH
from jaxcons._estimators.tables import guided_tables
from jaxcons._io import atomic_write_bytes

X0 = [5.0, 2.0, 1.0, 1.0]
#: Replicates of the guided coverage (per case and scheme) and seeds of the plain one.
GUIDED_REPLICATES = 1000
PLAIN_REPLICATES = 200
#: The defensive schemes measured beside the default with the modes sampler (each but the
#: default itself: i.i.d. `"terminal"` beside the previous default and the one before it;
#: Markov `"decay"` beside the constant term and `"terminal"`).
BASELINE_SCHEMES = ("decay", "constant", "terminal")


def cases():
    g = jc.paper4()
    out = []
    for tau in (1.0, 1.14, 1.3):
        out.append((f"paper4 iid q=0.5 tau={tau}", jc.IIDModel(g, 0.5), tau, X0, 50))
    for tau in (0.9, 1.0, 1.1):
        out.append(
            (f"paper4 markov p=0.6 q=0.9 tau={tau}", jc.MarkovModel(g, p=0.6, q=0.9), tau, X0, 50)
        )
    x32 = np.random.default_rng(0).normal(size=32).tolist()
    out.append(("cycle:32 iid q=0.6 tau=1.1", jc.IIDModel(jc.cycle(32), 0.6), 1.1, x32, 100))
    return out


def timed(fn):
    t = time.perf_counter()
    r = fn()
    return r, time.perf_counter() - t


def bench_case(name, model, tau, x0, K, size):
    load = os.getloadavg()
    small = size == "small"
    big = model.graph.n > 8
    n_guided = (2000 if big else 20000) if small else (20000 if big else 100000)
    sim = dict(steps=K, progress=False)
    jc.simulate(model, tau, x0, paths=n_guided, seed=99, estimator="guided", **sim)  # compile
    rg, tg = timed(lambda: jc.simulate(model, tau, x0, paths=n_guided, estimator="guided", **sim))
    rel_g = rg.se_X2[-1] / rg.mean_X2[-1]
    paths_1 = n_guided * (rel_g / 0.01) ** 2
    guided = {
        "paths": n_guided,
        "wall_s": tg,
        "path_steps_per_s": n_guided * K / tg,
        "mean_X2": rg.mean_X2[-1],
        "rel_se_X2": rel_g,
        "paths_to_1pct": paths_1,
        "wall_s_to_1pct": tg * paths_1 / n_guided,
        "max_abs_z_d2": float(np.nanmax(np.abs(rg.z_d2))),
    }
    # plain with the same wall time
    jc.simulate(model, tau, x0, paths=4096, seed=99, estimator="plain", exact="off", **sim)
    _, t_small = timed(
        lambda: jc.simulate(model, tau, x0, paths=1 << 16, estimator="plain", exact="off", **sim)
    )
    n_plain = int(max(1 << 16, (1 << 16) * tg / max(t_small, 1e-9)))
    rp, tp = timed(lambda: jc.simulate(model, tau, x0, paths=n_plain, estimator="plain", **sim))
    m = rg.exact_d2[-1]
    plain = {
        "paths": n_plain,
        "wall_s": tp,
        "mean_X2": rp.mean_X2[-1],
        "rel_se_X2_sample": rp.se_X2[-1] / rp.mean_X2[-1],
        "d2_estimate_over_exact": rp.mean_d2[-1] / m,
        "z_d2_at_K": float(rp.z_d2[-1]),
        "first_untrusted_step": rp.first_untrusted_step,
    }
    if _selfcheck.fourth_feasible(model):
        m4 = _selfcheck.exact_fourth_moment(model, tau, K, x0=x0)
        plain["paths_to_1pct_true_d2"] = float((m4[-1] - m * m) / (0.01 * m) ** 2)
    # coverage
    R = PLAIN_REPLICATES
    n_cov = (256 if big else 512) if small else (1024 if big else 2048)
    tab = guided_tables(model, tau, K, x0=x0)
    est = G.GuidedEstimator.build(model, tab, x0=x0)
    cov_g = _guided_coverage(est, tab, GUIDED_REPLICATES, n_cov)
    guided["defense"] = est.defense_name
    n_pc = 2000 if small else 20000
    hits = []
    for seed in range(R):
        r = jc.simulate(model, tau, x0, paths=n_pc, seed=1000 + seed, estimator="plain", **sim)
        hits.append(np.abs(r.mean_d2[1:] - tab.m[1:]) <= 1.96 * r.se_d2[1:])
    cov_p = np.mean(hits, axis=0)
    guided["coverage"] = _cov(cov_g, GUIDED_REPLICATES, n_cov)
    plain["coverage"] = {"replicates": R, "paths_each": n_pc, "mean_over_k": cov_p.mean(),
                         "min_over_k": cov_p.min(), "at_K": cov_p[-1]}  # fmt: skip
    # the earlier defensive schemes beside the default, in the same run (the modes sampler only)
    out = {"case": name, "K": K, "tau": tau, "exact_d2_K": m, "guided": guided, "plain": plain,
           "load_average_at_start": load}  # fmt: skip
    for scheme in BASELINE_SCHEMES:
        out[f"guided_{scheme}"] = None
    if est.sampler == "modes":
        guided["layout"] = est.layout
        guided["paths_to_1pct_tile"] = _tile_paths_to_1pct(est, n_guided)
        for scheme in BASELINE_SCHEMES:
            if scheme == est.defense_name:  # the default itself (the Markov model: "decay")
                continue
            eb = G.GuidedEstimator.build(model, tab, x0=x0, defense=scheme)
            cov_b = _guided_coverage(eb, tab, GUIDED_REPLICATES, n_cov)
            p1 = _tile_paths_to_1pct(eb, n_guided)
            out[f"guided_{scheme}"] = {
                "defense": eb.defense_name,
                "layout": eb.layout,
                "paths": n_guided,
                "rel_se_X2": 0.01 * np.sqrt(p1 / n_guided),
                "paths_to_1pct": p1,
                "coverage": _cov(cov_b, GUIDED_REPLICATES, n_cov),
            }
    return out


def _tile_paths_to_1pct(est, paths, seed=99):
    """Paths to 1% relative standard error of E[X^2(K)] from one tile of `paths` paths
    (`guided_harness.run_tile`, the same seed and paths for every scheme)."""
    obs, *_ = GH.run_tile(est, seed, paths)
    x2 = obs["X2"][-1]
    rel = x2.std(ddof=1) / np.sqrt(x2.size) / x2.mean()
    return paths * (rel / 0.01) ** 2


def _cov(cov, R, n):
    return {"replicates": R, "paths_each": n, "mean_over_k": cov.mean(), "min_over_k": cov.min(),
            "argmin_k": int(cov.argmin()) + 1, "at_K": cov[-1],
            "per_step": [round(float(c), 4) for c in cov]}  # fmt: skip


def _guided_coverage(est, tab, R, n, seed=7):
    """Per-step coverage (k = 1..K) of the guided 95% interval for E||d(k)||^2 over `R`
    replicates of `n` paths (`guided_harness.replicate_d2`)."""
    mean, se = GH.replicate_d2(est, seed, R, n)
    return (np.abs(mean - tab.m[1:, None]) <= 1.96 * se).mean(1)


def markdown(path) -> str:
    """The README's table from a results file."""
    with open(path) as fh:
        doc = json.load(fh)
    out = [
        "| case | guided: paths to 1% rel. se | guided: s to 1% | guided coverage, mean / min "
        "over k | previous default (decay): paths to 1%, coverage mean / min over k | constant "
        "delta: paths to 1%, coverage mean / min over k | terminal (Markov): paths to 1%, "
        "coverage mean / min over k | plain: estimate / exact at k = K | plain coverage, mean "
        "over k / at k = K |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["cases"]:
        g, p = r["guided"], r["plain"]
        gc, pc = g["coverage"], p["coverage"]
        cols = []
        for scheme in BASELINE_SCHEMES:
            c = r.get(f"guided_{scheme}")
            cc = c["coverage"] if c else None
            cols.append(f"{c['paths_to_1pct']:.2e}, {cc['mean_over_k']:.3f} / "
                        f"{cc['min_over_k']:.3f}" if c else
                        "(the default)" if g.get("defense") == scheme else "-")  # fmt: skip
        p1 = g.get("paths_to_1pct_tile", g["paths_to_1pct"])
        out.append(
            f"| {r['case']}, K={r['K']} | {p1:.2e} | {g['wall_s_to_1pct']:.2f} | "
            f"{gc['mean_over_k']:.3f} / {gc['min_over_k']:.3f} ({gc['replicates']} x "
            f"{gc['paths_each']}) | {cols[0]} | {cols[1]} | {cols[2]} | "
            f"{p['d2_estimate_over_exact']:.3g} | "
            f"{pc['mean_over_k']:.3f} / {pc['at_K']:.2f} |"
        )
    return "\n".join(out)


def _clean(o):
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=("small", "full"), default="small")
    ap.add_argument("--markdown", default=None, help="print the README table of this file")
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "estimators.json"))  # fmt: skip
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(args.markdown))
        return
    rows = []
    t0 = time.perf_counter()
    for name, model, tau, x0, K in cases():
        if args.only and args.only not in name:
            continue
        print(f"... {name}", file=sys.stderr, flush=True)
        rows.append(bench_case(name, model, tau, x0, K, args.size))
    doc = {
        "benchmark": "estimators",
        "size": args.size,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "total_wall_s": time.perf_counter() - t0,
        "jaxcons": jc.__version__,
        "cases": rows,
    }
    if args.only and os.path.exists(args.out):  # keep the cases not rerun
        with open(args.out) as fh:
            old = json.load(fh)
        names = {r["case"] for r in rows}
        kept = [r for r in old.get("cases", []) if r["case"] not in names]
        for r in kept:
            r.setdefault("from_earlier_run", True)
        order = [name for name, *_ in cases()]
        doc["cases"] = sorted(rows + kept, key=lambda r: order.index(r["case"]))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    atomic_write_bytes(args.out, json.dumps(_clean(doc), indent=1).encode())
    hdr = (
        f"{'case':36s} {'guided: paths->1%':>17s} {'s->1%':>7s} {'ps/s':>8s} {'cov':>5s} "
        f"{'min':>5s} | {'decay: paths':>12s} {'cov':>5s} {'min':>5s} | "
        f"{'constant: paths':>15s} {'cov':>5s} {'min':>5s} | "
        f"{'terminal: paths':>14s} {'cov':>5s} {'min':>5s} | {'plain: paths':>12s} "
        f"{'rel se':>7s} {'est/ex':>7s} {'cov':>5s} {'cov K':>5s}"
    )
    print(hdr)
    for r in rows:
        g, p = r["guided"], r["plain"]
        cols = []
        for scheme, w in zip(BASELINE_SCHEMES, (12, 15, 14), strict=True):
            c = r[f"guided_{scheme}"]
            if c:
                cc = c["coverage"]
                cols.append(f"{c['paths_to_1pct']:{w}.3g} {cc['mean_over_k']:5.3f} "
                            f"{cc['min_over_k']:5.3f}")  # fmt: skip
            else:
                cols.append(f"{'-':>{w}s} {'':5s} {'':5s}")
        p1 = g.get("paths_to_1pct_tile", g["paths_to_1pct"])
        print(
            f"{r['case']:36s} {p1:17.3g} {g['wall_s_to_1pct']:7.2f} "
            f"{g['path_steps_per_s']:8.2g} {g['coverage']['mean_over_k']:5.3f} "
            f"{g['coverage']['min_over_k']:5.3f} | {cols[0]} | {cols[1]} | {cols[2]} | "
            f"{p['paths']:12d} {p['rel_se_X2_sample']:7.3f} {p['d2_estimate_over_exact']:7.3f} "
            f"{p['coverage']['mean_over_k']:5.3f} {p['coverage']['at_K']:5.2f}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
