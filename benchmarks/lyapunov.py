"""Benchmark: the top Lyapunov exponent lambda(tau) on `paper4` (i.i.d., q = 0.5).

21 values of tau in [1, 2], each with standard error <= 0.0005 from >= 2000 steps after a burn-in,
with jaxcons (`lyapunov_scan`: the simulator's kernels, all tau on the same draws) and, in the
same run, a vectorised NumPy estimator of the same quantity at the same accuracy, written the
same way: state arrays (tau, node, path), one set of draws shared by every tau, the consensus
component removed every step by subtracting node 0, exact-consensus detection every step, and
projection + power-of-two renormalisation every 16 steps. Then tau_as with its interval and the
time to find it.

The answer is checked before timing: the two estimators agree within their standard errors at
every tau, and both meet the accuracy target. Compilation is timed apart (first call), execution
is the median of `--repeat` warm calls.

    .venv/bin/python benchmarks/lyapunov.py            # writes benchmarks/results/lyapunov.json
    .venv/bin/python benchmarks/lyapunov.py --devices 1
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

TARGET_SE = 5e-4


def numpy_lyapunov(
    graph,
    q: float,
    taus,
    *,
    paths: int,
    steps: int,
    burn_in: int,
    seed: int,
    renorm_every: int = 16,
):
    """Vectorised NumPy reference: per-path exponents, shape (M, paths), and consensus flags."""
    import numpy as np

    rng = np.random.default_rng(seed)
    taus = np.asarray(taus, np.float64)
    m, n, e = len(taus), graph.n, graph.num_edges
    src, dst = graph.src, graph.dst
    w = np.asarray(graph.weights, np.float64)
    x = rng.standard_normal((n, paths))
    d = x - x.mean(axis=0)
    d /= np.sqrt((d * d).sum(axis=0))
    d = np.broadcast_to(d[:, None, :], (n, m, paths)).copy()
    s = taus[:, None]
    expo = np.zeros((m, paths), np.int64)
    dead = np.zeros((m, paths), bool)
    acc = np.empty((n, m, paths))
    deg = np.empty((n, paths))
    ln_b = None

    def renorm(d):
        d -= d.mean(axis=0)
        _, e2 = np.frexp((d * d).sum(axis=0))
        h = e2 >> 1
        return np.ldexp(d, -h), h

    def log_norm(d, expo):
        nrm2 = (d * d).sum(axis=0)
        with np.errstate(divide="ignore"):
            return expo * math.log(2.0) + np.where(nrm2 > 0, 0.5 * np.log(nrm2), 0.0)

    for k in range(burn_in + steps):
        b = rng.random((e, paths)) < q
        acc.fill(0.0)
        deg.fill(0.0)
        for ed in range(e):
            be = b[ed] * w[ed]
            deg[dst[ed]] += be
            acc[dst[ed]] += be * d[src[ed]]
        xn = (1.0 - s * deg[:, None, :]) * d + s * acc
        d = xn - xn[:1]
        dead |= (d == 0).all(axis=0)
        if (k + 1) % renorm_every == 0 or k + 1 in (burn_in, burn_in + steps):
            d, h = renorm(d)
            expo += h
        if k + 1 == burn_in:
            ln_b = log_norm(d, expo)
    if ln_b is None:
        ln_b = np.zeros((m, paths))
    per_path = np.where(dead, -np.inf, (log_norm(d, expo) - ln_b) / steps)
    return per_path, dead


def summarise(per_path):
    import numpy as np

    lam, se = [], []
    for row in per_path:
        if np.isinf(row).any():
            lam.append(-math.inf)
            se.append(0.0)
        else:
            lam.append(float(row.mean()))
            se.append(float(row.std(ddof=1) / math.sqrt(row.size)))
    return np.array(lam), np.array(se)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--burn-in", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--target-se",
        type=float,
        default=TARGET_SE,
        help="accuracy every tau must reach (default 5e-4)",
    )
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="host CPU devices for JAX (default: min(cores, 2))",
    )
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "lyapunov.json")
    )
    args = ap.parse_args(argv)

    import jax

    ncpu = os.cpu_count() or 1
    ndev = args.devices or max(1, min(ncpu, 2))
    try:  # host CPU devices: must be set before the backend starts (ignored on GPU)
        jax.config.update("jax_num_cpu_devices", ndev)
    except Exception:  # pragma: no cover - backend already started
        pass
    import numpy as np

    import jaxcons as jc
    from jaxcons._io import write_json

    g = jc.paper4()
    model = jc.IIDModel(g, 0.5)
    taus = np.linspace(1.0, 2.0, 21)
    kw = dict(paths=args.paths, steps=args.steps, burn_in=args.burn_in, seed=0)
    devices = jax.devices()
    print(
        f"devices: {len(devices)} x {devices[0].platform} ({devices[0].device_kind}); "
        f"{ncpu} CPU cores; {platform.processor() or platform.machine()}"
    )

    # ---------------------------------------------------------------- answer first (and compile)
    t0 = time.perf_counter()
    scan = jc.lyapunov_scan(model, taus, **kw)
    t_first = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    ref_pp, _ = numpy_lyapunov(
        g, 0.5, taus, seed=1, **{k: kw[k] for k in ("paths", "steps", "burn_in")}
    )
    t_numpy_first = time.perf_counter() - t0
    c_numpy = time.process_time() - c0
    ref_lam, ref_se = summarise(ref_pp)
    fin = np.isfinite(scan.lyapunov)
    assert np.array_equal(fin, np.isfinite(ref_lam)), "exact consensus at different tau"
    z = np.abs(scan.lyapunov[fin] - ref_lam[fin]) / np.hypot(scan.se[fin], ref_se[fin])
    print(
        f"check: jaxcons vs NumPy (independent draws) max |z| = {z.max():.2f} over "
        f"{fin.sum()} finite tau; lambda(1.0) = {scan.lyapunov[0]} (exact consensus) in both"
    )
    assert z.max() < 4.5, f"estimators disagree: max |z| = {z.max():.2f}"
    assert scan.se[fin].max() <= args.target_se, f"jaxcons se {scan.se[fin].max():.2e} > target"
    assert ref_se[fin].max() <= args.target_se, f"NumPy se {ref_se[fin].max():.2e} > target"

    # ---------------------------------------------------------------------------------- timing
    times, cpus = [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        again = jc.lyapunov_scan(model, taus, **kw)
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    assert np.array_equal(again.lyapunov, scan.lyapunov)
    t_jax = float(np.median(times))
    t_compile = max(0.0, t_first - t_jax)
    t_numpy = t_numpy_first  # one full run (no compilation; a repeat would only add minutes)
    ratio = t_numpy / t_jax
    path_steps = len(taus) * args.paths * (args.steps + args.burn_in)
    print(
        f"lambda(tau), 21 tau x {args.paths} paths x ({args.burn_in} + {args.steps}) steps "
        f"= {path_steps:.3g} path-steps; max se: jaxcons {scan.se[fin].max():.2e}, "
        f"NumPy {ref_se[fin].max():.2e}"
    )
    print(
        f"  jaxcons {t_jax:8.3f} s   ({t_compile:.2f} s compile apart; "
        f"{1e9 * t_jax / path_steps:.2f} ns per tau-path-step)"
    )
    print(f"  NumPy   {t_numpy:8.3f} s   ({1e9 * t_numpy / path_steps:.2f} ns per tau-path-step)")
    c_jax = float(np.median(cpus))
    print(
        f"  speed-up {ratio:.1f}x wall (target >= 10x); CPU time {c_jax:.3f} s vs "
        f"{c_numpy:.3f} s: {c_numpy / c_jax:.1f}x (all JAX threads counted)"
    )

    # ----------------------------------------------------------------------------------- tau_as
    t0 = time.perf_counter()
    ta = jc.tau_as(model, tau_range=(1.0, 2.0), **kw)
    t_as_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    ta = jc.tau_as(model, tau_range=(1.0, 2.0), **kw)
    t_as = time.perf_counter() - t0
    print(
        f"tau_as = {ta.tau_as:.5f}  95% interval [{ta.tau_as_lo:.5f}, {ta.tau_as_hi:.5f}]  "
        f"({len(ta.taus)} evaluations of lambda, {t_as:.2f} s warm, {t_as_first:.2f} s cold); "
        f"tau_dagger = {ta.tau_dagger}; Jensen holds at all {len(ta.jensen)} points: "
        f"{all(c['holds'] for c in ta.jensen)}"
    )

    result = {
        "benchmark": "lyapunov",
        "command": "python benchmarks/lyapunov.py "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": {
            "devices": len(devices),
            "platform": devices[0].platform,
            "device_kind": devices[0].device_kind,
            "cpu_cores": ncpu,
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numpy": np.__version__,
        },
        "model": model.describe(),
        "graph": "paper4",
        "tau": taus.tolist(),
        "paths": args.paths,
        "steps": args.steps,
        "burn_in": args.burn_in,
        "target_se": args.target_se,
        "jaxcons": {
            "lyapunov": scan.lyapunov.tolist(),
            "se": scan.se.tolist(),
            "seconds": t_jax,
            "seconds_all_repeats": times,
            "compile_seconds": t_compile,
            "cpu_seconds": c_jax,
            "dtype": "float64",
        },
        "numpy": {
            "lyapunov": ref_lam.tolist(),
            "se": ref_se.tolist(),
            "seconds": t_numpy,
            "cpu_seconds": c_numpy,
        },
        "check_max_abs_z": float(z.max()),
        "speedup": ratio,
        "speedup_cpu_time": c_numpy / c_jax,
        "load_average_1min": os.getloadavg()[0],
        "tau_as": {
            "tau_as": ta.tau_as,
            "tau_as_lo": ta.tau_as_lo,
            "tau_as_hi": ta.tau_as_hi,
            "slope": ta.slope,
            "evaluations": len(ta.taus),
            "seconds": t_as,
            "seconds_cold": t_as_first,
            "tau_dagger": ta.tau_dagger,
            "jensen_holds": all(c["holds"] for c in ta.jensen),
        },
    }
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
