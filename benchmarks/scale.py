"""Cost against graph size: plain Monte Carlo on graphs of 10^2 to 10^5 edges, beside a Numba peer.

For each case (`cycle:N`, `er:N:P:SEED`, a random geometric graph from networkx), in a fresh
process per measurement so that compile time and peak memory are the case's own:

- jaxcons `simulate` (plain estimator, default generator, layout and kernel: `kernel="auto"`,
  the native kernel where it is built, recorded per measurement; float32, one host device per
  thread): the first call's wall and CPU time (compilation included) and, after it, a timed run
  of the same shape: path-steps/s and path-edge-steps/s; the process' peak resident memory;
- the Numba peer written for general graphs (`peers/numba_csr.py`: CSR in-edges, lock-step
  lanes, one xoshiro128++ stream per path, the same statistics), same threads, its compilation
  cached and timed apart.

Rounds are interleaved (every case and tool once per round) and medians reported. The guided
estimator's and the thresholds' scale figures come from `guided_scale.py` and
`scale_thresholds.py` (`--with-guided`, `--with-thresholds` run them and merge their JSON).

With `--targets`, the two reference runs (`er:1000:0.01:1`, 10^5 paths x 100 steps;
`cycle:100000`, 10^4 paths x 100 steps) are timed once each, first call only (the whole run a
user waits, compilation included), with `kernel="auto"` beside `kernel="xla"` in the same run,
and beside the native kernel of an earlier tree where `--baseline-src` names one (a source
tree with its library built, put first on the `PYTHONPATH`; `--baseline-commit` is recorded).
Every measurement records the load average before it and its CPU time.

    python benchmarks/scale.py [--rounds 3] [--threads 2] [--quick] [--targets]
    python benchmarks/scale.py --markdown benchmarks/results/scale.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from peers.common import processor  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--threads", type=int, default=2, help="threads / host devices for everyone")
ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
ap.add_argument("--quick", action="store_true", help="smaller runs, one round (smoke test)")
ap.add_argument("--cases", default=None, help="comma-separated subset of the case names")
ap.add_argument(
    "--targets",
    action="store_true",
    help="also time the two reference runs: er:1000:0.01:1 with 10^5 paths x 100 steps and "
    "cycle:100000 with 10^4 paths x 100 steps (jaxcons, kernel='auto' and kernel='xla', one "
    "round, first call only)",
)
ap.add_argument(
    "--targets-only",
    action="store_true",
    help="the reference runs alone; the cases of the results file are kept",
)
ap.add_argument(
    "--targets-tools",
    default="auto,xla",
    help="the kernels of the reference runs, of auto, xla (a run of some of them keeps the "
    "results file's rows of the others, marked kept)",
)
ap.add_argument(
    "--baseline-src",
    default=None,
    metavar="DIR",
    help="an earlier tree's src/ (its native library built): its kernel='native' "
    "beside the reference runs",
)
ap.add_argument("--baseline-commit", default=None, help="the commit of --baseline-src (recorded)")
ap.add_argument("--first-only", action="store_true", help=argparse.SUPPRESS)
ap.add_argument("--out", default=os.path.join(HERE, "results", "scale.json"))
ap.add_argument("--plot", default=os.path.join(ROOT, "docs", "figure_scale.png"))
ap.add_argument("--markdown", metavar="JSON", help="print the README table from a results file")
ap.add_argument("--resummarize", metavar="JSON", help=argparse.SUPPRESS)
ap.add_argument(
    "--worker", nargs=4, metavar=("TOOL", "SPEC", "PATHS", "STEPS"), help=argparse.SUPPRESS
)

#: `(name, graph spec or "rgg:N:R:SEED", steps)`; paths follow from the work per run.
CASES = (
    ("cycle:128", "cycle:128", 50),
    ("er:300", "er:300:0.03:1", 50),
    ("rgg:2000", "rgg:2000:0.05:1", 30),
    ("er:1000", "er:1000:0.01:1", 30),
    ("cycle:100000", "cycle:100000", 10),
)
#: Path-(edge + node)-steps per timed run (about a few seconds each).
WORK = 2.0e9
Q = 0.8


def worker(tool: str, spec: str, paths: int, steps: int, threads: int, first_only=False) -> dict:
    """One measurement in this (fresh) process: the first call, a second timed call of the
    same shape (unless `first_only`), and the process' peak resident memory. `tool`:
    `"jaxcons"` (kernel="auto"), `"jaxcons:KERNEL"` (that kernel) or `"numba_csr"`."""
    import numpy as np

    tool, _, kernel = tool.partition(":")
    kernel = kernel or "auto"

    if tool == "jaxcons":
        import jax

        jax.config.update("jax_num_cpu_devices", threads)
    import jaxcons as jc

    t0 = time.perf_counter()
    g = build_graph(spec)
    out = {"n": g.n, "edges": g.num_edges, "build_s": time.perf_counter() - t0}
    x0 = np.arange(g.n, dtype=np.float64) / g.n
    tau = 0.5 / float(g.in_degree().max())
    if tool == "jaxcons":
        m = jc.IIDModel(g, Q)
        kw = dict(paths=paths, steps=steps, estimator="plain", exact="off", progress=False)
        kw["kernel"] = kernel
        t, c = time.perf_counter(), time.process_time()
        r = jc.simulate(m, tau, x0, seed=1, **kw)
        out["first_s"] = time.perf_counter() - t
        out["first_cpu_s"] = time.process_time() - c
        if not first_only:
            t, c = time.perf_counter(), time.process_time()
            r = jc.simulate(m, tau, x0, seed=1, **kw)
            out["run_s"] = time.perf_counter() - t
            out["run_cpu_s"] = time.process_time() - c
        out.update(layout=r.metadata["layout"], rng=r.metadata["rng"], tile=r.metadata["tile"])
        out["kernel"] = r.metadata["kernel"]
        out["mean_d2_last"] = float(r.mean_d2[-1])
    else:
        from peers import numba_csr as peer

        t = time.perf_counter()
        peer.simulate(g, Q, x0, tau, paths=peer.LANES, steps=2)
        out["first_s"] = time.perf_counter() - t
        t = time.perf_counter()
        r = peer.simulate(g, Q, x0, tau, paths=paths, steps=steps)
        out["run_s"] = time.perf_counter() - t
        out["mean_d2_last"] = float(r["mean_d2"][-1])
    with open("/proc/self/status") as f:
        hwm = next(ln.split()[1] for ln in f if ln.startswith("VmHWM"))
    out["peak_rss_mb"] = int(hwm) / 1024
    return out


def build_graph(spec: str):
    """A `jaxcons.Graph` from a spec (`jaxcons.from_spec`: `rgg:N:R:SEED` is the random
    geometric graph on the unit square, both directions of each link)."""
    import jaxcons as jc

    return jc.from_spec(spec)


def _measure(tool, spec, paths, steps, threads, *, first_only=False, src=None):
    e = dict(os.environ)
    e.pop("XLA_FLAGS", None)
    e["NUMBA_NUM_THREADS"] = str(threads)
    if src is not None:  # an earlier tree's package first on the path
        e["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [e.get("PYTHONPATH")])])
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", tool, spec, str(paths),
           str(steps), "--threads", str(threads)]  # fmt: skip
    if first_only:
        cmd.append("--first-only")
    load = os.getloadavg()[0]
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=e, timeout=3600)
    if out.returncode:
        raise RuntimeError(f"{tool} {spec}: {out.stderr[-2000:]}")
    res = json.loads(next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    res["process_s"] = time.perf_counter() - t
    res["load_before"], res["load_after"] = load, os.getloadavg()[0]
    res["paths"], res["steps"] = paths, steps
    run = res.get("run_s", res["first_s"])
    res["path_steps_per_s"] = paths * steps / run
    res["path_edge_steps_per_s"] = paths * steps * res["edges"] / run
    return res


def _size(n, e, steps, quick):
    work = WORK / (8 if quick else 1)
    paths = int(work / (steps * (n + e)))
    return max(2048, (paths // 2048) * 2048)


def atomic_write(path, text):
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def summary(tool: str, rs: list) -> dict:
    """Medians over the rounds; `compile_s` is the first call less a warm call of the same shape
    (jaxcons, whose first call is the whole run) or the first, tiny call (the Numba peer)."""
    for r in rs:
        r["compile_s"] = r["first_s"] - r["run_s"] if tool == "jaxcons" else r["first_s"]
    keys = ("path_steps_per_s", "path_edge_steps_per_s", "first_s", "compile_s", "peak_rss_mb")
    out = {k: _med(rs, k) for k in keys}
    out["rounds"] = rs
    return out


def _med(rs, key):
    vals = [r[key] for r in rs]
    return {"median": statistics.median(vals), "min": min(vals), "max": max(vals)}


def markdown(results) -> str:
    lines = [
        "| graph | nodes | edges | jaxcons path-edge-steps/s | Numba CSR peer | ratio | "
        "jaxcons compilation (s) | peer compilation (s) | jaxcons peak memory (MB) | "
        "peer peak memory (MB) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, c in results["cases"].items():
        j, p = c["jaxcons"], c["numba_csr"]
        lines.append(
            f"| {name} | {c['n']} | {c['edges']} | {j['path_edge_steps_per_s']['median']:.3g} | "
            f"{p['path_edge_steps_per_s']['median']:.3g} | {c['ratio_median']:.2f} | "
            f"{j['compile_s']['median']:.1f} | {p['compile_s']['median']:.1f} | "
            f"{j['peak_rss_mb']['median']:.0f} | {p['peak_rss_mb']['median']:.0f} |"
        )
    if results.get("targets"):
        lines.append(
            "\nReference runs (one first call each, compilation included; load average before "
            "it):\n\n| run | kernel | wall (s) | CPU (s) | peak memory (MB) | load |\n"
            "|---|---|---:|---:|---:|---:|"
        )
    for t in results.get("targets", []):
        who = t.get("tree", "this tree") + (", an earlier run" if t.get("kept") else "")
        lines.append(
            f"| {t['spec']}, {t['paths']} x {t['steps']} | {t['kernel']} ({who}) | "
            f"{t['total_s']:.1f} | {t['first_cpu_s']:.1f} | {t['peak_rss_mb']:.0f} | "
            f"{t.get('load_before', float('nan')):.1f} |"
        )
    rounds = [r for c in results["cases"].values() for r in c["jaxcons"]["rounds"]]
    kernels = sorted({r.get("kernel", "xla") for r in rounds})
    loads = [r["load_before"] for r in rounds if "load_before" in r]
    load = f", load average {min(loads):.1f} to {max(loads):.1f}" if loads else ""
    lines.append(
        f"\n{results['machine']['processor']}, {results['threads']} threads, "
        f"medians of {results['rounds']} interleaved rounds{load}; jaxcons kernel: "
        f"{', '.join(kernels)}."
    )
    return "\n".join(lines)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(results["cases"], key=lambda n: results["cases"][n]["edges"])
    edges = [results["cases"][n]["edges"] for n in names]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for tool, label in (("jaxcons", "jaxcons (default kernel)"), ("numba_csr", "Numba CSR peer")):
        rate = [results["cases"][n][tool]["path_edge_steps_per_s"]["median"] for n in names]
        first = [results["cases"][n][tool]["compile_s"]["median"] for n in names]
        ax[0].loglog(edges, rate, "o-", label=label)
        ax[1].loglog(edges, first, "o-", label=label)
    ax[0].set_xlabel("edges")
    ax[0].set_ylabel("path-edge-steps per second")
    ax[0].set_title("Throughput (plain Monte Carlo, float32)")
    ax[1].set_xlabel("edges")
    ax[1].set_ylabel("seconds")
    ax[1].set_title(
        "Compilation\n(jaxcons: first call less a warm one; Numba: a tiny first call)", fontsize=9
    )
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend()
    fig.suptitle(f"{results['machine']['processor']}, {results['threads']} threads", fontsize=9)
    fig.tight_layout()
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(args):
    import jax
    import numba

    if not set(args.targets_tools.split(",")) <= {"auto", "xla"}:  # before any run
        raise SystemExit(f"--targets-tools: auto and/or xla, got {args.targets_tools!r}")
    cases = [c for c in CASES if args.cases is None or c[0] in args.cases.split(",")]
    kept = None
    if args.targets_only:  # the cases of the results file stay as they are
        cases = []
        with open(args.out) as f:
            kept = json.load(f)
    rounds = 1 if args.quick else args.rounds
    sizes = {}
    for name, spec, steps in cases:
        g = build_graph(spec)
        sizes[name] = (g.n, g.num_edges, _size(g.n, g.num_edges, steps, args.quick), steps)
    runs = {name: {"jaxcons": [], "numba_csr": []} for name, _, _ in cases}
    t0 = time.perf_counter()
    for r in range(rounds):
        for name, spec, _ in cases:
            n, e, paths, steps = sizes[name]
            order = ("jaxcons", "numba_csr") if r % 2 == 0 else ("numba_csr", "jaxcons")
            for tool in order:
                res = _measure(tool, spec, paths, steps, args.threads)
                runs[name][tool].append(res)
                print(
                    f"round {r + 1} {name:13s} {tool:9s} {res['path_edge_steps_per_s']:.3g} "
                    f"path-edge-steps/s, first call {res['first_s']:.1f} s, "
                    f"peak {res['peak_rss_mb']:.0f} MB",
                    flush=True,
                )
    out = {
        "benchmark": "scale",
        "threads": args.threads,
        "rounds": rounds,
        "quick": args.quick,
        "model": f"IIDModel q={Q}, tau = 0.5 / max in-degree, float32, plain estimator",
        "machine": {
            "processor": processor(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "numba": numba.__version__,
        },
        "cases": {},
        "wall_s": None,
    }
    for name, spec, _ in cases:
        n, e, paths, steps = sizes[name]
        c = {"spec": spec, "n": n, "edges": e, "paths": paths, "steps": steps}
        for tool in ("jaxcons", "numba_csr"):
            c[tool] = summary(tool, runs[name][tool])
        ratios = [
            a["path_edge_steps_per_s"] / b["path_edge_steps_per_s"]
            for a, b in zip(runs[name]["jaxcons"], runs[name]["numba_csr"], strict=True)
        ]
        c["ratio_median"] = statistics.median(ratios)
        out["cases"][name] = c
    if kept is not None:
        for k in ("cases", "rounds", "threads", "machine", "model", "quick"):
            out[k] = kept[k]
        out["cases_wall_s"] = kept.get("cases_wall_s", kept.get("wall_s"))
    if args.targets or args.targets_only:
        out["targets"] = []
        # kernel="auto" (the native kernel where it is built) beside the XLA program's array
        # layout and, if given, an earlier tree's native kernel, in the same run
        wanted = set(args.targets_tools.split(","))
        tools = [
            (tool, None, "this tree")
            for tool, k in (("jaxcons", "auto"), ("jaxcons:xla", "xla"))
            if k in wanted
        ]
        if wanted != {"auto", "xla"} and os.path.exists(args.out):
            with open(args.out) as f:
                prev = json.load(f).get("targets", [])
            names = {t for t, _, _ in tools}
            for row in prev:
                if row.get("tool") not in names and row.get("tree") == "this tree":
                    out["targets"].append({**row, "kept": True})
        if args.baseline_src:
            tree = f"commit {args.baseline_commit}" if args.baseline_commit else "baseline"
            tools.insert(1, ("jaxcons:native", args.baseline_src, tree))
        for spec, paths, steps in (("er:1000:0.01:1", 10**5, 100), ("cycle:100000", 10**4, 100)):
            for tool, src, tree in tools:
                res = _measure(tool, spec, paths, steps, args.threads, first_only=True, src=src)
                res["spec"], res["tool"], res["tree"] = spec, tool, tree
                res["total_s"] = res["first_s"]  # the first call is the whole run a user waits
                out["targets"].append(res)
                print(
                    f"target {spec} {tool} ({res['kernel']}, {tree}): first call "
                    f"{res['first_s']:.1f} s ({res['first_cpu_s']:.1f} CPU-s), peak "
                    f"{res['peak_rss_mb']:.0f} MB, load {res['load_before']:.1f}",
                    flush=True,
                )
    elif os.path.exists(args.out):  # the reference runs of the results file stay
        with open(args.out) as f:
            old = json.load(f)
        if old.get("targets"):
            out["targets"] = old["targets"]
            out["targets_wall_s"] = old.get("targets_wall_s", old.get("wall_s"))
    if args.targets or args.targets_only:
        out["targets_wall_s"] = time.perf_counter() - t0
    out["wall_s"] = time.perf_counter() - t0
    atomic_write(args.out, json.dumps(out, indent=1) + "\n")
    print(markdown(out))
    if args.plot:
        plot(out, args.plot)
    print(f"wrote {args.out} and {args.plot}")


if __name__ == "__main__":
    a = ap.parse_args()
    if a.resummarize:
        with open(a.resummarize) as f:
            res = json.load(f)
        for c in res["cases"].values():
            for tool in ("jaxcons", "numba_csr"):
                c[tool] = summary(tool, c[tool]["rounds"])
        atomic_write(a.resummarize, json.dumps(res, indent=1) + "\n")
        plot(res, a.plot)
        print(markdown(res))
    elif a.worker:
        tool, spec, paths, steps = a.worker
        res = worker(tool, spec, int(paths), int(steps), a.threads, a.first_only)
        print("RESULT " + json.dumps(res))
    elif a.markdown:
        with open(a.markdown) as f:
            print(markdown(json.load(f)))
    else:
        main(a)
