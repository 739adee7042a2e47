"""Benchmark: mean-square thresholds at scale.

i.i.d.: `tau_dagger` of `cycle:N` (q = 0.6) and `er:N:p:1` (p = 2 ln N / N, q = 0.6) for
N in {10, 30, 100, 300, 1000} by the generalized-eigenvalue form (one real Schur factorisation,
blocked Bartels–Stewart Lyapunov solves, Arnoldi on A^{-1}B), against the dense N^2 x N^2
approach (brent on the eigenvalues of (J⊗J)E[W⊗W](J⊗J)) where it fits.

Markov: `tilde_tau_dagger` of `cycle:N` (p = 0.6, q = 0.9), N = 3..16, by brent with warm-started
Arnoldi and Pi applied edge by edge, against the same root finder with the dense M x M Pi where it
fits; plain bisection's evaluation count for small N.

Every case runs in its own subprocess (so peak memory is per case: `peak_rss_mb` is the
process high-water mark, `base_rss_mb` the same process after imports, `peak_traced_mb` the
tracemalloc peak of Python/NumPy allocations) under a time cap. Answers are checked before they
are reported. There is no JIT compilation on these paths (host NumPy/SciPy float64).

    python benchmarks/thresholds.py            # full run (~10 min), writes results/thresholds.json
    python benchmarks/thresholds.py --quick    # small sizes only (~1 min)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


# ------------------------------------------------------------------------------ one case
def _er_p(n: int) -> float:
    return min(1.0, 2.0 * math.log(n) / n)


def run_case(spec: dict) -> dict:
    import tracemalloc

    import jax
    import numpy as np

    # an application: float64 model parameters (with x64 off, q = 0.6 would be stored as the
    # float32 0.6000000238 and shift tau_dagger by ~2e-9)
    jax.config.update("jax_enable_x64", True)

    import jaxcons as jc
    from jaxcons._spectral.geneig import GenEigIID
    from jaxcons._spectral.operators import host_params, make_core
    from jaxcons._spectral.sylvester import solve_sylvester_triangular
    from jaxcons._spectral.threshold import _host_threshold

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kind, fam, n, method = spec["kind"], spec["family"], spec["n"], spec["method"]
    g = jc.cycle(n) if fam == "cycle" else jc.erdos_renyi(n, _er_p(n), 1)
    out = {"n": n, "num_edges": g.num_edges}
    tracemalloc.start()
    t0 = time.perf_counter()
    if kind == "iid":
        model = jc.IIDModel(g, 0.6)
        core = make_core(host_params(model))
        if method == "geneig":
            t_s = time.perf_counter()
            ge = GenEigIID(core)
            out["schur_seconds"] = time.perf_counter() - t_s
            res, U, V = _host_threshold(
                core,
                method="geneig",
                tol=1e-10,
                bracket=None,
                scan=0,
                radius_method="auto",
                radius_tol=1e-12,
                verify=False,
                want_vectors=True,
            )
        else:  # dense N^2 x N^2 baseline
            res, U, V = _host_threshold(
                core,
                method="brent",
                tol=1e-12,
                bracket=None,
                scan=0,
                radius_method="dense",
                radius_tol=1e-12,
                verify=False,
                want_vectors=False,
            )
    else:
        model = jc.MarkovModel(g, 0.6, 0.9)
        core = make_core(host_params(model), pi="dense" if method == "dense-pi" else "edgewise")
        root = "bisect" if method == "bisect" else "brent"
        res, U, V = _host_threshold(
            core,
            method=root,
            tol=1e-10,
            bracket=None,
            scan=0,
            radius_method="auto",
            radius_tol=1e-12,
            verify=False,
        )
    out["seconds"] = time.perf_counter() - t0
    out["peak_traced_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    out.update(
        tau=res.tau,
        method=method,
        radius_method=res.radius_method,
        evaluations=res.evaluations,
        iterations=res.iterations,
        residual=res.residual,
        rho_at_bracket=list(res.rho_at_bracket),
    )
    if kind == "iid" and method == "geneig":
        # independent check: T_tau(V) = V with the matrix-free T, and V PSD
        TV = core.apply(V, res.tau)
        out["fixed_point_residual"] = float(np.linalg.norm(TV - V) / np.linalg.norm(V))
        ev = np.linalg.eigvalsh(0.5 * (V + V.T))
        out["psd_min_over_max"] = float(ev.min() / ev.max())
        # profile: one B application + Lyapunov solve, and the solve alone
        Y = ge.start()
        t = time.perf_counter()
        ge.apply(Y)
        out["one_apply_seconds"] = time.perf_counter() - t
        t = time.perf_counter()
        solve_sylvester_triangular(ge.T, ge.T, Y)
        out["one_lyapunov_seconds"] = time.perf_counter() - t
        if n <= 300:
            from scipy.linalg import lapack

            t = time.perf_counter()
            lapack.dtrsyl(ge.T, ge.T, Y, tranb="T")
            out["one_unblocked_dtrsyl_seconds"] = time.perf_counter() - t
    if kind == "markov":
        out["state_numbers"] = (1 << g.num_edges) * n * n
        X = core.start()
        t = time.perf_counter()
        core.apply(X, res.tau)
        out["one_apply_seconds"] = time.perf_counter() - t
    out["base_rss_mb"] = base_rss
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def spawn(spec: dict, timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--case", json.dumps(spec)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {
            **spec,
            "status": "timeout",
            "cap_seconds": timeout,
            "wall_seconds": time.perf_counter() - t0,
        }
    if p.returncode != 0:
        return {**spec, "status": "error", "stderr": p.stderr[-2000:]}
    res = json.loads(p.stdout.strip().splitlines()[-1])
    return {**spec, **res, "status": "ok", "wall_seconds": time.perf_counter() - t0}


def fit_exponent(rows):
    import numpy as np

    pts = [(r["n"], r["seconds"]) for r in rows if r.get("status") == "ok" and r["n"] >= 100]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


# --------------------------------------------------------------------------------- driver
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)
    ap.add_argument(
        "--markov-budget",
        type=float,
        default=None,
        help="seconds for the Markov sweep (default 420; quick 40)",
    )
    ap.add_argument("--out", default=os.path.join(HERE, "results", "thresholds.json"))
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return 0

    from jaxcons._io import write_json

    quick = args.quick
    t_start = time.perf_counter()
    ns = [10, 30, 100] if quick else [10, 30, 100, 300, 1000]
    dense_ns = [10] if quick else [10, 30]
    iid = {"cycle": [], "er": []}
    print("i.i.d. tau_dagger (q = 0.6): geneig vs dense N^2 x N^2 (brent on eigvals)")
    print(
        f"{'graph':>10} {'N':>5} {'|E|':>6} {'tau_dagger':>16} {'geneig s':>9} {'rss MB':>7} "
        f"{'dense s':>9} {'ratio':>7}  check"
    )
    failures = []
    for fam in ("cycle", "er"):
        for n in ns:
            r = spawn({"kind": "iid", "family": fam, "n": n, "method": "geneig"}, 300)
            d = None
            if n in dense_ns:
                d = spawn({"kind": "iid", "family": fam, "n": n, "method": "dense"}, 300)
                r["dense"] = d
            if r["status"] != "ok":
                print(f"{fam:>10} {n:>5}  {r['status']}")
                failures.append(r)
                iid[fam].append(r)
                continue
            checks = []
            ok = r["fixed_point_residual"] < 1e-8 and r["psd_min_over_max"] > -1e-8
            checks.append(f"T(V)=V res {r['fixed_point_residual']:.1e}")
            if fam == "cycle":
                closed = n / (n - 1 + 0.6)
                r["closed_form"] = closed
                ok &= abs(r["tau"] - closed) < 1e-9
                checks.append(f"N/(N-1+q) diff {abs(r['tau'] - closed):.1e}")
            if d is not None and d["status"] == "ok":
                ok &= abs(d["tau"] - r["tau"]) < 1e-9
                checks.append(f"dense diff {abs(d['tau'] - r['tau']):.1e}")
                r["dense_ratio"] = d["seconds"] / r["seconds"]
            r["checked"] = bool(ok)
            if not ok:
                failures.append(r)
            ds = (
                f"{d['seconds']:9.3f} {d['seconds'] / r['seconds']:7.1f}"
                if d and d["status"] == "ok"
                else f"{'-':>9} {'-':>7}"
            )
            print(
                f"{fam:>10} {n:>5} {r['num_edges']:>6} {r['tau']:16.12f} {r['seconds']:9.3f} "
                f"{r['peak_rss_mb']:7.0f} {ds}  {'; '.join(checks)}"
            )
            iid[fam].append(r)
    expo = {fam: fit_exponent(rows) for fam, rows in iid.items()}
    print(f"fitted exponent of time vs N (N >= 100): {expo}")
    big = [r for r in iid["cycle"] if r.get("n") == max(ns) and r.get("status") == "ok"]
    if big:
        b = big[0]
        print(
            f"profile N={b['n']}: Schur {b['schur_seconds']:.2f} s, one A^-1 B application "
            f"{b['one_apply_seconds']:.3f} s (Lyapunov solve {b['one_lyapunov_seconds']:.3f} s), "
            f"{b['iterations']} applications (right + left eigenvector)"
        )

    # ------------------------------------------------------------------------------ Markov
    budget = args.markov_budget if args.markov_budget is not None else (40.0 if quick else 420.0)
    markov_ns = range(3, 17)
    dense_pi_max = 8 if quick else 12
    print(f"\nMarkov tilde_tau_dagger (cycle:N, p = 0.6, q = 0.9), budget {budget:.0f} s")
    print(
        f"{'N':>3} {'modes':>6} {'state':>10} {'tau':>14} {'brent s':>9} {'evals':>5} "
        f"{'iters':>6} {'rss MB':>7} {'dense-Pi s':>10} {'ratio':>6} {'bisect evals':>12}"
    )
    markov = []
    t_m = time.perf_counter()
    last = None
    for n in markov_ns:
        left = budget - (time.perf_counter() - t_m)
        if left <= 5:
            print(f"{n:>3}  not started: the budget is spent")
            markov.append({"n": n, "status": "skipped", "reason": "budget"})
            break
        if last is not None and last["status"] == "ok" and last["seconds"] * 2.0 > left:
            print(f"{n:>3}  not started: predicted > {left:.0f} s left of the budget")
            markov.append({"n": n, "status": "skipped", "reason": "budget"})
            break
        r = spawn({"kind": "markov", "family": "cycle", "n": n, "method": "brent"}, left)
        last = r
        if r["status"] != "ok":
            print(f"{n:>3}  {r['status']} (cap {left:.0f} s)")
            markov.append(r)
            break
        if n <= dense_pi_max:
            d = spawn({"kind": "markov", "family": "cycle", "n": n, "method": "dense-pi"}, 120)
            r["dense_pi"] = d
        if n <= 8:
            r["bisect"] = spawn(
                {"kind": "markov", "family": "cycle", "n": n, "method": "bisect"}, 120
            )
        ok = r["rho_at_bracket"][0] < 1 <= r["rho_at_bracket"][1]
        if n == 3:
            ok &= abs(r["tau"] - 1.0531) < 5e-5
        d = r.get("dense_pi")
        if d and d["status"] == "ok":
            ok &= abs(d["tau"] - r["tau"]) < 1e-9
            r["dense_pi_ratio"] = d["seconds"] / r["seconds"]
        r["checked"] = bool(ok)
        if not ok:
            failures.append(r)
        ds = (
            f"{d['seconds']:10.2f} {d['seconds'] / r['seconds']:6.1f}"
            if d and d["status"] == "ok"
            else f"{(d or {}).get('status', '-'):>10} {'-':>6}"
        )
        be = r.get("bisect", {}).get("evaluations", "-")
        print(
            f"{n:>3} {1 << n:>6} {r['state_numbers']:>10} {r['tau']:14.10f} {r['seconds']:9.2f} "
            f"{r['evaluations']:>5} {r['iterations']:>6} {r['peak_rss_mb']:7.0f} {ds} {be:>12}"
        )
        markov.append(r)
    reached = max([r["n"] for r in markov if r.get("status") == "ok"], default=None)
    c12 = [r for r in markov if r.get("n") == 12 and r.get("status") == "ok"]
    print(
        f"largest N reached in the Markov budget: {reached}"
        + (f"; cycle:12 in {c12[0]['seconds']:.1f} s" if c12 else "")
    )

    result = {
        "benchmark": "thresholds",
        "command": "python benchmarks/thresholds.py" + (" --quick" if quick else ""),
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "loadavg_at_start": os.getloadavg(),
        },
        "iid": iid,
        "iid_fitted_exponent": expo,
        "markov": markov,
        "markov_budget_seconds": budget,
        "markov_largest_n": reached,
        "all_checks_passed": not failures,
        "total_seconds": time.perf_counter() - t_start,
    }
    write_json(args.out, result)
    print(
        f"\nwrote {args.out}; all checks passed: {not failures}; "
        f"total {result['total_seconds']:.0f} s"
    )
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
