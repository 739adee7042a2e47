"""Monte Carlo throughput of `jaxcons.simulate` against three peers, side by side, in one run.

Cases: (a) paper4, i.i.d. q = 0.5, tau = 1, x0 = [5, 2, 1, 1], 10^6 paths x 50 steps; (am) the
Markov variant of (a), p = 0.6, q = 0.9; (b) cycle:32, i.i.d. q = 0.6, tau = 1, x0 = 0..31,
10^5 paths x 200 steps.

Implementations (every one on `--threads` threads, default 2):

- `jaxcons`: the public `jaxcons.simulate` on `--threads` host devices (one XLA thread each),
  once per kernel and generator timed (`--kernels`, `--rng`; default: the native kernel and
  the XLA program with xoshiro128++, the generator `simulate` takes by default for these
  cases, and the native kernel with Threefry-2x32-20 and with Threefry-2x32-13). Its rate
  is taken from the difference of two run sizes, `(P - P/4) K / (t(P) - t(P/4))`, so that
  start-up, dispatch and compilation cancel.
- `numba_peer`: a lock-step Numba kernel computing every statistic jaxcons reports
  (`peers/numba_peer.py`).
- `yardstick`: a minimal lock-step Numba kernel, sums of X and X^2 only (`peers/yardstick.py`).
- `numpy`: vectorised NumPy over chunks of paths on a thread pool (`peers/numpy_peer.py`),
  timed on fewer paths (its rate does not depend on the number of paths once a few chunks run).
- `jaxcons_guided`: `jaxcons.simulate(..., estimator="guided")` (importance sampling along the
  exact second-moment recursion), timed whole on fewer paths (`GUIDED_PATHS`); besides its
  path-steps/s, the wall time it needs for 1% relative standard error of `E[X^2(K)]`
  (`t (rel_se / 0.01)^2`, from each round's own standard error). It does other work per path
  (exact tables, likelihood ratios), so it is not in the ratios.

Before any timing, every implementation's answer is checked: `E||d(k)||^2` of jaxcons, the Numba
peer and NumPy against the exact value (`jaxcons.exact_second_moments`) within 5 standard errors,
and the yardstick's `E X(k)^2` against jaxcons' within 5 combined standard errors, at every step
where at least a fraction `CHECK_MIN_ACTIVE` of the paths is not yet in consensus.
Compilation is timed apart (first call). Then `--rounds` rounds run, each timing every
implementation once, in an order rotated from round to round (interleaved, so a change in the
machine's load hits all of them alike); reported: the median and the spread (min, max) over rounds
of path-steps/s, ratios of medians, and the median over rounds of each round's ratio to the
yardstick (`paired_ratios_to_yardstick`, steadier where the machine's speed drifts).

Also recorded: the peak RSS of a fresh process simulating 10^7 paths of case (a) (skip with
`--no-memory`), path-steps per CPU-second of the process (a steadier ranking when other work
loads the machine) and, for jaxcons, the rate of the whole run (`P K / t(P)`).

Writes `benchmarks/results/mc_throughput.json` (atomically) and prints a table.

Run: `.venv/bin/python benchmarks/mc_throughput.py [--quick] [--threads 2] [--rounds 5]`.
The script sets the number of host CPU devices and Numba threads itself, before either starts.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import resource
import sys
import tempfile
import time

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--threads", type=int, default=2, help="threads / host devices for everyone")
ap.add_argument("--quick", action="store_true", help="4-10x fewer paths, 3 rounds (smoke test)")
ap.add_argument("--rounds", type=int, default=None, help="interleaved timing rounds (default 5)")
ap.add_argument("--cases", default="a,am,b", help="comma-separated subset of a,am,b")
ap.add_argument(
    "--rng", default=None, help="jaxcons generators to time: comma-separated names, or 'all'"
)
ap.add_argument(
    "--kernels",
    default=None,
    help="jaxcons kernels to time with the first generator: comma-separated of native,xla",
)
ap.add_argument(
    "--out", default=os.path.join(os.path.dirname(__file__), "results", "mc_throughput.json")
)
ap.add_argument(
    "--no-memory", action="store_true", help="skip the peak-memory run (10^7 paths of case (a))"
)
ap.add_argument(
    "--markdown",
    metavar="JSON",
    help="print the README table (markdown) from a results file written by this script; no run",
)
ARGS = ap.parse_args()
os.environ["NUMBA_NUM_THREADS"] = str(ARGS.threads)


def markdown(results) -> str:
    """The README table: medians [min, max] of path-steps/s over the interleaved rounds."""
    cases = results["cases"]
    cols = list(next(iter(cases.values()))["path_steps_per_s"])
    j = cols[0]
    # ratios to the yardstick: the default run, the other native generators, the Numba peer
    over = [j] + [c for c in cols[1:] if c.startswith("jaxcons[native")] + ["numba_peer"]
    over = [c for c in over if c in cols]
    head = (
        "| case | "
        + " | ".join(cols)
        + "".join(f" | {c} / yardstick" for c in over)
        + f" | {j} / numpy |"
    )
    lines = [head, "|" + "---|" * (len(cols) + len(over) + 2)]
    for name, r in cases.items():
        ps = r["path_steps_per_s"]
        cells = " | ".join(
            f"{ps[c]['median']:.2g} [{ps[c]['min']:.2g}, {ps[c]['max']:.2g}]" for c in cols
        )
        rat = r["ratios_of_medians"]
        lines.append(
            f"| ({name}) {r['graph']} {r['model']} | {cells} | "
            + " | ".join(f"{rat[f'{c}/yardstick']:.2f}" for c in over)
            + f" | {rat[f'{j}/numpy']:.1f} |"
        )
    la, lb = results["load_average_before"][0], results["load_average_after"][0]
    lines.append("")
    comp = "; ".join(
        f"({n}) " + ", ".join(f"{k} {v:.1f} s" for k, v in r["compile_s"].items() if "jax" in k)
        for n, r in cases.items()
    )
    lines.append(f"Compilation (first call per shape): {comp}.")
    paired = "; ".join(
        f"({n}) "
        + ", ".join(
            f"{c} {r['paired_ratios_to_yardstick'][c]:.2f}"
            for c in over
            if c in r.get("paired_ratios_to_yardstick", {})
        )
        for n, r in cases.items()
    )
    lines.append("")
    lines.append(
        f"Paired ratios to the yardstick (median over rounds of each round's own ratio): {paired}."
    )
    g = {
        n: r["guided_wall_s_to_1pct_rel_se_X2_K"]
        for n, r in cases.items()
        if "guided_wall_s_to_1pct_rel_se_X2_K" in r
    }
    if g:
        lines.append("")
        lines.append(
            "Guided estimator, wall time to 1% relative standard error of E[X^2(K)] (median over "
            "rounds): " + ", ".join(f"({n}) {v['median']:.2g} s" for n, v in g.items()) + "."
        )
    mem = results.get("memory_case_a")
    if mem:
        lines.append("")
        lines.append(
            f"Peak resident memory of a fresh process simulating {mem['paths']:.0e} paths of (a): "
            f"{mem['peak_rss_mb']:.0f} MB."
        )
    lines.append("")
    where = results["machine"].get("processor")
    lines.append(
        f"{results['threads']} threads each (jaxcons: {results['host_devices']} host devices), "
        f"{results['rounds']} interleaved rounds, load average {la:.1f} before, {lb:.1f} after"
        + (
            f"; processor: {where}, jaxcons kernel {results['machine']['native_kernel']}."
            if where
            else "."
        )
    )
    return "\n".join(lines)


if ARGS.markdown:
    with open(ARGS.markdown) as _f:
        print(markdown(json.load(_f)))
    raise SystemExit(0)

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", ARGS.threads)
import numba  # noqa: E402
import numpy as np  # noqa: E402

import jaxcons as jc  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peers import numba_peer, numpy_peer, yardstick  # noqa: E402
from peers.common import make_case, processor  # noqa: E402

#: `--quick` divides the paths by this (case (b) is small already).
SCALE = {"a": 10, "am": 10, "b": 4} if ARGS.quick else {"a": 1, "am": 1, "b": 1}
ROUNDS = ARGS.rounds or (3 if ARGS.quick else 5)
#: Paths NumPy is timed on, per case (its rate is flat in the number of paths).
NUMPY_PATHS = {"a": 100_000, "am": 100_000, "b": 10_000}
#: Paths the guided estimator is timed on, per case.
GUIDED_PATHS = {"a": 20_000, "am": 20_000, "b": 2_000}
Z_MAX = 5.0


#: The generators timed by default (`--rng all` times every one `simulate` offers); the first
#: is the one `simulate`'s default (`rng="auto"`) picks for plain runs of these cases (checked
#: in `run_case` where `simulate` has that default).
DEFAULT_RNGS = ("xoshiro128++", "threefry2x32-20", "threefry2x32-13")


def _variants() -> list:
    """`(rng, kernel)` pairs to time: every kernel (`--kernels`; default native, if built, and
    xla) with the first generator, then the other generators with the first kernel."""
    rngs = _rngs()
    if "kernel" not in inspect.signature(jc.simulate).parameters:
        return [(r, None) for r in rngs]
    if ARGS.kernels:
        kernels = ARGS.kernels.split(",")
    else:
        from jaxcons import _native

        kernels = (["native"] if _native.available() else []) + ["xla"]
    return [(rngs[0], k) for k in kernels] + [(r, kernels[0]) for r in rngs[1:]]


def _tag(rng, kernel) -> str:
    parts = [p for p in (kernel, rng) if p is not None]
    return f"jaxcons[{', '.join(parts)}]" if parts else "jaxcons"


def _rngs() -> list:
    """The generators to time (`rng=` of `simulate`), default first; `[None]` if it has none."""
    if "rng" not in inspect.signature(jc.simulate).parameters:
        return [None]
    try:
        from jaxcons._engine import rng as _rng_mod  # the registry, where the engine has one

        offered = list(_rng_mod.GENERATORS)
    except Exception:  # noqa: BLE001 - no registry: the default only
        offered = [inspect.signature(jc.simulate).parameters["rng"].default]
    if ARGS.rng == "all":
        return offered
    if ARGS.rng:
        return ARGS.rng.split(",")
    return [n for n in DEFAULT_RNGS if n in offered] or offered[:1]


def _model(case):
    g = jc.from_spec(case.graph)
    assert g.n == case.n and tuple(map(tuple, g.edges)) == tuple(case.edges), case.name
    if case.kind == "iid":
        return jc.IIDModel(g, case.q)
    return jc.MarkovModel(g, p=case.p, q=case.q)


def _sim(model, case, paths, rng, seed=0, estimator="plain", kernel=None):
    kw = {} if rng is None else {"rng": rng}
    if kernel is not None:
        kw["kernel"] = kernel
    extra = {}
    params = inspect.signature(jc.simulate).parameters
    if "estimator" in params:
        extra["estimator"] = estimator
    if "exact" in params:
        extra["exact"] = "off" if estimator == "plain" else "on"
    return jc.simulate(
        model,
        case.tau,
        case.x0,
        paths=paths,
        steps=case.steps,
        seed=seed,
        progress=False,
        **kw,
        **extra,
    )


#: The answer check uses the steps where at least this fraction of the paths is not yet in
#: consensus (`X > eps`): later, `||d||^2` is carried by ever fewer paths, its sample distribution
#: is heavy-tailed and the standard error understates the error (z-scores of -5 to -8 occur at
#: 2000-5000 active paths of 10^5 with a correct simulator), so a z-score is no test there.
CHECK_MIN_ACTIVE = 0.25


def _z_exact(mean, se, exact, n_below, paths):
    use = (paths - np.asarray(n_below)) >= CHECK_MIN_ACTIVE * paths
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(se > 0, (mean - exact) / se, np.where(mean == exact, 0.0, np.inf))
    return float(np.max(np.abs(z[use]))), int(use.sum())


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def _timed2(fn):
    """`((wall s, CPU s of this process, all threads), fn())`. CPU time is reported beside the
    wall-clock rates: on a machine shared with other work it ranks implementations more
    steadily (it counts spinning worker threads too, so it is no substitute for a quiet run)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return (time.perf_counter() - t, time.process_time() - c), out


def _stats(v):
    v = np.asarray(v, float)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        ok = np.array([np.nan])
    return {
        "median": float(np.median(ok)),
        "min": float(ok.min()),
        "max": float(ok.max()),
        "rounds": [float(x) for x in v],
    }


def run_case(name):
    case = make_case(name)
    case = case.with_size(paths=case.paths // SCALE[name])
    model = _model(case)
    P, K = case.paths, case.steps
    P_small = P // 4
    np_case = case.with_size(paths=min(P, NUMPY_PATHS[name] // SCALE[name]))
    exact = np.asarray(jc.exact_second_moments(model, case.tau, case.x0, K).d2)
    out = {
        "graph": case.graph,
        "model": case.kind,
        "q": case.q,
        "p": case.p,
        "tau": case.tau,
        "paths": P,
        "steps": K,
        "numpy_paths": np_case.paths,
        "jaxcons_small_paths": P_small,
        "checks": {},
        "compile_s": {},
    }

    try:
        from jaxcons._simulate import auto_generator
    except ImportError:  # an older jaxcons: no "auto" default
        auto_generator = None
    if auto_generator is not None and VARIANTS[0][0] is not None:
        default = auto_generator(model, "plain")
        if ARGS.rng is None and VARIANTS[0][0] != default:
            raise SystemExit(
                f"case {name}: the default generator is {default}, not {VARIANTS[0][0]}"
            )
        out["default_rng"] = default

    # ---- answers first (and compilation, timed apart)
    impls = {}
    for rng, kern in VARIANTS:
        tag = _tag(rng, kern)
        t1, r = _timed(lambda rng=rng, kern=kern: _sim(model, case, P, rng, kernel=kern))
        t2, _ = _timed(lambda rng=rng, kern=kern: _sim(model, case, P, rng, kernel=kern))
        _sim(model, case, P_small, rng, kernel=kern)  # the small size's compilation
        out["compile_s"][tag] = max(t1 - t2, 0.0)
        z, ks = _z_exact(r.mean_d2, r.se_d2, exact, r.frac_below_eps * P, P)
        out["checks"][tag] = {"max_abs_z_d2_vs_exact": z, "steps_checked": ks}
        out.setdefault("jaxcons_metadata", {})[tag] = {
            k: r.metadata.get(k)
            for k in ("devices", "chunk_size", "tile", "rng", "prng", "draw_group", "kernel")
        }
        impls[tag] = ("diff", (rng, kern))
        ref = r
    t1, _ = _timed(lambda: numba_peer.run(case.with_size(paths=256, steps=2)))
    out["compile_s"]["numba_peer"] = t1
    s = numba_peer.run(case)
    z, ks = _z_exact(s["mean_d2"], s["se_d2"], exact, s["n_below"], P)
    out["checks"]["numba_peer"] = {"max_abs_z_d2_vs_exact": z, "steps_checked": ks}
    t1, _ = _timed(lambda: yardstick.run(case.with_size(paths=256, steps=2)))
    out["compile_s"]["yardstick"] = t1
    _, y2 = yardstick.run(case)
    se = np.hypot(ref.se_X2, ref.se_X2)  # independent streams, same size
    use = (1 - ref.frac_below_eps) >= CHECK_MIN_ACTIVE
    with np.errstate(divide="ignore", invalid="ignore"):
        zy = np.where(se > 0, (y2 - ref.mean_X2) / se, 0.0)
    out["checks"]["yardstick"] = {
        "max_abs_z_X2_vs_jaxcons": float(np.max(np.abs(zy[use]))),
        "steps_checked": int(use.sum()),
    }
    guided = "estimator" in inspect.signature(jc.simulate).parameters
    gp = max(GUIDED_PATHS[name] // SCALE[name], 512)
    if guided:
        t1, rg = _timed(lambda: _sim(model, case, gp, None, estimator="guided"))
        t2, _ = _timed(lambda: _sim(model, case, gp, None, estimator="guided"))
        out["compile_s"]["jaxcons_guided"] = max(t1 - t2, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            zg = np.where(rg.se_d2 > 0, (rg.mean_d2 - exact) / rg.se_d2, 0.0)
        out["checks"]["jaxcons_guided"] = {
            "max_abs_z_d2_vs_exact": float(np.max(np.abs(zg))),
            "steps_checked": int(K + 1),
        }
        out["guided_paths"] = gp
    sn = numpy_peer.run(np_case)
    z, ks = _z_exact(sn["mean_d2"], sn["se_d2"], exact, sn["n_below"], np_case.paths)
    out["checks"]["numpy"] = {"max_abs_z_d2_vs_exact": z, "steps_checked": ks}
    for tag, chk in out["checks"].items():
        z = chk.get("max_abs_z_d2_vs_exact", chk.get("max_abs_z_X2_vs_jaxcons"))
        if not z < Z_MAX:
            raise SystemExit(f"case {name}: {tag} disagrees (max |z| = {z:.2f} >= {Z_MAX})")

    # ---- interleaved rounds
    work = {}
    for tag, (_, (rng, kern)) in impls.items():

        def jx(rng=rng, kern=kern):
            (ta, ca), _ = _timed2(lambda: _sim(model, case, P_small, rng, seed=1, kernel=kern))
            (tb, cb), _ = _timed2(lambda: _sim(model, case, P, rng, seed=1, kernel=kern))
            dw = (P - P_small) * K
            if tb - ta < 0.2 * tb:  # the difference is noise: no rate from it
                return float("nan"), float("nan"), P * K / tb
            return dw / (tb - ta), dw / max(cb - ca, 1e-9), P * K / tb

        work[tag] = jx

    def peer(fn, c):
        def go():
            (t, cpu), _ = _timed2(lambda: fn(c, seed=1))
            return c.paths * K / t, c.paths * K / cpu, None

        return go

    to_1pct = []
    if guided:

        def gd():
            (t, c), r = _timed2(lambda: _sim(model, case, gp, None, seed=1, estimator="guided"))
            to_1pct.append(t * (float(r.se_X2[-1] / r.mean_X2[-1]) / 0.01) ** 2)
            return gp * K / t, gp * K / max(c, 1e-9), None

        work["jaxcons_guided"] = gd
    work["numba_peer"] = peer(numba_peer.run, case)
    work["yardstick"] = peer(yardstick.run, case)
    work["numpy"] = peer(numpy_peer.run, np_case)
    names = list(work)
    rates = {n: [] for n in names}
    cpu = {n: [] for n in names}
    whole = {n: [] for n in names}
    for r in range(ROUNDS):
        order = names[r % len(names) :] + names[: r % len(names)]
        for n in order:
            a, c, b = work[n]()
            rates[n].append(a)
            cpu[n].append(c)
            if b is not None:
                whole[n].append(b)
    out["path_steps_per_s"] = {n: _stats(v) for n, v in rates.items()}
    out["path_steps_per_cpu_s"] = {n: _stats(v) for n, v in cpu.items()}
    out["jaxcons_whole_run_path_steps_per_s"] = {n: _stats(v) for n, v in whole.items() if v}
    if to_1pct:
        out["guided_wall_s_to_1pct_rel_se_X2_K"] = _stats(to_1pct)
    med = {n: out["path_steps_per_s"][n]["median"] for n in names}
    out["ratios_of_medians"] = {
        f"{n}/yardstick": med[n] / med["yardstick"] for n in names if n != "yardstick"
    }
    out["ratios_of_medians"].update(
        {f"{n}/numpy": med[n] / med["numpy"] for n in names if n.startswith("jaxcons[")}
    )
    # the median over rounds of each round's own ratio: samples of one round are minutes apart
    # at most, so this ratio is steadier than the ratio of medians where the machine's speed
    # drifts between rounds
    out["paired_ratios_to_yardstick"] = {
        n: float(np.median(np.array(rates[n]) / np.array(rates["yardstick"])))
        for n in names
        if n != "yardstick"
    }
    cmed = {n: out["path_steps_per_cpu_s"][n]["median"] for n in names}
    out["cpu_ratios_of_medians"] = {
        f"{n}/yardstick": cmed[n] / cmed["yardstick"] for n in names if n != "yardstick"
    }
    out["peak_rss_mb_so_far"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def atomic_write(path, text):
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def table(results):
    cols = None
    lines = []
    for name, r in results["cases"].items():
        ps = r["path_steps_per_s"]
        if cols is None:
            cols = list(ps)
            lines.append(
                "case "
                + "".join(f"{c:>{max(28, len(c) + 2)}s}" for c in cols)
                + "   jaxcons/yardstick (CPU-s)  jaxcons/numpy"
            )
        cells = "".join(
            f"{ps[c]['median']:10.3g} [{ps[c]['min']:.2g},{ps[c]['max']:.2g}]".rjust(
                max(28, len(c) + 2)
            )
            for c in cols
        )
        j = cols[0]
        lines.append(
            f"({name:2s}) {cells}   {r['ratios_of_medians'][f'{j}/yardstick']:17.2f}"
            f" ({r['cpu_ratios_of_medians'][f'{j}/yardstick']:.2f})"
            f"  {r['ratios_of_medians'][f'{j}/numpy']:13.1f}"
        )
    return "\n".join(lines)


VARIANTS = _variants()

_MEMORY_CODE = """
import jax
jax.config.update("jax_num_cpu_devices", {threads})
import jaxcons as jc
r = jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.0, [5.0, 2, 1, 1], paths={paths}, steps=50,
                seed=0, progress=False{extra})
# the high-water mark of this process' own memory (VmHWM; ru_maxrss would carry the parent's
# resident size over the fork and exec)
print([ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0])
"""


def peak_memory(paths=10**7):
    """Peak RSS (MB) of a fresh process running `simulate` on `paths` paths of case (a)."""
    import subprocess

    params = inspect.signature(jc.simulate).parameters
    extra = ", estimator='plain'" if "estimator" in params else ""
    extra += ", exact='off'" if "exact" in params else ""
    code = _MEMORY_CODE.format(threads=ARGS.threads, paths=paths, extra=extra)
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    rss = int(out.stdout.split()[-1]) / 1024  # kB -> MB
    return {"paths": paths, "peak_rss_mb": rss, "wall_s": time.perf_counter() - t}


def _processor() -> str:
    return processor()


def main():
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    print(
        f"jax {jax.__version__}, numba {numba.__version__}, {len(jax.devices())} host devices, "
        f"{numba.get_num_threads()} Numba threads, {os.cpu_count()} cores, load {load0[0]:.2f}",
        flush=True,
    )
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "jax": jax.__version__,
            "numba": numba.__version__,
            "numpy": np.__version__,
            "jaxcons": jc.__version__,
            "processor": _processor(),
            "native_kernel": str(jc.native_status()),
        },
        "threads": ARGS.threads,
        "host_devices": len(jax.devices()),
        "rounds": ROUNDS,
        "quick": ARGS.quick,
        "rate": "path-steps/s; jaxcons from the difference of two run sizes (P and P/4)",
        "load_average_before": load0,
        "cases": {},
    }
    for name in ARGS.cases.split(","):
        results["cases"][name] = run_case(name)
        r = results["cases"][name]
        print(
            f"({name}) "
            + ", ".join(f"{k} {v['median']:.3g}" for k, v in r["path_steps_per_s"].items())
            + f"; compile {', '.join(f'{k} {v:.1f}s' for k, v in r['compile_s'].items())}",
            flush=True,
        )
    if not ARGS.no_memory:
        results["memory_case_a"] = peak_memory(10**7 // (10 if ARGS.quick else 1))
        print(f"peak RSS, case (a): {results['memory_case_a']}", flush=True)
    results["load_average_after"] = os.getloadavg()
    results["wall_s"] = time.perf_counter() - t0
    print(f"\npath-steps/s, median [min, max] over interleaved rounds, {ARGS.threads} threads each")
    print(table(results))
    atomic_write(ARGS.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {ARGS.out} ({results['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
